"""End to end over the real protocols: a WMS task on zenoh ends in real picks in the simulated cell
(ur_rtde -> fake UR controller over RTDE, Aravis -> fake GigE Vision ToF camera)."""
import json
import subprocess
import sys
import time


SMALL = ["sim.world.boxes.grid=[2, 1]", "sim.world.boxes.layers=1"]
REQ = {"schema": 1, "type": "depalletize", "params": {"box_size": [0.40, 0.30, 0.25]}}


def test_depalletize_small_pallet_and_bad_input(make_cell):
    cell = make_cell("127.0.0.2", overrides=SMALL).start()
    c = cell.client
    # --- bad input: rejected with a reason, nothing journaled, daemon keeps serving
    bad = [
        (b"{not json", "malformed JSON"),
        (json.dumps({**REQ, "request_id": "b1", "type": "teleport"}).encode(), "unknown task type"),
        (json.dumps({**REQ, "request_id": "b2", "params": {}}).encode(), "box_size is required"),
        (json.dumps({**REQ, "request_id": "b3", "params": {"box_size": [0.4, -0.3, 0.25]}}).encode(), "positive"),
        (json.dumps({**REQ, "request_id": "b4", "params": {"box_size": [0.4, 0.3]}}).encode(), "three numbers"),
        (json.dumps({**REQ, "request_id": "b5", "params": {"box_size": [400, 300, 250]}}).encode(), "metres"),
        (json.dumps({**REQ, "request_id": "b6", "params": {"box_size": [0.4, 0.3, 0.25], "count": -1}}).encode(), "count"),
        (json.dumps({**REQ, "request_id": "b7", "pad": "x" * 70000}).encode(), "too large"),
    ]
    for raw, reason in bad:
        r = c.submit(raw)
        assert r is not None and r["accepted"] is False and reason in r["error"], (reason, r)
    assert cell.db_rows("SELECT COUNT(*) FROM tasks")[0][0] == 0
    assert c.status()["state"] == "IDLE"

    # --- a real task; the same request twice is one task
    req = {**REQ, "request_id": "wms-0001"}
    r1 = c.submit(req)
    r2 = c.submit(req)
    assert r1["accepted"] and r2 == r1
    # acknowledged => journaled
    assert cell.db_rows("SELECT status FROM tasks WHERE task_id=?", (r1["task_id"],))
    res = c.wait_result(r1["task_id"], timeout=150)
    assert res is not None and res["status"] == "succeeded", res
    assert len(res["items"]) == 2
    w = cell.world()
    snap, events = w.snapshot(), w.events()
    w.close()
    assert all(b["state"] == "placed" for b in snap["boxes"])
    ok = [e for e in events if e["ok"]]
    assert len(ok) == 2 and max(e["error_mm"] for e in ok) < 10.0
    # every motion step was journaled before it was sent and marked done after
    steps = cell.db_rows("SELECT name, status FROM steps WHERE task_id=?", (r1["task_id"],))
    assert steps and all(s == "done" for _, s in steps)
    assert [n for n, _ in steps].count("grip") == 2
    # late reader: the result is answerable as a query
    assert c.result(r1["task_id"])["status"] == "succeeded"
    # the same request_id after completion still maps to the same task and does not run again
    assert c.submit(req)["task_id"] == r1["task_id"]
    assert cell.db_rows("SELECT COUNT(*) FROM tasks")[0][0] == 1
    # an empty pallet with an expected count is a task failure reported to the WMS, not a cell fault
    r3 = c.submit({**REQ, "request_id": "wms-0002", "params": {"box_size": [0.4, 0.3, 0.25], "count": 1}})
    res3 = c.wait_result(r3["task_id"], timeout=60)
    assert res3["status"] == "failed" and "expected 1" in res3["error"]
    assert c.status()["state"] == "IDLE"
    assert cell.terminate() == 0


def test_sigterm_stops_robot_and_nothing_is_lost(make_cell, tmp_path):
    journal = str(tmp_path / "j.sqlite")
    cell = make_cell("127.0.0.3", journal, overrides=SMALL).start()
    c = cell.client
    a = c.submit({**REQ, "request_id": "run-a"})
    b = c.submit({**REQ, "request_id": "run-b"})
    assert a["accepted"] and b["accepted"]
    # wait until the first task is moving the robot
    end = time.monotonic() + 60
    while time.monotonic() < end:
        if cell.db_rows("SELECT COUNT(*) FROM steps WHERE task_id=? AND name='approach'", (a["task_id"],))[0][0]:
            break
        time.sleep(0.1)
    else:
        raise AssertionError("task never started moving")
    t0 = time.monotonic()
    assert cell.terminate() == 0
    assert time.monotonic() - t0 < 30
    rows = dict(cell.db_rows("SELECT task_id, status FROM tasks"))
    assert rows[a["task_id"]] == "failed"          # interrupted, not left 'running'
    assert rows[b["task_id"]] == "accepted"        # acknowledged, still queued
    assert not cell.db_rows("SELECT * FROM steps WHERE status='sent'")
    # restart on the same journal: the queued task runs, the interrupted one is not replayed
    cell2 = make_cell("127.0.0.3", journal, overrides=SMALL).start()
    res = cell2.client.wait_result(b["task_id"], timeout=150)
    assert res["status"] == "succeeded" and len(res["items"]) == 2
    assert cell2.client.result(a["task_id"])["status"] == "failed"
    assert cell2.terminate() == 0


def test_cancel_running_task(make_cell):
    cell = make_cell("127.0.0.4", overrides=SMALL).start()
    c = cell.client
    r = c.submit({**REQ, "request_id": "to-cancel"})
    end = time.monotonic() + 60
    while time.monotonic() < end and not cell.db_rows("SELECT 1 FROM steps WHERE task_id=?", (r["task_id"],)):
        time.sleep(0.1)
    assert c.cancel(r["task_id"])["cancelled"] is True
    res = c.wait_result(r["task_id"], timeout=30)
    assert res["status"] == "cancelled"
    st = c.status()
    assert st["state"] == "IDLE" and st["task"] is None
    assert c.cancel("nosuchtask")["cancelled"] is False
    assert cell.terminate() == 0


def test_config_error_exits_2_before_touching_devices():
    p = subprocess.run([sys.executable, "-m", "cellctl", "run", "--set", "robot.payload_kg=-1",
                        "--set", "sim.ur.host=127.0.0.5"], capture_output=True, text=True, timeout=60)
    assert p.returncode == 2
    assert "robot.payload_kg" in p.stderr
    assert "ur-sim" not in p.stderr and "configuring" not in p.stderr
