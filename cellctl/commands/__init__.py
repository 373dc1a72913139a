"""The sub-commands of `cellctl`, one module each with `add_arguments(parser)` and `run(args) -> int`."""
from __future__ import annotations

import json
import math
import os
import sys
from pathlib import Path


def fail(command: str, msg: str, code: int = 2, *, as_json: bool = False, **fields) -> int:
    """Report that `cellctl COMMAND` failed: the message on stderr and, with --json, one JSON object
    ``{**fields, "error": msg}`` on stdout. Returns ``code`` (2 bad input, 3 no credible result)."""
    print(f"cellctl {command}: {msg}", file=sys.stderr)
    if as_json:
        print(dumps(fields | {"error": msg}))
    return code


def _finite_or_none(obj):
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: _finite_or_none(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_finite_or_none(v) for v in obj]
    return obj


def dumps(obj, **kw) -> str:
    """``obj`` as standard JSON text: a NaN or infinite number (which json.dumps would write as the
    non-standard NaN / Infinity that strict parsers refuse) becomes null."""
    try:
        return json.dumps(obj, allow_nan=False, **kw)
    except ValueError:
        return json.dumps(_finite_or_none(obj), allow_nan=False, **kw)


def emit_json(obj) -> None:
    """Print ``obj`` as the one JSON object of a --json run (standard JSON, see ``dumps``)."""
    print(dumps(obj))


def finite(value: float | None) -> bool:
    """True for a finite number (argparse's float() accepts 'nan' and 'inf')."""
    return value is not None and math.isfinite(value)


def check_writable(path, *, directory: bool = False) -> str | None:
    """Why ``path`` cannot be written as a file (or, ``directory``, made / used as a directory), or
    None when it can. Nothing is created: the nearest existing ancestor must be a writable directory."""
    p = Path(path)
    if p.exists():
        if directory and not p.is_dir():
            return f"{p}: exists and is not a directory"
        if not directory and p.is_dir():
            return f"{p}: is a directory"
        if not os.access(p, os.W_OK):
            return f"{p}: not writable"
        return None
    q = p.parent
    while not q.exists() and q != q.parent:
        q = q.parent
    if not q.is_dir():
        return f"{p}: cannot be created ({q} is not a directory)"
    if not os.access(q, os.W_OK | os.X_OK):
        return f"{p}: cannot be created ({q} is not writable)"
    return None


def occupied_cells(P, cell: float, enough: int) -> int:
    """Cells of side ``cell`` that the points ``P`` (N x 3) occupy: a scene in fewer cells of a
    method's sampling step than it needs cannot hold the part. Counted for clouds under 1000 points
    or under 20 cells across; for the others ``enough + 1`` is returned without counting."""
    import numpy as np

    P = np.asarray(P, dtype=float).reshape(-1, 3)
    if len(P) >= 1000 and float(np.ptp(P, axis=0).max()) >= 20 * cell:
        return enough + 1
    keys = np.floor((P - P.min(0)) / cell).astype(np.int64)
    return int(len(np.unique(keys, axis=0)))
