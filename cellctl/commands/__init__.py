"""The sub-commands of `cellctl`, one module each with `add_arguments(parser)` and `run(args) -> int`."""
from __future__ import annotations

import json
import sys


def fail(command: str, msg: str, code: int = 2, *, as_json: bool = False, **fields) -> int:
    """Report that `cellctl COMMAND` failed: the message on stderr and, with --json, one JSON object
    ``{**fields, "error": msg}`` on stdout. Returns ``code`` (2 bad input, 3 no credible result)."""
    print(f"cellctl {command}: {msg}", file=sys.stderr)
    if as_json:
        print(json.dumps({**fields, "error": msg}))
    return code
