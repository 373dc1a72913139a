"""The cell daemon: wires config -> drivers -> machine -> bus; owns start-up, signals and shutdown.

Threads: zenoh callback threads answer queries (accepting = journaling); one worker thread runs
tasks one at a time and owns the motion SDKs; one monitor thread publishes status, checks state
timeouts and watches the robot's safety state.
"""
from __future__ import annotations

import json
import logging
import threading
import time
from typing import Any

import numpy as np

from cellctl import drivers, messages
from cellctl.bus import Bus
from cellctl.config import Config
from cellctl.errors import DeviceError, MotionRefused, PerceptionFailed
from cellctl.journal import Journal
from cellctl.machine import LATCHED, RUNNING, CellMachine, InvalidTransition, State
from cellctl.stopsignal import StopSignal
from cellctl.tasks.base import TaskContext, task_class

log = logging.getLogger(__name__)

MOTION_TASKS = {"depalletize", "pick_pin", "pick"}


class TaskCancelled(Exception):
    pass


class Daemon:
    def __init__(self, cfg: Config, *, sim_cell=None):
        self.cfg = cfg
        self.cell_id = cfg.cell.id
        self.journal = Journal(cfg.resolve(cfg.journal.path))
        self.machine = CellMachine.from_config(cfg.timeouts, guards={"estop_clear": self._estop_clear})
        self.bus = Bus(cfg.bus, self.cell_id)
        self.sim_cell = sim_cell
        self.cameras: dict[str, Any] = {}
        self.robot = None
        self.gripper = None
        self.T_base_camera: dict[str, np.ndarray] = {}
        self.T_tool_camera: dict[str, np.ndarray] = {}
        self.calibration_errors: dict[str, str] = {}
        self._stop = threading.Event()
        self._wake = threading.Event()
        self._status_changed = threading.Event()
        self._cancel: set[str] = set()
        self._current: dict | None = None
        self._lock = threading.RLock()
        self._threads: list[threading.Thread] = []
        self._accept_lock = threading.Lock()
        self.machine.listeners.append(self._on_transition)
        self.stopped_by_signal = False

    # ------------------------------------------------------------------ start-up
    def _on_transition(self, tr) -> None:
        log.info("state %s -> %s (%s)%s", tr.source.value, tr.target.value, tr.event,
                 f": {tr.reason}" if tr.reason else "")
        self._status_changed.set()
        self._wake.set()

    def _build_devices(self) -> None:
        for name, cam_cfg in self.cfg.cameras.items():
            if cam_cfg.type == "replay":   # relative paths are relative to the config file
                cam_cfg = cam_cfg.model_copy(update={"path": str(self.cfg.resolve(cam_cfg.path))})
            self.cameras[name] = drivers.make_camera(name, cam_cfg)
        if self.cfg.robot is not None:
            kw = {"base_dir": self.cfg._base_dir} if self.cfg.robot.type == "modbus" else {}
            self.robot = drivers.make_robot("robot", self.cfg.robot, workspace=self.cfg.workspace, **kw)
        if self.cfg.gripper is not None:
            kw = {"robot": self.robot} if self.cfg.gripper.type == "ur_tool_io" else {}
            self.gripper = drivers.make_gripper("gripper", self.cfg.gripper, **kw)

    def _load_calibrations(self) -> None:
        for c in self.cfg.calibration:
            try:
                if c.fixed_T_base_camera is not None:
                    self.T_base_camera[c.camera] = np.asarray(c.fixed_T_base_camera, dtype=float)
                elif c.fixed_T_tool_camera is not None:
                    self.T_tool_camera[c.camera] = np.asarray(c.fixed_T_tool_camera, dtype=float)
                elif c.file:
                    from cellctl.calibration.store import load_calibration
                    res = load_calibration(self.cfg.resolve(c.file))
                    serial = getattr(self.cfg.cameras[c.camera], "serial", None)
                    problems = res.problems(serial, mode=c.mode)
                    if problems:
                        raise ValueError("; ".join(problems))
                    (self.T_base_camera if res.mode == "eye-to-hand" else self.T_tool_camera)[c.camera] = np.asarray(res.T)
            except Exception as e:
                self.calibration_errors[c.camera] = f"calibration {c.file or ''} unusable: {e}"
                log.error("camera %s: %s", c.camera, self.calibration_errors[c.camera])

    def devices(self) -> list:
        return [*self.cameras.values(), *(d for d in (self.robot, self.gripper) if d is not None)]

    def _connect(self, again: bool = False) -> None:
        """CONNECTING: configure and activate every device, then IDLE (or FAULT). After a reset
        (``again``) each device is first deactivated and cleaned up, so it connects afresh."""
        if again:
            for dev in reversed(self.devices()):
                for step in (dev.deactivate, dev.cleanup):
                    try:
                        step()
                    except Exception as e:
                        log.info("%s: %s during reset: %s", dev.name, step.__name__, e)
        try:
            for dev in self.devices():
                if self._stop.is_set():
                    return
                log.info("configuring %s", dev.name)
                dev.configure()
                dev.activate()
            self.machine.fire("connected")
        except Exception as e:
            log.error("connecting failed: %s", e)
            self.machine.try_fire("fault", f"connecting failed: {e}")

    def start(self) -> None:
        for t in self.journal.recover():
            log.warning("task %s was interrupted by a previous stop; marked failed", t.task_id)
        self._load_calibrations()
        self._build_devices()
        self.bus.open()
        self.bus.serve(task=self._on_task, cancel=self._on_cancel, result=self._on_result,
                       status=lambda k, p: self.status(), control=self._on_control)
        self.machine.fire("configured")
        for target, name in ((self._monitor, "monitor"), (self._worker, "worker")):
            t = threading.Thread(target=target, name=name, daemon=True)
            t.start()
            self._threads.append(t)

    # ------------------------------------------------------------------ bus handlers
    def _on_task(self, key: str, payload: bytes | None) -> dict:
        try:
            req = messages.parse_task_request(payload, max_bytes=self.cfg.bus.max_request_bytes)
            cls = task_class(req.type)
            params = cls.validate_params(req.params, self.cfg)
        except ValueError as e:
            return messages.rejected_reply(str(e))
        state = self.machine.state
        if state in LATCHED or state is State.SHUTDOWN:
            return messages.rejected_reply(f"cell is in {state.value}"
                                           + (f" ({self.machine.fault_reason})" if self.machine.fault_reason else "")
                                           + "; an operator reset is required")
        if req.type in MOTION_TASKS:
            reason = self._motion_precondition()
            if reason:
                return messages.rejected_reply(reason)
        with self._accept_lock:
            task_id, created = self.journal.accept(req.request_id, req.type, params)   # durable before the ack
        if created:
            log.info("accepted task %s (%s, request %s)", task_id, req.type, req.request_id)
            self._wake.set()
        return messages.accepted_reply(task_id)

    def _motion_precondition(self) -> str:
        if self.robot is None:
            return "this cell has no robot configured"
        cam = self._task_camera_name()
        if cam is None:
            return "this cell has no camera configured"
        if cam not in self.T_base_camera and cam not in self.T_tool_camera:
            why = self.calibration_errors.get(cam, f"no valid calibration for camera {cam!r}")
            return f"motion tasks need a hand-eye calibration: {why}"
        return ""

    def _task_camera_name(self) -> str | None:
        return next(iter(self.cameras), None)

    def _on_cancel(self, key: str, payload: bytes | None) -> dict:
        parts = key.split("/")
        task_id = parts[-2] if len(parts) >= 2 else ""
        rec = self.journal.get(task_id)
        if rec is None:
            return {"cancelled": False, "error": f"unknown task {task_id!r}"}
        if rec.status in ("succeeded", "failed", "cancelled"):
            return {"cancelled": False, "error": f"task already {rec.status}"}
        with self._lock:
            running = self._current is not None and self._current["task_id"] == task_id
            if not running:
                try:
                    self.journal.set_status(task_id, "cancelled", "cancelled before it started")
                except ValueError as e:
                    return {"cancelled": False, "error": str(e)}
                self.bus.publish_result(task_id, self.journal.result(task_id))
                return {"cancelled": True, "task_id": task_id}
            self._cancel.add(task_id)
        if self.robot is not None:
            self.robot.stop()
        return {"cancelled": True, "task_id": task_id}

    def _on_result(self, key: str, payload: bytes | None) -> dict | None:
        return self.journal.result(key.rsplit("/", 1)[-1])

    def _on_control(self, key: str, payload: bytes | None) -> dict:
        try:
            cmd = json.loads(payload or b"{}").get("command")
        except (ValueError, AttributeError):
            return {"ok": False, "error": "expected {\"command\": \"reset\"|\"pause\"|\"resume\"}"}
        try:
            if cmd == "reset":
                self.machine.fire("reset", "operator reset")
                threading.Thread(target=self._connect, args=(True,), name="connect", daemon=True).start()
            elif cmd == "pause":
                self.machine.fire("pause", "operator pause")
                if self.robot is not None:
                    self.robot.stop()
            elif cmd == "resume":
                self.machine.fire("resume", "operator resume")
            else:
                return {"ok": False, "error": f"unknown command {cmd!r}"}
        except InvalidTransition as e:
            return {"ok": False, "error": str(e)}
        return {"ok": True, "state": self.machine.state.value}

    # ------------------------------------------------------------------ status / monitor
    def status(self) -> dict:
        devs = {}
        for d in self.devices():
            try:
                devs[d.name] = d.status()
            except Exception as e:
                devs[d.name] = {"error": str(e)}
        if self.sim_cell is not None:
            sc = self.sim_cell
            devs["sim"] = {"world": "%s:%d" % sc.world_address if sc.world_address else None,
                           "ur_control": "%s:%d" % sc.ur_control_address if sc.ur_control_address else None,
                           "alive": sc.alive()}
        cur = self._current
        return {"cell_id": self.cell_id, "state": self.machine.state.value,
                "state_age": round(time.monotonic() - self.machine.since, 3),
                "fault": self.machine.fault_reason or None,
                "task": dict(cur) if cur else None,
                "queued": len(self.journal.by_status("accepted")),
                "devices": devs, "stamp": time.time()}

    def _estop_clear(self) -> bool:
        if self.robot is None:
            return True
        try:
            return self.robot.safety().value != "ESTOP"
        except Exception:
            return False

    def _monitor(self) -> None:
        period = self.cfg.bus.status_period
        next_pub = 0.0
        while not self._stop.is_set():
            self._status_changed.wait(0.1)
            self.machine.check_timeout()
            if self.robot is not None and self.machine.state not in (State.BOOT, State.CONNECTING, State.SHUTDOWN):
                try:
                    safety = self.robot.safety().value
                except Exception:
                    safety = None
                if safety == "ESTOP" and self.machine.state is not State.ESTOP:
                    self.machine.try_fire("estop", "robot reports an emergency stop")
                elif safety in ("PROTECTIVE_STOP", "SAFEGUARD_STOP", "FAULT") and self.machine.state not in LATCHED:
                    self.machine.try_fire("fault", f"robot safety state {safety}")
            now = time.monotonic()
            if self._status_changed.is_set() or now >= next_pub:
                self._status_changed.clear()
                try:
                    self.bus.publish_status(self.status())
                except Exception:
                    log.exception("status publish failed")
                next_pub = now + period

    # ------------------------------------------------------------------ tasks
    def _worker(self) -> None:
        self._connect()
        while not self._stop.is_set():
            self._wake.wait(0.5)
            self._wake.clear()
            while not self._stop.is_set() and self.machine.state is State.IDLE:
                rec = self.journal.next_accepted()
                if rec is None:
                    break
                self._run_task(rec)

    def _check_cancel(self, task_id: str) -> None:
        if task_id in self._cancel:
            raise TaskCancelled()
        if self._stop.is_set():
            raise TaskCancelled()

    def _run_task(self, rec) -> None:
        task_id = rec.task_id
        cam_name = self._task_camera_name()
        camera = self.cameras.get(cam_name) if cam_name else None

        def step(name: str, detail: dict, fn):
            self._check_cancel(task_id)
            sid = self.journal.begin_step(task_id, name, detail)     # before it is sent
            try:
                out = fn()
            except BaseException as e:
                self.journal.end_step(sid, False, {"error": str(e)})
                raise
            self.journal.end_step(sid, True, out if isinstance(out, dict) else {})
            self._check_cancel(task_id)
            return out

        def report(item: dict) -> None:
            self.journal.add_item(task_id, item)
            with self._lock:
                if self._current:
                    self._current["items"] = self._current.get("items", 0) + 1
            self._status_changed.set()

        ctx = TaskContext(task_id=task_id, params=rec.params, config=self.cfg, camera=camera,
                          camera_name=cam_name or "", robot=self.robot, gripper=self.gripper,
                          T_base_camera=self.T_base_camera.get(cam_name), T_tool_camera=self.T_tool_camera.get(cam_name),
                          step=step, report=report, cancelled=lambda: task_id in self._cancel or self._stop.is_set())

        def acquire():
            frame = camera.capture(timeout=getattr(getattr(camera, "cfg", None), "timeout", 5.0))
            if ctx.T_tool_camera is not None and self.robot is not None:
                ctx.T_base_camera = self.robot.tcp_pose() @ ctx.T_tool_camera
            ctx.frame = frame
            return frame
        ctx.acquire = acquire

        with self._lock:
            self._current = {"task_id": task_id, "type": rec.type, "request_id": rec.request_id, "items": 0}
        status, error = "succeeded", None
        self.journal.set_status(task_id, "running")
        try:
            self.machine.fire("start_task", task_id)
            task = task_class(rec.type)(ctx)
            while True:
                self._check_cancel(task_id)
                if camera is not None:
                    acquire()
                self.machine.fire("acquired")
                perception = task.perceive(ctx)
                if not perception.ok:
                    status, error = "failed", f"perception failed: {perception.reason}"
                    break
                self.machine.fire("perceived")
                result = task.execute(ctx, perception)
                if not result.ok:
                    status, error = "failed", result.reason
                    break
                if task.done(ctx):
                    break
                self.machine.fire("step_done")
        except TaskCancelled:
            status, error = ("failed", "daemon stopped during the task") if self._stop.is_set() and task_id not in self._cancel \
                else ("cancelled", "cancelled by request")
            if self.robot is not None:
                self.robot.stop()
        except MotionRefused as e:
            status, error = "failed", f"motion refused: {e}"
        except PerceptionFailed as e:
            status, error = "failed", f"perception failed: {e}"
        except InvalidTransition as e:
            status, error = "failed", f"cell left the running state ({self.machine.state.value}): {self.machine.fault_reason or e}"
        except DeviceError as e:
            if task_id in self._cancel:
                status, error = "cancelled", f"cancelled by request (robot stopped): {e}"
            elif self._stop.is_set():
                status, error = "failed", f"daemon stopped during the task (robot stopped): {e}"
            else:
                status, error = "failed", f"device error: {e}"
                self.machine.try_fire("fault", f"{type(e).__name__}: {e}")
        except Exception as e:
            log.exception("task %s crashed", task_id)
            status, error = "failed", f"internal error: {type(e).__name__}: {e}"
            self.machine.try_fire("fault", f"task {task_id} crashed: {e}")
        finally:
            self.journal.set_status(task_id, status, error)
            with self._lock:
                self._current = None
                self._cancel.discard(task_id)
            if self.machine.state in RUNNING or self.machine.state is State.PAUSED:
                self.machine.try_fire("task_done", status)
            res = self.journal.result(task_id)
            log.info("task %s %s%s", task_id, status, f": {error}" if error else "")
            try:
                self.bus.publish_result(task_id, res)
            except Exception:
                log.exception("result publish failed")
            self._status_changed.set()

    # ------------------------------------------------------------------ shutdown
    def request_stop(self, *_):
        """Stop the robot at once, then let run_forever finish the journal and exit (on SIGTERM/SIGINT)."""
        self.stopped_by_signal = True
        self._stop.set()
        self._wake.set()
        if self.robot is not None:
            try:
                self.robot.stop()
            except Exception:
                pass

    def run_forever(self) -> int:
        stop = StopSignal()          # its handler takes no lock; request_stop runs here, not in it
        self.start()
        while not self._stop.is_set():
            if stop.wait(0.5):
                self.request_stop()
        self.shutdown()
        return 0

    def shutdown(self) -> None:
        self._stop.set()
        self._wake.set()
        for t in self._threads:
            t.join(timeout=30)
        self.machine.try_fire("shutdown", "daemon stopping")
        for d in reversed(self.devices()):
            try:
                d.shutdown()
            except Exception:
                log.exception("shutdown of %s failed", d.name)
        try:
            self.bus.publish_status(self.status())
        except Exception:
            pass
        self.bus.close()
        self.journal.close()
