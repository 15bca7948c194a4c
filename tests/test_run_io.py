"""The run logger's files, with and without the optional tensorboardX (extra ``tb``)."""

import importlib.util
import json
import sys

import pytest

from cocoa_jax.run_io import RunLogger

ROW = {"epoch": 1, "metrics": {"loss": [0.5, 0.25]}, "score": [10.0, 20.0]}


def _log(workdir):
    logger = RunLogger(workdir, num_seeds=2)
    logger.write(ROW)
    logger.close()
    return sorted(p.name for p in workdir.iterdir())


def test_without_tensorboardx_the_jsonl_and_csv_logs_are_still_written(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "tensorboardX", None)  # `import tensorboardX` raises ImportError
    assert _log(tmp_path) == ["metrics.csv", "metrics.jsonl"]
    assert json.loads((tmp_path / "metrics.jsonl").read_text()) == ROW
    assert (tmp_path / "metrics.csv").read_text().splitlines() == [
        "epoch,seed,loss,score,return,length",
        "1,0,0.5,10.0,,",
        "1,1,0.25,20.0,,",
    ]


@pytest.mark.skipif(importlib.util.find_spec("tensorboardX") is None, reason="tensorboardX (extra tb) not installed")
def test_with_tensorboardx_the_events_go_to_tb(tmp_path):
    assert _log(tmp_path) == ["metrics.csv", "metrics.jsonl", "tb"]
    assert any((tmp_path / "tb").iterdir())
