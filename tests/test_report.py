"""ppt.report's JSON writer: a run stopped while it writes keeps the previous file."""

import json

import pytest

from ppt import report
from ppt.report import replace_atomically, write_json


def test_a_write_stopped_halfway_keeps_the_previous_file(tmp_path):
    path = write_json(tmp_path / "out" / "result.json", {"stage": 1})
    assert json.loads(path.read_text()) == {"stage": 1}

    def half_then_stop(f):
        f.write(json.dumps({"stage": 2, "more": list(range(100))}).encode()[:50])
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        replace_atomically(path, half_then_stop)
    assert json.loads(path.read_text()) == {"stage": 1}
    write_json(path, {"stage": 2})
    assert json.loads(path.read_text()) == {"stage": 2} and [p.name for p in path.parent.iterdir()] == ["result.json"]


def test_write_json_writes_through_the_atomic_replace(tmp_path, monkeypatch):
    path = write_json(tmp_path / "result.json", {"stage": 1})
    monkeypatch.setattr(report.os, "replace", lambda *args: (_ for _ in ()).throw(KeyboardInterrupt))
    with pytest.raises(KeyboardInterrupt):
        write_json(path, {"stage": 2})
    assert json.loads(path.read_text()) == {"stage": 1}
