import json
import logging

from services.common.logging import JsonFormatter


def test_json_formatter_emits_one_object_with_extras():
    record = logging.LogRecord("svc", logging.WARNING, __file__, 1, "hello %s", ("world",), None)
    record.session_id = "abc"
    out = json.loads(JsonFormatter().format(record))
    assert out["msg"] == "hello world"
    assert out["level"] == "WARNING"
    assert out["session_id"] == "abc"
    assert out["ts"].endswith("Z")
