"""The record of what an output was made from."""

import json
from pathlib import Path

from mgnet_hloc.provenance import record_or_compare


def test_record_written_once_then_compared(tmp_path):
    path = tmp_path / "x.provenance.json"
    assert record_or_compare(path, {"a": 1, "b": Path("p")}) is None
    assert json.loads(path.read_text()) == {"a": 1, "b": "p"}  # JSON form: paths as strings
    assert record_or_compare(path, {"b": Path("p"), "a": 1}) is None  # same content, any order
    assert record_or_compare(path, {"a": 2, "b": "p", "c": 0}) == "a: 1, now 2; c: None, now 0"
    assert json.loads(path.read_text()) == {"a": 1, "b": "p"}  # a difference writes nothing
