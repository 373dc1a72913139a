"""TaskRequest envelope validation: every malformed request gets a reason."""
import json

import pytest

from cellctl.messages import MessageError, keys, parse_task_request

GOOD = {"schema": 1, "type": "depalletize", "params": {"box_size": [0.4, 0.3, 0.25]}, "request_id": "r-1"}


def test_good_request():
    r = parse_task_request(json.dumps(GOOD).encode())
    assert r.type == "depalletize" and r.params["box_size"] == [0.4, 0.3, 0.25] and r.request_id == "r-1"


@pytest.mark.parametrize("raw,reason", [
    (b"", "empty"),
    (b"{not json", "malformed JSON"),
    (b"[1,2]", "JSON object"),
    (json.dumps({**GOOD, "schema": 2}).encode(), "schema"),
    (json.dumps({**GOOD, "type": 5}).encode(), "type"),
    (json.dumps({**GOOD, "request_id": ""}).encode(), "request_id"),
    (json.dumps({**GOOD, "params": [1]}).encode(), "params"),
    (json.dumps({**GOOD, "extra": 1}).encode(), "unknown field"),
    (b'{"schema":1,"type":"depalletize","request_id":"x","params":{"box_size":[NaN,1,1]}}', "non-finite"),
])
def test_bad_requests_have_reasons(raw, reason):
    with pytest.raises(MessageError, match=reason):
        parse_task_request(raw)


def test_oversized_request():
    big = json.dumps({**GOOD, "params": {"pad": "x" * 100000}}).encode()
    with pytest.raises(MessageError, match="too large"):
        parse_task_request(big, max_bytes=65536)


def test_key_expressions_contract():
    k = keys("c7")
    assert k == {"task": "cellctl/c7/task", "cancel": "cellctl/c7/task/*/cancel", "status": "cellctl/c7/status",
                 "result": "cellctl/c7/result/*", "alive": "cellctl/c7/alive", "control": "cellctl/c7/control"}
