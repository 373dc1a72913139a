"""Journal: durable accept, idempotent request ids, steps before/after, recovery after a crash."""
import multiprocessing as mp
import os

from cellctl.journal import Journal


def test_accept_is_idempotent_per_request_id(tmp_path):
    j = Journal(tmp_path / "j.sqlite")
    a, created = j.accept("req-1", "depalletize", {"box_size": [0.4, 0.3, 0.2]})
    b, again = j.accept("req-1", "depalletize", {"box_size": [0.4, 0.3, 0.2]})
    assert created and not again and a == b
    assert [t.task_id for t in j.by_status("accepted")] == [a]


def _accept_then_die(path, q):
    j = Journal(path)
    tid, _ = j.accept("req-crash", "depalletize", {"box_size": [1, 1, 1]})
    j.set_status(tid, "running")
    j.begin_step(tid, "approach", {"T": [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]})
    q.send(tid)     # a Pipe send is synchronous
    os._exit(1)      # no close, no cleanup: a crash


def test_crash_mid_motion_is_recovered_and_not_replayed(tmp_path):
    path = tmp_path / "j.sqlite"
    j0 = Journal(path)
    queued, _ = j0.accept("req-queued", "depalletize", {})
    j0.close()
    recv, send = mp.get_context("fork").Pipe(duplex=False)
    p = mp.get_context("fork").Process(target=_accept_then_die, args=(path, send))
    p.start()
    assert recv.poll(20)
    tid = recv.recv()
    p.join(20)
    j = Journal(path)
    failed = j.recover()
    assert [t.task_id for t in failed] == [tid]
    assert j.get(tid).status == "failed" and "interrupted" in j.get(tid).error
    assert [s["status"] for s in j.steps(tid)] == ["interrupted"]
    # an accepted task that never started is still queued: nothing acknowledged is lost
    assert j.next_accepted().task_id == queued


def test_steps_items_and_result(tmp_path):
    j = Journal(tmp_path / "j.sqlite")
    tid, _ = j.accept("r", "depalletize", {})
    j.set_status(tid, "running")
    s = j.begin_step(tid, "grip", {})
    j.end_step(s, True, {"holding": True})
    j.add_item(tid, {"index": 1})
    j.add_item(tid, {"index": 2})
    assert j.result(tid) is None          # not finished yet
    j.set_status(tid, "succeeded")
    r = j.result(tid)
    assert r["status"] == "succeeded" and [i["index"] for i in r["items"]] == [1, 2]
    assert j.steps(tid)[0]["status"] == "done"
    try:
        j.set_status(tid, "running")
        raise AssertionError("a finished task must not change state")
    except ValueError:
        pass


def test_wal_mode(tmp_path):
    j = Journal(tmp_path / "j.sqlite")
    assert j._db.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
