"""Model-free offline RL algorithms (BC, CQL, IQL), alone or +COCOA, as pure vmappable functions.

Each algorithm module (``bc``, ``cql``, ``iql``) has a typed frozen config, a ``flax.struct`` state and

* ``init(key, config, obs_dim, act_dim, cocoa_state=None) -> state``
* ``make_update(config, act_dim, anchor_fn=None)`` -> ``update(state, batch, key) -> (state, metrics)``
* ``make_act(config, act_dim, anchor_fn=None)`` -> ``act(policy_params, obs, key, deterministic=True)``
* ``policy_params(state) -> PolicyParams``

:func:`make_algorithm` binds all of it into one :class:`Algorithm`. ``batch`` is a ``cocoa_jax.data.Batch``
or an :class:`AnchoredBatch` carrying precomputed anchors; +COCOA otherwise computes anchors with
``anchor_fn(state.cocoa, obs, key)``. No Python control flow depends on traced values, so
``jax.vmap(update)`` over a leading seed axis (and ``lax.scan`` over steps) just works.
"""

from cocoa_jax.algos import bc, cql, iql, sac_common
from cocoa_jax.algos.bc import BCConfig, BCState
from cocoa_jax.algos.common import (
    AlgoConfig,
    Algorithm,
    AnchoredBatch,
    PolicyParams,
    TrainState,
    cosine_per_epoch,
    resolve_anchors,
    with_anchors,
)
from cocoa_jax.algos.cql import CQLConfig, CQLState
from cocoa_jax.algos.iql import IQLConfig, IQLState
from cocoa_jax.algos.registry import ALGORITHMS, CONFIGS, default_anchor_fn, make_algorithm, make_config, paper_config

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
    "PolicyParams",
    "TrainState",
    "bc",
    "cosine_per_epoch",
    "cql",
    "default_anchor_fn",
    "iql",
    "make_algorithm",
    "make_config",
    "paper_config",
    "resolve_anchors",
    "sac_common",
    "with_anchors",
]
