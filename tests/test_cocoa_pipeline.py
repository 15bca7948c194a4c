"""fit_cocoa's stage checkpoints: a fit stopped (or killed) after an ensemble resumes from it to the same models."""

import jax
import numpy as np
import pytest

from cocoa_jax import dynamics
from cocoa_jax.cocoa.anchor_seeker import SeekerConfig
from cocoa_jax.cocoa.pipeline import CocoaPipelineConfig, FitInterrupted, fit_cocoa
from cocoa_jax.run_io import CheckpointStore
from cocoa_jax.train.models import StageCheckpoints as _StageCheckpoints

CFG = CocoaPipelineConfig(
    dynamics_hidden=(8, 8),
    dynamics_members=3,
    dynamics_elites=2,
    dynamics_max_epochs=2,
    seeker=SeekerConfig(hidden_dims=(8,), max_epochs=2),
)


def _data(n=400, obs_dim=4, act_dim=2):
    rng = np.random.default_rng(0)
    obs = rng.normal(size=(n, obs_dim)).astype(np.float32)
    act = rng.uniform(-1, 1, size=(n, act_dim)).astype(np.float32)
    next_obs = (obs + 0.1 * np.tanh(act).sum(-1, keepdims=True)).astype(np.float32)
    return {"observations": obs, "actions": act, "next_observations": next_obs, "rewards": obs[:, 0].astype(np.float32)}


def test_fit_stops_between_ensembles_and_resumes_to_the_same_models(tmp_path, monkeypatch):
    data = _data()
    keys = jax.random.split(jax.random.key(3), 2)
    straight, straight_info = fit_cocoa(data, keys, 2, CFG)

    trained, asked = [], []
    real = dynamics.train_ensemble

    def counting(config, *a, **kw):
        trained.append("forward" if config.with_reward else "reverse")
        return real(config, *a, **kw)

    monkeypatch.setattr(dynamics, "train_ensemble", counting)

    def stop_before(stage, longest):
        asked.append((stage, longest))
        return stage == "reverse"

    stages = _StageCheckpoints(CheckpointStore(tmp_path / "checkpoints"))
    with pytest.raises(FitInterrupted) as stopped:
        fit_cocoa(data, keys, 2, CFG, cache=stages, stop_before=stop_before)
    assert stopped.value.stage == "reverse" and trained == ["forward"]
    # asked before each ensemble with the longest finished one so far (none before the first)
    assert asked[0] == ("forward", 0.0) and asked[1][0] == "reverse" and asked[1][1] > 0
    stage_dirs = lambda: sorted(p.name for p in (tmp_path / "checkpoints").glob("cocoa_stage_*"))
    assert stage_dirs() == ["cocoa_stage_forward"]

    resumed, info = fit_cocoa(data, keys, 2, CFG, cache=stages, stop_before=lambda *a: False)
    assert trained == ["forward", "reverse"]  # the forward ensemble came from its checkpoint
    assert info["forward"]["restored"] and "restored" not in info["reverse"]
    assert info["forward"]["epochs"] == straight_info["forward"]["epochs"]
    jax.tree.map(np.testing.assert_array_equal, resumed, straight)

    # With both ensembles saved, a third fit trains neither (nor asks to stop).
    again, _ = fit_cocoa(data, keys, 2, CFG, cache=stages, stop_before=lambda *a: pytest.fail("asked"))
    assert trained == ["forward", "reverse"]
    jax.tree.map(np.testing.assert_array_equal, again, straight)
    stages.clear()
    assert stage_dirs() == []


def test_forward_only_fit_is_the_full_fits_forward_ensemble():
    """MOPO / MOBILE alone fit only the forward ensemble: the same one their +COCOA run rolls out in."""
    data = _data()
    keys = jax.random.split(jax.random.key(5), 2)
    full, _ = fit_cocoa(data, keys, 2, CFG)
    forward, info = fit_cocoa(data, keys, 2, CFG, forward_only=True)
    assert forward.seeker_params is None and set(info) == {"forward"}
    jax.tree.map(np.testing.assert_array_equal, forward.model, full.model)


def test_revert_rule_reaches_both_ensembles_and_is_recorded_only_when_changed(tmp_path, monkeypatch):
    """dynamics_revert_each_epoch=False fits both ensembles with OfflineRL-Kit's upstream rule; the config.json
    of a run begun before the option existed still resumes (and shares its models) under the default, while
    models fitted under the other rule are refused."""
    import dataclasses
    import json

    from cocoa_jax.train import models
    from cocoa_jax.train.config import TrainConfig

    upstream = dataclasses.replace(CFG, dynamics_revert_each_epoch=False)
    seen = []
    real = dynamics.train_ensemble
    monkeypatch.setattr(
        dynamics, "train_ensemble", lambda config, *a, **kw: (seen.append(config), real(config, *a, **kw))[1]
    )
    fit_cocoa(_data(), jax.random.split(jax.random.key(1), 2), 2, upstream)
    assert [c.with_reward for c in seen] == [True, False] and not any(c.revert_each_epoch for c in seen)
    assert CocoaPipelineConfig().forward_config(11, 3).revert_each_epoch
    assert CocoaPipelineConfig().reverse_config(11, 3).revert_each_epoch

    base = dict(algo="mopo", task="hopper-medium-v2", cocoa=True)
    old = TrainConfig(**base).record()
    assert "dynamics_revert_each_epoch" not in old["cocoa_pipeline"]
    assert (
        TrainConfig(**base, cocoa_pipeline=upstream).record()["cocoa_pipeline"]["dynamics_revert_each_epoch"] is False
    )
    src = tmp_path / "src"
    (src / "checkpoints" / "cocoa_models").mkdir(parents=True)
    (src / "config.json").write_text(json.dumps({"train": old}))
    assert models._source_run(TrainConfig(**base, cocoa_models_from=str(src)))[1] == old
    other = dataclasses.replace(CocoaPipelineConfig(), dynamics_revert_each_epoch=False)
    with pytest.raises(ValueError, match=r"fitted with another \['cocoa_pipeline'\]"):
        models._source_run(TrainConfig(**base, cocoa_pipeline=other, cocoa_models_from=str(src)))
