"""The COCOA preparation stages, in the reference order, for S seeds at once.

    forward ensemble  ─────────────────────────────────────────────┐
    reverse ensemble → anchor-seeking trajectories → anchor seeker ┴→ CocoaState [S]

(Stages A and B of ``runamu/compositional-conservatism``: ``run_example/run_mopo.py`` or ``run_mobile.py``
without ``--load_dynamics_path``, then ``run_example/run_anchor_seeker.py``.) Each stage trains S independent
models in one compiled program; seed i's models depend only on seed i's key. The result is what the +COCOA
algorithms close over: the frozen seeker params and forward ensemble of each seed.

The two ensembles take most of the time (on 1M rows and 4 seeds, ~130 s and ~210 s of ~370 s on an
H100), so each is saved to an optional ``StageCache`` once trained: a run killed later resumes from
the finished ensembles and gets the same models. The rollouts and the seeker (~30 s) are redone.
"""

from __future__ import annotations

import dataclasses
import logging
import time
from collections.abc import Callable
from typing import Any, Protocol

import jax
import jax.numpy as jnp
import numpy as np

from cocoa_jax import dynamics
from cocoa_jax.cocoa.anchor_seeker import SeekerConfig, train_anchor_seeker
from cocoa_jax.cocoa.anchors import CocoaState
from cocoa_jax.cocoa.reverse_rollout import ReverseRolloutConfig, generate_reverse_data
from cocoa_jax.prng import key_batch_shape, seed_keys

log = logging.getLogger(__name__)


@dataclasses.dataclass(frozen=True)
class CocoaPipelineConfig:
    """Settings of the preparation stages; defaults are the reference's."""

    dynamics_hidden: tuple[int, ...] = (200, 200, 200, 200)
    dynamics_members: int = 7
    dynamics_elites: int = 5
    dynamics_max_epochs: int | None = None  # None: train to early stop (reference)
    # True: COCOA's fork, every member restarts from its best weights after each epoch (load_save in the
    # loop); False: OfflineRL-Kit upstream, members train on and take their best weights once, at the end.
    dynamics_revert_each_epoch: bool = True
    reverse: ReverseRolloutConfig = ReverseRolloutConfig()
    seeker: SeekerConfig = SeekerConfig()

    def forward_config(self, obs_dim: int, act_dim: int) -> dynamics.EnsembleConfig:
        return dataclasses.replace(dynamics.forward_config(obs_dim, act_dim), **self._ensemble_overrides())

    def reverse_config(self, obs_dim: int, act_dim: int) -> dynamics.EnsembleConfig:
        return dataclasses.replace(dynamics.reverse_config(obs_dim, act_dim), **self._ensemble_overrides())

    def _ensemble_overrides(self) -> dict[str, Any]:
        hidden = tuple(self.dynamics_hidden)
        # The reference's per-layer decays are for 4 hidden layers; for another depth keep its first
        # hidden-layer values (repeating the last one) and its output-layer value.
        base = dynamics.EnsembleConfig(obs_dim=1, act_dim=1).weight_decays
        hidden_wd = [base[min(i, len(base) - 2)] for i in range(len(hidden))]
        return dict(
            hidden=hidden,
            weight_decays=tuple(hidden_wd) + (base[-1],),
            num_members=self.dynamics_members,
            num_elites=self.dynamics_elites,
            max_epochs=self.dynamics_max_epochs,
            revert_each_epoch=self.dynamics_revert_each_epoch,
        )


ENSEMBLE_STAGES = ("forward", "reverse")


class StageCache(Protocol):
    """Where ``fit_cocoa`` keeps finished ensembles: ``load`` returns ``(model, info)`` or None."""

    def load(self, stage: str, template: Any) -> tuple[Any, dict] | None: ...

    def save(self, stage: str, model: Any, info: dict) -> None: ...


class FitInterrupted(Exception):
    """``fit_cocoa`` stopped before an ensemble stage because ``stop_before`` said so; the stages
    finished before it are in the cache."""

    def __init__(self, stage: str):
        super().__init__(f"COCOA fitting stopped before the {stage} ensemble")
        self.stage = stage


def _ensemble_template(config: dynamics.EnsembleConfig, num_seeds: int):
    """Shapes of ``num_seeds`` stacked ensembles, as ``train_ensemble`` returns them (to restore one)."""
    return jax.eval_shape(
        jax.vmap(lambda k: dynamics.init_model(k, config)), jax.random.split(jax.random.key(0), num_seeds)
    )


def cocoa_state_template(
    cfg: CocoaPipelineConfig, obs_dim: int, act_dim: int, num_seeds: int, forward_only: bool = False
) -> CocoaState:
    """Shapes of the [S]-stacked CocoaState that ``fit_cocoa`` returns (to restore a saved one)."""
    forward = _ensemble_template(cfg.forward_config(obs_dim, act_dim), num_seeds)
    if forward_only:
        return CocoaState(seeker_params=None, model=forward)
    seeker = cfg.seeker.network(act_dim)
    seekers = jax.eval_shape(
        jax.vmap(lambda k: seeker.init(k, jnp.zeros((1, obs_dim)))), jax.random.split(jax.random.key(0), num_seeds)
    )
    return CocoaState(seeker_params=seekers, model=forward)


def fit_cocoa(
    data: dict[str, np.ndarray],
    key: jax.Array,
    num_seeds: int,
    cfg: CocoaPipelineConfig = CocoaPipelineConfig(),
    progress: bool = False,
    cache: StageCache | None = None,
    stop_before: Callable[[str, float], bool] | None = None,
    forward_only: bool = False,
) -> tuple[CocoaState, dict[str, Any]]:
    """Train forward + reverse ensembles and the anchor seeker for ``num_seeds`` seeds.

    Args:
      data: transitions with ``observations, actions, next_observations, rewards`` (the
        ``stored_next`` convention: dynamics need true next states on terminal rows).
      key: one key (stage keys are split from it, then per-seed keys inside each stage), or ``[S]`` keys,
        one per seed: seed i's stage keys then come from key i alone, so its models do not depend on S
        (the trainer passes keys derived from each seed's global index).
      cache: finished ensembles are saved here and taken from here instead of being trained again (the
        caller makes sure the cache belongs to the same data, config and keys).
      stop_before: ``(stage, longest_stage_s) -> bool``, asked before an ensemble that is not cached, with
        the longest ensemble stage so far (0 before the first); True raises ``FitInterrupted``.
      forward_only: stop after the forward ensemble (what MOPO / MOBILE alone need): the result has
        ``seeker_params=None`` and the same forward ensemble a full fit with these keys makes.

    Returns:
      ``(CocoaState with a leading [S] axis, info)``; info has per-stage timings and the dynamics'
      holdout MSE and epochs per seed.
    """
    obs_dim, act_dim = data["observations"].shape[1], data["actions"].shape[1]
    if key_batch_shape(key):  # [S] seed keys: stage keys per seed
        key = seed_keys(key, num_seeds, "fit_cocoa")  # checks the count
        k_fwd, k_rev, k_roll, k_seek = (jax.vmap(lambda k, i=i: jax.random.fold_in(k, i))(key) for i in range(4))
        roll_keys = k_roll
    else:
        k_fwd, k_rev, k_roll, k_seek = jax.random.split(key, 4)
        roll_keys = jax.random.split(k_roll, num_seeds)
    info: dict[str, Any] = {}

    def ensemble(stage: str, config: dynamics.EnsembleConfig, k: jax.Array):
        hit = cache.load(stage, _ensemble_template(config, num_seeds)) if cache is not None else None
        if hit is not None:
            log.info("%s ensemble restored from its stage checkpoint", stage)
            model, stage_info = hit
            return model, {**stage_info, "restored": True}
        longest = max((info[done]["seconds"] for done in ENSEMBLE_STAGES if done in info), default=0.0)
        if stop_before is not None and stop_before(stage, longest):
            raise FitInterrupted(stage)
        t0 = time.perf_counter()
        model, e_info = dynamics.train_ensemble(
            config, data, k, num_seeds=num_seeds, progress=progress, desc=f"{stage} dynamics"
        )
        stage_info = {
            "epochs": e_info["epochs"].tolist(),
            "holdout_mse": e_info["holdout_mse"].tolist(),
            "seconds": time.perf_counter() - t0,
        }
        if cache is not None:
            cache.save(stage, model, stage_info)
        return model, stage_info

    forward, info["forward"] = ensemble("forward", cfg.forward_config(obs_dim, act_dim), k_fwd)
    if forward_only:
        return CocoaState(seeker_params=None, model=forward), info
    reverse, info["reverse"] = ensemble("reverse", cfg.reverse_config(obs_dim, act_dim), k_rev)

    t0 = time.perf_counter()
    next_obs = jnp.asarray(data["next_observations"], jnp.float32)
    actions = jnp.asarray(data["actions"], jnp.float32)
    gen = jax.jit(jax.vmap(lambda m, k: generate_reverse_data(m, next_obs, actions, k, cfg.reverse)))
    reverse_data = gen(reverse, roll_keys)
    jax.block_until_ready(reverse_data)
    info["reverse_rollouts"] = {
        "transitions_per_seed": int(reverse_data.obs.shape[1]),
        "seconds": time.perf_counter() - t0,
    }

    t0 = time.perf_counter()
    seeker_params, s_info = train_anchor_seeker(reverse_data, k_seek, cfg.seeker, num_seeds=num_seeds)
    info["seeker"] = {"epochs": np.asarray(s_info["num_epochs"]).tolist(), "seconds": time.perf_counter() - t0}
    log.info("COCOA models ready: %s", info)
    return CocoaState(seeker_params=seeker_params, model=forward), info
