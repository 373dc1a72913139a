"""Child processes that must not outlive the process that started them.

A test fixture (or any supervisor) that starts a simulated device sets ``CELLCTL_PARENT_PID`` to
its own pid in the child's environment. The child calls :func:`bind_to_parent` first thing: on
Linux the kernel then sends it SIGTERM when that parent dies, however it dies (a crash in a native
library gives the parent no chance to stop its children), so a dead test run never leaves a fake
device holding a fixed address for the next one.
"""
from __future__ import annotations

import ctypes
import os
import signal
import sys

ENV = "CELLCTL_PARENT_PID"
_PR_SET_PDEATHSIG = 1


def child_env(env: dict | None = None) -> dict:
    """Environment for a child that should exit when the calling process dies."""
    return {**(os.environ if env is None else env), ENV: str(os.getpid())}


def bind_to_parent() -> bool:
    """Honour ``CELLCTL_PARENT_PID``: ask for SIGTERM on the parent's death. The variable is
    removed from this process's environment, so its own children are not bound to the wrong
    parent. Exits at once when the asking parent is already gone. Returns whether bound."""
    want = os.environ.pop(ENV, None)
    if not want or not sys.platform.startswith("linux"):
        return False
    try:
        pid = int(want)
    except ValueError:
        return False
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        if libc.prctl(_PR_SET_PDEATHSIG, int(signal.SIGTERM), 0, 0, 0) != 0:
            return False
    except (OSError, AttributeError):
        return False
    if os.getppid() != pid:      # the parent died before prctl took effect
        os._exit(1)
    return True
