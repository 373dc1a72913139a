"""Bus message schemas (JSON): key expressions, TaskRequest parsing, replies, results, status.

Documented in docs/messages.md. Pure data: no zenoh, no logic beyond validation.
"""
from __future__ import annotations

import json
import math
import re
from dataclasses import dataclass

SCHEMA_VERSION = 1
_REQUEST_ID = re.compile(r"^[\x21-\x7e]{1,128}$")   # printable ASCII, no spaces
_TYPE = re.compile(r"^[a-z][a-z0-9_]{0,63}$")


class MessageError(ValueError):
    """A message that cannot be accepted; str(e) is the reason sent back."""


def keys(cell_id: str) -> dict[str, str]:
    """The cell's key expressions (contract)."""
    base = f"cellctl/{cell_id}"
    return {
        "task": f"{base}/task",
        "cancel": f"{base}/task/*/cancel",
        "status": f"{base}/status",
        "result": f"{base}/result/*",
        "alive": f"{base}/alive",
        "control": f"{base}/control",
    }


def result_key(cell_id: str, task_id: str) -> str:
    return f"cellctl/{cell_id}/result/{task_id}"


def cancel_key(cell_id: str, task_id: str) -> str:
    return f"cellctl/{cell_id}/task/{task_id}/cancel"


@dataclass(frozen=True)
class TaskRequest:
    type: str
    params: dict
    request_id: str
    schema: int = SCHEMA_VERSION

    def to_json(self) -> dict:
        return {"schema": self.schema, "type": self.type, "params": self.params, "request_id": self.request_id}


def _finite(obj, path="params") -> None:
    if isinstance(obj, float) and not math.isfinite(obj):
        raise MessageError(f"{path}: non-finite number")
    if isinstance(obj, dict):
        for k, v in obj.items():
            _finite(v, f"{path}.{k}")
    elif isinstance(obj, list):
        for i, v in enumerate(obj):
            _finite(v, f"{path}[{i}]")


def parse_task_request(raw: bytes | str | None, *, max_bytes: int = 65536) -> TaskRequest:
    """Validate the envelope of a TaskRequest. Raises MessageError(reason)."""
    if raw is None or len(raw) == 0:
        raise MessageError("empty request: expected a JSON TaskRequest")
    if len(raw) > max_bytes:
        raise MessageError(f"request too large: {len(raw)} bytes > {max_bytes}")
    try:
        obj = json.loads(raw)
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise MessageError(f"malformed JSON: {e}") from None
    if not isinstance(obj, dict):
        raise MessageError("request must be a JSON object")
    unknown = set(obj) - {"schema", "type", "params", "request_id"}
    if unknown:
        raise MessageError(f"unknown field(s): {', '.join(sorted(unknown))}")
    if obj.get("schema") != SCHEMA_VERSION:
        raise MessageError(f"schema must be {SCHEMA_VERSION}, got {obj.get('schema')!r}")
    t = obj.get("type")
    if not isinstance(t, str) or not _TYPE.match(t):
        raise MessageError(f"type must be a task type name, got {t!r}")
    rid = obj.get("request_id")
    if not isinstance(rid, str) or not _REQUEST_ID.match(rid):
        raise MessageError("request_id must be a string of 1-128 printable characters without spaces")
    params = obj.get("params", {})
    if not isinstance(params, dict):
        raise MessageError("params must be a JSON object")
    _finite(params)
    return TaskRequest(t, params, rid)


def accepted_reply(task_id: str) -> dict:
    return {"accepted": True, "task_id": task_id}


def rejected_reply(reason: str) -> dict:
    return {"accepted": False, "error": reason}


def encode(obj: dict) -> bytes:
    return json.dumps(obj, separators=(",", ":"), allow_nan=False).encode()
