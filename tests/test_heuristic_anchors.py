"""+COCOA without anchor seeking (TrainConfig.anchor_mode="heuristic", the paper's ablation) through train()."""

import json

import jax
import numpy as np
import pytest

from cocoa_jax.networks import NetConfig
from cocoa_jax.train import TrainConfig, train
from cocoa_jax.train.models import heuristic_pools
from tests.helpers import TINY_RUN, log_rows, write_tiny_hopper

NET = NetConfig(cocoa=True, hidden_dims=(8,), tr_hidden_dims=(8,), embedding_dim=2)


def _cfg(path, **kw):
    base = dict(
        TINY_RUN,
        algo="bc",
        task="hopper-medium-v2",
        cocoa=True,
        anchor_mode="heuristic",
        epochs=3,
        checkpoint_every=1,
        dataset=str(path),
        algo_overrides=(("net", NET),),
    )
    return TrainConfig(**{**base, **kw})


def test_heuristic_anchor_runs_fit_nothing_and_resume_exactly(tmp_path):
    path = write_tiny_hopper(tmp_path / "hopper_medium-v2.hdf5")
    cfg = _cfg(path)
    straight = train(cfg, tmp_path / "straight", progress=False)
    assert straight["complete"] and np.all(np.isfinite(straight["last_k_score_per_seed"]))
    assert not (tmp_path / "straight" / "checkpoints" / "cocoa_models").exists()  # no dynamics, no seeker
    record = json.loads((tmp_path / "straight" / "config.json").read_text())
    assert record["cocoa"] == {"anchor_mode": "heuristic", "pool_per_seed": 588}  # its 588 transitions
    assert record["train"]["anchor_mode"] == "heuristic"
    # its randomness (anchors drawn per batch and per evaluation step) comes from the run's keys
    assert train(cfg, tmp_path / "resumed", progress=False, stop_after=2)["epoch"] == 2
    resumed = train(cfg, tmp_path / "resumed", progress=False)
    assert log_rows(tmp_path / "resumed") == log_rows(tmp_path / "straight")
    assert resumed["last_k_score_per_seed"] == straight["last_k_score_per_seed"]
    # a run with anchor seeking records no anchor_mode (runs begun before the field resume as they were)
    assert "anchor_mode" not in _cfg(path, anchor_mode="rollout").record()


def test_pools_are_distinct_dataset_states_per_seed():
    obs = np.arange(2 * 500 * 3, dtype=np.float32).reshape(1000, 3)  # two tasks of 500 rows each
    pools = heuristic_pools(obs, [0, 500], [500, 500], jax.random.split(jax.random.key(0), 2), pool=100)
    assert pools.pool.shape == (4, 100, 3)  # task-major slots: (task 0, seeds 0-1), (task 1, seeds 0-1)
    rows = np.asarray(pools.pool)[..., 0] / 3
    assert all(len(set(r)) == 100 for r in rows)  # without replacement
    assert rows[:2].max() < 500 <= rows[2:].min()  # each task's pools hold its own states
    assert not np.array_equal(rows[0], rows[1])  # the seeds draw their own


def test_heuristic_anchors_are_an_ablation_of_a_model_free_cocoa_run(tmp_path):
    path = write_tiny_hopper(tmp_path / "hopper_medium-v2.hdf5")
    with pytest.raises(ValueError, match="ablation of a model-free algorithm; got bc alone"):
        _cfg(path, cocoa=False)
    with pytest.raises(ValueError, match="got mopo"):
        _cfg(path, algo="mopo", algo_overrides=())
    with pytest.raises(ValueError, match="fits no models"):
        _cfg(path, cocoa_models_from=str(tmp_path))
