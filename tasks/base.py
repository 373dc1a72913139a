"""Task interface: each task type is a class with a typed Config, perceive() and execute()."""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Callable, Protocol

import numpy as np


@dataclass
class TaskContext:
    """What a task may use. Tasks never touch zenoh; they talk to devices through this."""

    task_id: str
    params: dict
    config: Any                       # the whole cellctl.config.Config (read-only)
    camera: Any = None                # drivers.base.Camera
    camera_name: str = ""
    robot: Any = None                 # drivers.base.Robot
    gripper: Any = None               # drivers.base.Gripper
    T_base_camera: np.ndarray | None = None   # from the calibration (eye-to-hand) or robot pose (eye-in-hand)
    T_tool_camera: np.ndarray | None = None   # eye-in-hand
    # run(step_name, detail_dict, fn): journals the step before, runs fn, marks it done after
    step: Callable[[str, dict, Callable[[], Any]], Any] | None = None
    report: Callable[[dict], None] | None = None      # append one item to the task result
    cancelled: Callable[[], bool] = lambda: False
    state: dict = field(default_factory=dict)         # per-task scratch kept across perceive/execute
    acquire: Callable[[], Any] | None = None          # capture a fresh frame now (also sets ctx.frame)
    frame: Any = None                                 # the frame the daemon captured for this cycle (ACQUIRING)


@dataclass
class Perception:
    ok: bool
    objects: list = field(default_factory=list)
    reason: str = ""
    frame: Any = None
    info: dict = field(default_factory=dict)


@dataclass
class StepResult:
    ok: bool
    items: list = field(default_factory=list)
    reason: str = ""


class Task(Protocol):
    name: str

    def __init__(self, ctx: TaskContext) -> None: ...

    @staticmethod
    def validate_params(params: dict, config: Any) -> dict:
        """Check a request's params; return normalised params or raise ValueError(reason)."""

    def perceive(self, ctx: TaskContext) -> Perception: ...

    def execute(self, ctx: TaskContext, perception: Perception) -> StepResult: ...

    def done(self, ctx: TaskContext) -> bool: ...


# task type name -> "module:Class"
TASKS = {
    "depalletize": "cellctl.tasks.depalletize:DepalletizeTask",
    "locate": "cellctl.tasks.locate:LocateTask",
    "pick_pin": "cellctl.tasks.pick_pin:PickPinTask",
    "recognize": "cellctl.tasks.recognize:RecognizeTask",
    "pick": "cellctl.tasks.pick:PickTask",
}


def task_class(type_name: str):
    import importlib

    try:
        target = TASKS[type_name]
    except KeyError:
        raise ValueError(f"unknown task type {type_name!r}; known: {', '.join(sorted(TASKS))}") from None
    mod, cls = target.split(":")
    try:
        return getattr(importlib.import_module(mod), cls)
    except ModuleNotFoundError:
        raise ValueError(f"task type {type_name!r} is not available in this build") from None
