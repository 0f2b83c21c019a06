"""ppt.report's JSON writer: a run stopped while it writes keeps the previous file."""

import json
from pathlib import Path

import pytest

from ppt.report import write_json


def test_a_write_stopped_halfway_keeps_the_previous_file(tmp_path, monkeypatch):
    path = write_json(tmp_path / "out" / "result.json", {"stage": 1})
    assert json.loads(path.read_text()) == {"stage": 1}
    real = Path.write_text

    def half_then_stop(self, text, *args, **kwargs):
        real(self, text[: len(text) // 2], *args, **kwargs)
        raise KeyboardInterrupt

    monkeypatch.setattr(Path, "write_text", half_then_stop)
    with pytest.raises(KeyboardInterrupt):
        write_json(path, {"stage": 2, "more": list(range(100))})
    monkeypatch.undo()
    assert json.loads(path.read_text()) == {"stage": 1}
    write_json(path, {"stage": 2})
    assert json.loads(path.read_text()) == {"stage": 2} and [p.name for p in path.parent.iterdir()] == ["result.json"]
