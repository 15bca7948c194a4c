"""Behaviour cloning (``yihaosun1124/OfflineRL-Kit`` ``offlinerlkit/policy/model_free/bc.py``,
``run_example/run_bc.py``).

Deterministic actor max_a·tanh(MLP(s)), loss mean over batch and action dims of (π(s) − a)², Adam 3e-4,
[256, 256], torch-default init, no schedule. +COCOA swaps in the bilinear actor fed with anchors of s.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

from cocoa_jax.algos.common import (
    AlgoConfig,
    AnchorFn,
    PolicyParams,
    RunDefaults,
    TrainState,
    adam,
    batch_anchors,
    init_train_state,
    policy_anchors,
    sgd_step,
)
from cocoa_jax.networks import NetConfig, make_actor

Array = jax.Array

# BC+COCOA has no reference sizes (the paper reports BC alone only): our choice mirrors the COCOA sizes
# used for IQL/MOPO/MOBILE (f/g [64, 64] -> T·d = 64·4, post-bilinear [100, 100]), torch init.
BC_COCOA_NET = NetConfig(cocoa=True, hidden_dims=(100, 100), tr_hidden_dims=(64, 64), embedding_dim=4, init="torch")


# run_bc.py defaults: 200 epochs of 1000 updates, 20 evaluation episodes per epoch.
RUN_DEFAULTS = RunDefaults(epochs=200, eval_episodes=20)
# Config fields that may differ between the lanes of one program (cocoa_jax.train.lanes): used only as
# numbers inside the update, so they can be traced per lane.
LANE_FIELDS = ("lr",)


@dataclasses.dataclass(frozen=True)
class BCConfig(AlgoConfig):
    lr: float = 3e-4  # run_bc.py --actor-lr

    algo_name = "bc"

    def net_config(self) -> NetConfig:
        if self.net is None and self.cocoa:
            return BC_COCOA_NET
        return super().net_config()


class BCState(struct.PyTreeNode):
    actor: TrainState
    cocoa: Any  # frozen anchor models (cocoa.anchors.CocoaState) or None
    step: Array


def bc_loss(pred: Array, actions: Array) -> Array:
    """mean over batch and action dims of (π(s) − a)²."""
    return jnp.mean((pred - actions) ** 2)


def _actor(config: BCConfig, act_dim: int):
    return make_actor(config.net_config(), act_dim, "deterministic", config.max_action)


def init(key: Array, config: BCConfig, obs_dim: int, act_dim: int, cocoa_state: Any = None) -> BCState:
    obs = jnp.zeros((1, obs_dim))
    params = _actor(config, act_dim).init(key, obs, anchor=obs if config.cocoa else None)
    return BCState(init_train_state(params, adam(config.lr)), cocoa_state, jnp.zeros((), jnp.int32))


def make_update(config: BCConfig, act_dim: int):
    actor, tx = _actor(config, act_dim), adam(config.lr)

    def update(state: BCState, batch, key: Array) -> tuple[BCState, dict]:
        anc, _ = batch_anchors(batch, config.cocoa, need_next=False)

        def loss_fn(p):
            pred = actor.apply(p, batch.observations, anchor=anc)
            loss = bc_loss(pred, batch.actions)
            return loss, {"actor_loss": loss, "action_mean": jnp.mean(pred)}

        actor_ts, metrics = sgd_step(state.actor, tx, loss_fn)
        return state.replace(actor=actor_ts, step=state.step + 1), metrics

    return update


def make_act(config: BCConfig, act_dim: int, anchor_fn: AnchorFn | None = None):
    actor = _actor(config, act_dim)

    def act(pp: PolicyParams, obs: Array, key: Array | None = None, deterministic: bool = True) -> Array:
        # BC is deterministic: `deterministic` and `key` only matter for the anchors (heuristic mode).
        return actor.apply(pp.actor, obs, anchor=policy_anchors(config.cocoa, anchor_fn, pp, obs, key))

    return act


def policy_params(state: BCState) -> PolicyParams:
    return PolicyParams(state.actor.params, state.cocoa)
