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


def test_an_option_added_since_at_none_changes_nothing(tmp_path):
    path = tmp_path / "x.provenance.json"
    assert record_or_compare(path, {"matcher": {"name": "mgnet", "threshold": None}}) is None
    assert record_or_compare(path, {"matcher": {"name": "mgnet", "threshold": None, "new": None}}) is None
    assert record_or_compare(path, {"matcher": {"name": "mgnet", "threshold": None, "new": 15}}) is not None
    assert record_or_compare(path, {"matcher": {"name": "mgnet"}}) is not None  # an option gone is a change
    assert record_or_compare(path, {"matcher": {"name": "mgnet", "threshold": None}, "other": None}) is None


def test_run_record_names_machine_commit_weights_and_command(tmp_path):
    from mgnet_hloc.provenance import file_digest, run_record

    weights = tmp_path / "w.pt"
    weights.write_bytes(b"abc")
    record = run_record(weights)
    assert record["cores"] >= 1 and record["cpu"] and record["torch"]
    assert record["weights_sha256"] == {
        str(weights): "ba7816bf8f01cfea414140de5dae2223b00361a396177a9cb410ff61f20015ad"  # sha256("abc")
    }
    assert file_digest(weights) == record["weights_sha256"][str(weights)]
    assert record["command"] and record["date"]
    assert record["commit"] is None or len(record["commit"].split("-")[0]) == 40
    assert run_record()["weights_sha256"] == {}
    json.dumps(record)  # a results file can hold it as it is
