"""Command-line plumbing shared by the simulated devices: port arguments and serve-until-SIGTERM."""
from __future__ import annotations

import argparse
from typing import Callable

from cellctl.stopsignal import StopSignal


def port_arg(text: str) -> int:
    """argparse type: a TCP port 0..65535 (0 = pick a free one)."""
    try:
        p = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a port number: {text!r}") from None
    if not 0 <= p <= 65535:
        raise argparse.ArgumentTypeError(f"port must be 0..65535, got {p}")
    return p


def serve_until_signalled(close: Callable[[], None]) -> int:
    """Print READY, block until SIGTERM or Ctrl-C, then call ``close``. Returns the exit code 0."""
    stop = StopSignal()
    print("READY", flush=True)
    stop.wait()
    close()
    return 0
