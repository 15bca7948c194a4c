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


def test_an_asynchronous_save_holds_what_the_caller_had_when_it_saved(tmp_path):
    """The next epoch donates (deletes) the state's device buffers and appends to the meta's lists while the
    background write runs: the step on disk is the state and meta at the save, like a synchronous save's."""
    import jax.numpy as jnp
    import numpy as np

    from cocoa_jax.run_io import CheckpointStore

    tree = {"w": jnp.arange(6.0).reshape(2, 3), "n": jnp.asarray([3, 4], jnp.int32)}
    expected = {k: np.asarray(v) for k, v in tree.items()}
    history = [{"epoch": 1, "metrics": {"loss": [0.5, 0.25]}}]
    store = CheckpointStore(tmp_path / "ckpt", asynchronous=True)
    store.save(1, tree, {"epoch": 1, "history": history})
    for leaf in tree.values():
        leaf.delete()  # what donation does to the buffers
    history[0]["score"] = [9.0, 9.0]  # a curve group scored later
    history.append({"epoch": 2, "metrics": {"loss": [0.1, 0.1]}})
    store.wait()
    template = {k: jnp.zeros_like(v) for k, v in expected.items()}
    restored, meta = CheckpointStore(tmp_path / "ckpt").restore_latest(template)
    for k, v in expected.items():
        np.testing.assert_array_equal(np.asarray(restored[k]), v)
    assert meta == {"epoch": 1, "history": [{"epoch": 1, "metrics": {"loss": [0.5, 0.25]}}]}
