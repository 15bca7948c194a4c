"""Offline RL algorithms (BC, CQL, IQL; model-based MOPO, MOBILE), alone or +COCOA, as pure vmappable functions.

Each algorithm module (``bc``, ``cql``, ``iql``, ``mopo``, ``mobile``) has a typed frozen config, a ``flax.struct``
state and

* ``init(key, config, obs_dim, act_dim, cocoa_state=None) -> state``
* ``RUN_DEFAULTS``: the reference run's epochs, evaluation episodes, data convention and reward scaling
* ``make_update(config, act_dim)`` -> ``update(state, batch, key) -> (state, metrics)``
* ``make_act(config, act_dim, anchor_fn=None)`` -> ``act(policy_params, obs, key, deterministic=True)``
* ``policy_params(state) -> PolicyParams``
* optionally ``make_collect(config, obs_dim, act_dim, anchor_fn)`` -> :class:`ModelRollouts`

:func:`make_algorithm` binds all of it into one :class:`Algorithm`. ``batch`` is a ``cocoa_jax.data.Batch``,
or for +COCOA an :class:`AnchoredBatch` carrying the anchors of s and s' (:func:`with_anchors` fills one on
the fly). No Python control flow depends on traced values, so ``jax.vmap(update)`` over a leading seed
axis (and ``lax.scan`` over steps) just works.
"""

from cocoa_jax.algos import bc, cql, iql, mobile, model_based, mopo, sac_common
from cocoa_jax.algos.bc import BCConfig, BCState
from cocoa_jax.algos.common import (
    AlgoConfig,
    Algorithm,
    AnchoredBatch,
    ModelRollouts,
    PolicyParams,
    RunDefaults,
    TrainState,
    batch_anchors,
    cosine_per_epoch,
    real_rows,
    with_anchors,
)
from cocoa_jax.algos.cql import CQLConfig, CQLState
from cocoa_jax.algos.iql import IQLConfig, IQLState
from cocoa_jax.algos.mobile import MOBILEConfig
from cocoa_jax.algos.model_based import ModelBasedState
from cocoa_jax.algos.mopo import MOPOConfig
from cocoa_jax.algos.registry import (
    ALGORITHMS,
    CONFIGS,
    default_anchor_fn,
    lane_fields,
    make_algorithm,
    make_config,
    paper_config,
    register,
    registered,
    run_config,
    run_defaults,
)

__all__ = [
    "ALGORITHMS",
    "AlgoConfig",
    "Algorithm",
    "AnchoredBatch",
    "BCConfig",
    "BCState",
    "CONFIGS",
    "CQLConfig",
    "CQLState",
    "IQLConfig",
    "IQLState",
    "MOBILEConfig",
    "MOPOConfig",
    "ModelBasedState",
    "ModelRollouts",
    "PolicyParams",
    "RunDefaults",
    "TrainState",
    "batch_anchors",
    "bc",
    "cosine_per_epoch",
    "cql",
    "default_anchor_fn",
    "iql",
    "lane_fields",
    "make_algorithm",
    "make_config",
    "mobile",
    "model_based",
    "mopo",
    "paper_config",
    "real_rows",
    "register",
    "registered",
    "run_config",
    "run_defaults",
    "sac_common",
    "with_anchors",
]
