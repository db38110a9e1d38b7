import time

import pytest

from crdagger import workspace as ws


def test_latest_and_default_task(tmp_path, monkeypatch):
    monkeypatch.setenv("CRDAGGER_HOME", str(tmp_path))
    assert ws.default_task() == ws.DEFAULT_TASK
    with pytest.raises(ws.MissingStepError, match="crdagger collect --mode expert --task book-flip"):
        ws.latest_store("book-flip", "demos")
    a = ws.new_store_path("book-flip", "demos")
    a.mkdir()
    time.sleep(0.002)
    b = ws.new_store_path("book-flip", "demos")
    b.mkdir()
    ws.new_store_path("book-flip", "corrections").mkdir()
    assert ws.latest_store("book-flip", "demos") == b
    assert ws.default_task() == "book-flip"
    with pytest.raises(ws.MissingStepError, match="crdagger train --method base --task book-flip"):
        ws.latest_model("book-flip", "base")
    m = ws.new_model_dir("gear-insert", "compliant-residual")
    m.mkdir()
    assert ws.latest_model("gear-insert", "compliant-residual") == m
    assert ws.default_task() == "gear-insert"
