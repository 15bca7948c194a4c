"""Implicit Q-learning as OfflineRL-Kit runs it (``yihaosun1124/OfflineRL-Kit``
``offlinerlkit/policy/model_free/iql.py``, ``run_example/run_iql.py``).

One step, in the Kit's order:

1. V: q = min_j Q̄_j(s, a) (target critics); u = q − V(s); L_V = mean(|τ − 1[u ≤ 0]|·u²); step V;
2. Q: y = r + γ(1−d)·V_new(s') (no target V); L_Qi = mean((Q_i(s, a) − y)²); step both critics;
3. actor: A = q − V_new(s); w = min(exp(β·A), 100); L_π = −mean(w·log N(a | max_a·tanh(μ(s)), σ)); step;
4. Polyak on the target critics (τ = 0.005).

The actor's step does not depend on the Q step (it uses the target critics and V), so 2 and 3 commute.
``advantage_v="pre_update"`` gives CORL's variant (A from the V before this step's update).
The actor LR follows a per-epoch cosine over ``num_epochs`` (``lr_decay``); Q and V LRs are constant.
Rewards are *not* rescaled here: the Kit's ×1000/(R_max − R_min) is a dataset transform
(``cocoa_jax.data.scale_rewards_by_return_range``).
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

from cocoa_jax.algos import sac_common as sac
from cocoa_jax.algos.common import (
    AlgoConfig,
    AnchorFn,
    PolicyParams,
    RunDefaults,
    TrainState,
    adam,
    batch_anchors,
    cosine_per_epoch,
    flat_scalars,
    init_train_state,
    policy_anchors,
    sgd_step,
)
from cocoa_jax.networks import make_actor, make_critic, make_value

Array = jax.Array
ADVANTAGE_V = ("updated", "pre_update")
# run_iql.py (its defaults and normalize_rewards): 1000 epochs, 10 episodes, rewards ×1000/(R_max − R_min), and the
# actor's cosine LR spans the run.
RUN_DEFAULTS = RunDefaults(epochs=1000, eval_episodes=10, reward_scaling="return_range", schedule_spans_run=True)
# Config fields that may differ between the lanes of one program (cocoa_jax.train.lanes): used only as
# numbers inside the update, so they can be traced per lane (expectile None resolves to expectile_value).
LANE_FIELDS = ("expectile", "temperature")


@dataclasses.dataclass(frozen=True)
class IQLConfig(AlgoConfig):
    actor_lr: float = 3e-4
    critic_lr: float = 3e-4  # Q1, Q2
    value_lr: float = 3e-4
    gamma: float = 0.99
    tau: float = 0.005  # Polyak rate
    expectile: float | None = None  # τ_e; None -> 0.7 alone, 0.6 +COCOA (COCOA paper appendix)
    temperature: float = 3.0  # β, an inverse temperature: exp(β·A)
    exp_adv_max: float = 100.0  # clip of the advantage weights
    lr_decay: bool = True  # actor cosine LR (run_iql.py --lr-decay True)
    num_epochs: int = 1000  # cosine period in epochs
    steps_per_epoch: int = 1000
    advantage_v: str = "updated"  # 'updated' (Kit: V after this step's update) | 'pre_update' (CORL)
    dropout_rate: float | None = None  # Kit --dropout_rate default None; only None is supported
    num_critics: int = 2

    algo_name = "iql"

    def __post_init__(self):
        super().__post_init__()
        if self.dropout_rate is not None:
            raise ValueError("IQLConfig.dropout_rate: actor dropout is not implemented (the Kit default is None)")
        if self.advantage_v not in ADVANTAGE_V:
            raise ValueError(f"IQLConfig.advantage_v={self.advantage_v!r}: expected one of {ADVANTAGE_V}")
        if self.expectile is not None and not 0.0 < self.expectile < 1.0:
            raise ValueError(f"IQLConfig.expectile must lie in (0, 1), got {self.expectile}")

    @property
    def expectile_value(self) -> float:
        if self.expectile is not None:
            return self.expectile
        return 0.6 if self.cocoa else 0.7

    def actor_schedule(self):
        if not self.lr_decay:
            return self.actor_lr
        return cosine_per_epoch(self.actor_lr, self.num_epochs, self.steps_per_epoch)


class IQLState(struct.PyTreeNode):
    actor: TrainState
    critic: TrainState  # Q ensemble
    critic_target: Any
    value: TrainState
    cocoa: Any  # frozen anchor models (cocoa.anchors.CocoaState) or None
    step: Array


def expectile_loss(diff: Array, expectile: float) -> Array:
    """mean(w·u²), w = τ where u = q − V > 0, else 1 − τ (Kit ``torch.where(diff > 0, τ, 1 − τ)``)."""
    w = jnp.where(diff > 0, expectile, 1.0 - expectile)
    return jnp.mean(w * diff**2)


def advantage_weights(adv: Array, temperature: float, max_weight: float = 100.0) -> Array:
    """min(exp(β·A), max_weight), no gradient."""
    return jax.lax.stop_gradient(jnp.minimum(jnp.exp(temperature * adv), max_weight))


def _nets(config: IQLConfig, act_dim: int):
    net = config.net_config()
    return (
        make_actor(net, act_dim, "gaussian", config.max_action),
        make_critic(net, config.num_critics),
        make_value(net),
    )


def _txs(config: IQLConfig):
    return adam(config.actor_schedule()), adam(config.critic_lr), adam(config.value_lr)


def init(key: Array, config: IQLConfig, obs_dim: int, act_dim: int, cocoa_state: Any = None) -> IQLState:
    actor, critic, value = _nets(config, act_dim)
    tx_actor, tx_critic, tx_value = _txs(config)
    k_actor, k_critic, k_value = jax.random.split(key, 3)
    obs, act = jnp.zeros((1, obs_dim)), jnp.zeros((1, act_dim))
    anc = obs if config.cocoa else None
    critic_params = critic.init(k_critic, obs, act, anc)
    return IQLState(
        actor=init_train_state(actor.init(k_actor, obs, anchor=anc), tx_actor),
        critic=init_train_state(critic_params, tx_critic),
        # a real copy (the Kit's deepcopy after init): shared buffers would break buffer donation
        critic_target=jax.tree.map(jnp.copy, critic_params),
        value=init_train_state(value.init(k_value, obs, anchor=anc), tx_value),
        cocoa=cocoa_state,
        step=jnp.zeros((), jnp.int32),
    )


def make_update(config: IQLConfig, act_dim: int):
    actor, critic, value = _nets(config, act_dim)
    tx_actor, tx_critic, tx_value = _txs(config)
    expectile = config.expectile_value

    def update(state: IQLState, batch, key: Array) -> tuple[IQLState, dict]:
        anc, next_anc = batch_anchors(batch, config.cocoa)
        obs, act, next_obs = batch.observations, batch.actions, batch.next_observations
        r, d = flat_scalars(batch)
        q_target = jax.lax.stop_gradient(sac.min_q(critic.apply(state.critic_target, obs, act, anc)))

        # --- V: expectile regression on the target critics ---
        def value_loss(p):
            v = value.apply(p, obs, anchor=anc)
            loss = expectile_loss(q_target - v, expectile)
            return loss, (v, {"value_loss": loss, "v_mean": v.mean()})

        value_ts, (v_old, m_value) = sgd_step(state.value, tx_value, value_loss)

        # --- Q: target from the updated V at s' ---
        if config.advantage_v == "updated":
            # V_new at s' (Q target) and at s (advantage) in one pass over 2B rows: half the kernels.
            both = value.apply(
                value_ts.params,
                jnp.concatenate([next_obs, obs]),
                anchor=None if anc is None else jnp.concatenate([next_anc, anc]),  # pyright: ignore[reportArgumentType]
            )
            v_next, v_adv = both[: obs.shape[0]], both[obs.shape[0] :]
        else:
            v_next = value.apply(value_ts.params, next_obs, anchor=next_anc)
            v_adv = v_old
        y = jax.lax.stop_gradient(r + config.gamma * (1.0 - d) * v_next)

        def q_loss(p):
            q = critic.apply(p, obs, act, anc)  # [C, B]
            per = jnp.mean((q - y) ** 2, axis=1)
            m = {"critic_loss": per.sum(), "target_q_mean": y.mean()}
            for i in range(q.shape[0]):
                m[f"q{i + 1}_loss"] = per[i]
                m[f"q{i + 1}_mean"] = q[i].mean()
            return per.sum(), m

        critic_ts, m_critic = sgd_step(state.critic, tx_critic, q_loss)

        # --- actor: advantage-weighted log-likelihood of the dataset action ---
        w = advantage_weights(q_target - v_adv, config.temperature, config.exp_adv_max)

        def actor_loss(p):
            dist = actor.apply(p, obs, anchor=anc)
            loss = -jnp.mean(w * dist.log_prob(act))
            return loss, {
                "actor_loss": loss,
                "adv_weight_mean": w.mean(),
                "adv_weight_max": w.max(),
                "log_std_mean": dist.log_std.mean(),
            }

        actor_ts, m_actor = sgd_step(state.actor, tx_actor, actor_loss)

        new = state.replace(
            actor=actor_ts,
            critic=critic_ts,
            value=value_ts,
            critic_target=sac.polyak(state.critic_target, critic_ts.params, config.tau),
            step=state.step + 1,
        )
        return new, {**m_value, **m_critic, **m_actor}

    return update


def make_act(config: IQLConfig, act_dim: int, anchor_fn: AnchorFn | None = None):
    actor, _, _ = _nets(config, act_dim)

    def act(pp: PolicyParams, obs: Array, key: Array | None = None, deterministic: bool = True) -> Array:
        k_anchor, k_sample = (None, None) if key is None else jax.random.split(key)
        dist = actor.apply(pp.actor, obs, anchor=policy_anchors(config.cocoa, anchor_fn, pp, obs, k_anchor))
        if deterministic:
            return dist.mode()  # the mean, clipped to the action bounds
        if k_sample is None:
            raise ValueError("stochastic acting (deterministic=False) needs a key")
        # Kit select_action clips sampled actions to the bounds too
        return jnp.clip(dist.sample(k_sample), -config.max_action, config.max_action)

    return act


def policy_params(state: IQLState) -> PolicyParams:
    return PolicyParams(state.actor.params, state.cocoa)
