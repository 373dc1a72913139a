"""Cell-level fault handling over the real protocols: protective stop and e-stop latch the cell;
leaving them needs an explicit reset through CONNECTING; motion tasks need a calibration."""
import json
import subprocess
import sys
import time

from cellctl.drivers.sim.ur_controller import inject

SMALL = ["sim.world.boxes.grid=[2, 1]", "sim.world.boxes.layers=1"]
REQ = {"schema": 1, "type": "depalletize", "params": {"box_size": [0.40, 0.30, 0.25]}}


def wait_state(client, states, timeout=30):
    end = time.monotonic() + timeout
    st = None
    while time.monotonic() < end:
        st = client.status(timeout=1.0)
        if st and st["state"] in states:
            return st
        time.sleep(0.1)
    raise AssertionError(f"state {st and st['state']} not in {states} after {timeout} s")


def test_protective_stop_and_estop_latch_until_reset(make_cell):
    cell = make_cell("127.0.0.6", overrides=SMALL).start()
    c = cell.client
    host, port = c.status()["devices"]["sim"]["ur_control"].rsplit(":", 1)
    port = int(port)
    r = c.submit({**REQ, "request_id": "ps-1"})
    end = time.monotonic() + 60
    while time.monotonic() < end and not cell.db_rows("SELECT 1 FROM steps WHERE task_id=? AND name='approach'",
                                                       (r["task_id"],)):
        time.sleep(0.05)
    inject(host, port, "protective_stop")
    res = c.wait_result(r["task_id"], timeout=30)
    assert res["status"] == "failed"
    st = wait_state(c, {"FAULT"})
    assert "PROTECTIVE" in (st["fault"] or "").upper() or "protective" in res["error"].lower()
    # latched: new tasks are refused with the reason, nothing journaled
    rej = c.submit({**REQ, "request_id": "ps-2"})
    assert rej["accepted"] is False and "FAULT" in rej["error"]
    assert not cell.db_rows("SELECT 1 FROM tasks WHERE request_id='ps-2'")
    # the interrupted motion step is marked failed, not left 'sent'
    assert not cell.db_rows("SELECT 1 FROM steps WHERE status='sent'")
    inject(host, port, "clear_protective_stop")
    assert c.control("reset")["ok"]
    wait_state(c, {"IDLE"}, timeout=60)

    # e-stop: the cell goes to ESTOP; reset is refused while the robot reports it
    inject(host, port, "estop", kind="robot")
    wait_state(c, {"ESTOP"})
    r2 = c.control("reset")
    assert r2["ok"] is False and "estop_clear" in r2["error"]
    assert c.status()["state"] == "ESTOP"
    inject(host, port, "estop_release")
    # the e-stop is never cleared remotely by the cell: the operator releases it, then resets
    end = time.monotonic() + 20
    while time.monotonic() < end:
        r3 = c.control("reset")
        if r3["ok"]:
            break
        time.sleep(0.5)
    assert r3["ok"], r3
    wait_state(c, {"IDLE"}, timeout=60)
    # and the cell works again
    r4 = c.submit({**REQ, "request_id": "after-reset"})
    assert c.wait_result(r4["task_id"], timeout=150)["status"] == "succeeded"
    assert cell.terminate() == 0


def test_motion_tasks_refused_without_calibration(make_cell, tmp_path):
    cell = make_cell("127.0.0.7", overrides=[*SMALL, "calibration=[]"]).start()
    r = cell.client.submit({**REQ, "request_id": "nocal"})
    assert r["accepted"] is False and "calibration" in r["error"]
    assert cell.db_rows("SELECT COUNT(*) FROM tasks")[0][0] == 0
    # the WMS integrator's command-line client sees the same
    task = tmp_path / "task.json"
    task.write_text(json.dumps({**REQ, "request_id": "nocal-cli"}))
    conn = ["--cell", cell.cell_id, "--connect", cell.endpoint]
    p = subprocess.run([sys.executable, "-m", "cellctl", "submit", str(task), *conn], capture_output=True, text=True,
                       timeout=60)
    assert p.returncode == 2 and json.loads(p.stdout)["accepted"] is False
    p = subprocess.run([sys.executable, "-m", "cellctl", "status", *conn], capture_output=True, text=True, timeout=60)
    assert p.returncode == 0 and json.loads(p.stdout)["state"] == "IDLE"
    assert cell.terminate() == 0
