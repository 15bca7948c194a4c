"""Conservative Q-learning as OfflineRL-Kit runs it (``yihaosun1124/OfflineRL-Kit``
``offlinerlkit/policy/model_free/cql.py``, ``run_example/run_cql.py``).

One step, in the Kit's order:

1. actor: a, log π ~ π(s); L_π = mean(α·log π − min_j Q_j(s, a)), α from before this step;
2. α: L_α = −mean(log α·(log π + H)), α = exp(log α), **not clamped**;
3. TD target with the *updated* actor: y = r + γ(1−d)·min_j Q̄_j(s', a'), a' ~ π(s') (deterministic backup:
   no entropy term; ``max_q_backup``: max over N sampled a' per target critic, then min);
4. conservative term per critic, with N repeats of every state and the *updated* actor:
   v1 = Q(s, a_π) − log π(a_π|s), v2 = Q(s, a_π') − log π(a_π'|s') (next-state actions scored at s),
   v3 = Q(s, a_u) − log(0.5^d), a_u ~ U[−1, 1]^d; C = w·T·mean(logsumexp(v/T)) − w·mean Q(s, a);
5. L_Q_i = TD_i + C_i, then Polyak on both target critics.

Grouping of the logsumexp (``lse_grouping``):

* ``"per_row"`` (default, the Kit): its reshape to [B, N, 1] is a no-op, so the logsumexp runs over the
  3 values {v1, v2, v3} of each of the B·N repeated rows, then averages over all B·N rows (``CQLPolicy.learn``).
* ``"per_state"`` (original CQL, CORL): one logsumexp per state over all 3N values, averaged over B.

The two critics are one ``nn.vmap`` ensemble trained by one Adam on the summed losses. That equals the
Kit's two separate Adams: each critic's gradient comes only from its own loss, and Adam is elementwise.
"""

from __future__ import annotations

import dataclasses
import math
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
    flat_scalars,
    init_train_state,
    sgd_step,
)
from cocoa_jax.networks import make_actor, make_critic

Array = jax.Array
LSE_GROUPINGS = ("per_row", "per_state")


# run_cql.py defaults: 1000 epochs of 1000 updates, 10 evaluation episodes.
RUN_DEFAULTS = RunDefaults(epochs=1000, eval_episodes=10)
# Config fields that may differ between the lanes of one program (cocoa_jax.train.lanes): used only as
# numbers inside the update, so they can be traced per lane.
LANE_FIELDS = ("cql_weight", "temperature")


@dataclasses.dataclass(frozen=True)
class CQLConfig(AlgoConfig):
    actor_lr: float = 1e-4
    critic_lr: float = 3e-4
    alpha_lr: float = 1e-4
    gamma: float = 0.99
    tau: float = 0.005  # Polyak rate
    cql_weight: float = 5.0  # w (paper and Kit: 5.0 for all D4RL Gym tasks)
    temperature: float = 1.0  # T
    num_repeat_actions: int = 10  # N samples per state for each of the 3 proposal sources
    lse_grouping: str = "per_row"  # 'per_row' (Kit quirk, 3 values per row) | 'per_state' (3N per state)
    deterministic_backup: bool = True  # no −α log π' in the target
    max_q_backup: bool = False
    auto_alpha: bool = True
    alpha: float = 0.2  # fixed α when auto_alpha is False (run_cql.py --alpha)
    alpha_clamp: bool = False  # CQLPolicy does not clamp α (SAC/MOPO/MOBILE do)
    target_entropy: float | None = None  # None -> −act_dim
    with_lagrange: bool = False
    lagrange_threshold: float = 10.0
    cql_alpha_lr: float = 3e-4
    num_critics: int = 2

    algo_name = "cql"

    def __post_init__(self):
        super().__post_init__()
        if self.lse_grouping not in LSE_GROUPINGS:
            raise ValueError(f"CQLConfig.lse_grouping={self.lse_grouping!r}: expected one of {LSE_GROUPINGS}")
        if self.num_repeat_actions < 1 or self.temperature <= 0:
            raise ValueError("CQLConfig needs num_repeat_actions >= 1 and temperature > 0")


class CQLState(struct.PyTreeNode):
    actor: TrainState
    critic: TrainState  # ensemble params, leading critic axis inside
    critic_target: Any
    alpha: TrainState  # params = log α (scalar)
    cql_alpha: TrainState | None  # params = log α' (Lagrange), None when with_lagrange is off
    cocoa: Any  # frozen anchor models (cocoa.anchors.CocoaState) or None
    step: Array


class CQLSamples(struct.PyTreeNode):
    """Proposal actions for the conservative term, each ``[N, B, act_dim]`` (log-probs ``[N, B]``)."""

    pi: Array
    logp_pi: Array
    next_pi: Array
    logp_next_pi: Array
    rand: Array


def _nets(config: CQLConfig, act_dim: int):
    net = config.net_config()
    return make_actor(net, act_dim, "tanh_gaussian", config.max_action), make_critic(net, config.num_critics)


def _txs(config: CQLConfig):
    return adam(config.actor_lr), adam(config.critic_lr), adam(config.alpha_lr), adam(config.cql_alpha_lr)


def init(key: Array, config: CQLConfig, obs_dim: int, act_dim: int, cocoa_state: Any = None) -> CQLState:
    actor, critic = _nets(config, act_dim)
    tx_actor, tx_critic, tx_alpha, tx_cql_alpha = _txs(config)
    k_actor, k_critic = jax.random.split(key)
    obs, act = jnp.zeros((1, obs_dim)), jnp.zeros((1, act_dim))
    anc = obs if config.cocoa else None
    actor_params = actor.init(k_actor, obs, anchor=anc)
    critic_params = critic.init(k_critic, obs, act, anc)
    log_alpha0 = 0.0 if config.auto_alpha else math.log(config.alpha)
    return CQLState(
        actor=init_train_state(actor_params, tx_actor),
        critic=init_train_state(critic_params, tx_critic),
        # a real copy (the Kit's deepcopy after init): shared buffers would break buffer donation
        critic_target=jax.tree.map(jnp.copy, critic_params),
        alpha=init_train_state(jnp.asarray(log_alpha0, jnp.float32), tx_alpha),
        cql_alpha=init_train_state(jnp.zeros((), jnp.float32), tx_cql_alpha) if config.with_lagrange else None,
        cocoa=cocoa_state,
        step=jnp.zeros((), jnp.int32),
    )


# --------------------------------------------------------------------------------------------------
# Pure loss pieces (testable with injected samples)
# --------------------------------------------------------------------------------------------------


def conservative_term(
    q_data: Array,
    q_pi: Array,
    logp_pi: Array,
    q_next_pi: Array,
    logp_next_pi: Array,
    q_rand: Array,
    rand_log_density: float,
    weight: float,
    temperature: float,
    grouping: str = "per_row",
) -> tuple[Array, Array]:
    """Per-critic conservative term C ``[C]`` and its logsumexp mean ``[C]``.

    q_data ``[C, B]``; q_pi, q_next_pi, q_rand ``[C, N, B]``; logp_* ``[N, B]`` (detached here);
    rand_log_density = log density of the uniform proposal (Kit: log 0.5^d).
    """
    sg = jax.lax.stop_gradient
    v = jnp.stack([q_pi - sg(logp_pi), q_next_pi - sg(logp_next_pi), q_rand - rand_log_density], axis=1)
    # v: [C, 3, N, B]
    if grouping == "per_row":
        lse = jax.nn.logsumexp(v / temperature, axis=1)  # [C, N, B]: 3 values per repeated row
        lse_mean = lse.mean(axis=(1, 2))
    elif grouping == "per_state":
        lse = jax.nn.logsumexp(v / temperature, axis=(1, 2))  # [C, B]: 3N values per state
        lse_mean = lse.mean(axis=1)
    else:
        raise ValueError(f"lse_grouping={grouping!r}: expected one of {LSE_GROUPINGS}")
    return weight * temperature * lse_mean - weight * q_data.mean(axis=1), lse_mean


def sample_cql_actions(dist_s, dist_next, key: Array, num_repeat: int, act_dim: int, max_action: float) -> CQLSamples:
    """N proposals per state from π(·|s), π(·|s') and U[−max_a, max_a]^d (no gradient into the actor)."""
    k_pi, k_next, k_rand = jax.random.split(key, 3)
    pi, logp_pi = sac.sample_tanh_gaussian(dist_s, k_pi, (num_repeat,))
    next_pi, logp_next = sac.sample_tanh_gaussian(dist_next, k_next, (num_repeat,))
    rand = jax.random.uniform(k_rand, (num_repeat, *pi.shape[1:-1], act_dim), minval=-max_action, maxval=max_action)
    return jax.lax.stop_gradient(CQLSamples(pi, logp_pi, next_pi, logp_next, rand))


def critic_loss(
    critic_params,
    critic,
    obs: Array,
    actions: Array,
    anc: Array | None,
    target: Array,
    samples: CQLSamples,
    config: CQLConfig,
    cql_alpha: Array | None = None,
) -> tuple[Array, tuple[dict, Array]]:
    """Σ_i (TD_i + C_i) for the ensemble (``cql_alpha``: Lagrange multiplier, C_i → α'(C_i − threshold)).

    Every proposal is scored at the CURRENT state s (and its anchor), as the Kit does. The dataset action and
    the 3·N proposals go through the critic in one call (``[1 + 3N, B, act]`` broadcast against ``[B, obs]``).
    """
    n = samples.pi.shape[0]
    all_actions = jnp.concatenate([actions[None], samples.pi, samples.next_pi, samples.rand])
    q_all = critic.apply(critic_params, obs, all_actions, anc)  # [C, 1 + 3N, B]
    q_data, q_pi, q_next_pi, q_rand = (
        q_all[:, 0],
        q_all[:, 1 : 1 + n],
        q_all[:, 1 + n : 1 + 2 * n],
        q_all[:, 1 + 2 * n :],
    )
    td = jnp.mean((q_data - target) ** 2, axis=1)  # [C]; no ½ factor (Kit)
    act_dim = actions.shape[-1]
    rand_log_density = -act_dim * math.log(2.0 * config.max_action)  # = log(0.5^d) for max_a = 1
    cons, lse_mean = conservative_term(
        q_data,
        q_pi,
        samples.logp_pi,
        q_next_pi,
        samples.logp_next_pi,
        q_rand,
        rand_log_density,
        config.cql_weight,
        config.temperature,
        config.lse_grouping,
    )
    cons_used = cons if cql_alpha is None else cql_alpha * (cons - config.lagrange_threshold)
    loss = jnp.sum(td + cons_used)
    metrics = {
        "critic_loss": loss,
        "q_data_mean": q_data.mean(),
        "cql_lse_mean": lse_mean.mean(),
        "q_pi_mean": q_pi.mean(),
        "q_rand_mean": q_rand.mean(),
        "target_q_mean": target.mean(),
    }
    for i in range(q_data.shape[0]):
        metrics[f"td_loss{i + 1}"] = td[i]
        metrics[f"cql_loss{i + 1}"] = cons[i]
        metrics[f"q{i + 1}_mean"] = q_data[i].mean()
    return loss, (metrics, cons)


# --------------------------------------------------------------------------------------------------
# Update
# --------------------------------------------------------------------------------------------------


def make_update(config: CQLConfig, act_dim: int):
    actor, critic = _nets(config, act_dim)
    tx_actor, tx_critic, tx_alpha, tx_cql_alpha = _txs(config)
    target_entropy = -float(act_dim) if config.target_entropy is None else float(config.target_entropy)
    n = config.num_repeat_actions

    def td_target(dist_next, target_params, next_obs, next_anc, r, d, alpha, key):
        if config.max_q_backup:
            a_next, _ = sac.sample_tanh_gaussian(dist_next, key, (n,))
            q_next = critic.apply(target_params, next_obs, a_next, next_anc).max(axis=1)  # [C, N, B] -> [C, B]
            v_next = sac.min_q(q_next)
        else:
            a_next, logp_next = sac.sample_tanh_gaussian(dist_next, key)
            v_next = sac.min_q(critic.apply(target_params, next_obs, a_next, next_anc))
            if not config.deterministic_backup:
                v_next = v_next - alpha * logp_next
        return jax.lax.stop_gradient(r + config.gamma * (1.0 - d) * v_next)

    def update(state: CQLState, batch, key: Array) -> tuple[CQLState, dict]:
        _, k_pi, k_next, k_cql = jax.random.split(key, 4)  # the first was the anchors' (now in the batch)
        anc, next_anc = batch_anchors(batch, config.cocoa)
        obs, act, next_obs = batch.observations, batch.actions, batch.next_observations
        r, d = flat_scalars(batch)
        alpha = sac.alpha_value(state.alpha.params, config.alpha_clamp)

        # --- actor (first; critics are the pre-update ones) ---
        def actor_loss(p):
            a, logp = sac.sample_tanh_gaussian(actor.apply(p, obs, anchor=anc), k_pi)
            q = sac.min_q(critic.apply(state.critic.params, obs, a, anc))
            loss = sac.sac_actor_loss(alpha, logp, q)
            return loss, (logp, {"actor_loss": loss, "entropy": -logp.mean()})

        actor_ts, (logp, m_actor) = sgd_step(state.actor, tx_actor, actor_loss)

        # --- alpha ---
        alpha_ts, m_alpha = state.alpha, {}
        if config.auto_alpha:
            alpha_ts, m_alpha = sac.update_alpha(state.alpha, tx_alpha, logp, target_entropy)
        alpha = sac.alpha_value(alpha_ts.params, config.alpha_clamp)

        # --- critics (target and proposals from the UPDATED actor) ---
        # one pass of the updated actor over [s; s'] serves the target and both proposal sets
        b = obs.shape[0]
        both_anc = None if anc is None else jnp.concatenate([anc, next_anc])  # pyright: ignore[reportArgumentType]
        dist = actor.apply(actor_ts.params, jnp.concatenate([obs, next_obs]), anchor=both_anc)
        dist_s, dist_next = jax.tree.map(lambda x: x[:b], dist), jax.tree.map(lambda x: x[b:], dist)
        y = td_target(dist_next, state.critic_target, next_obs, next_anc, r, d, alpha, k_next)
        samples = sample_cql_actions(dist_s, dist_next, k_cql, n, act_dim, config.max_action)
        cql_alpha = None
        if config.with_lagrange:
            assert state.cql_alpha is not None  # set whenever with_lagrange is
            cql_alpha = jnp.clip(jnp.exp(state.cql_alpha.params), 0.0, 1e6)
        critic_ts, (m_critic, cons) = sgd_step(
            state.critic, tx_critic, lambda p: critic_loss(p, critic, obs, act, anc, y, samples, config, cql_alpha)
        )

        # --- Lagrange multiplier (off by default): step log α' on −mean_i α'(C_i − threshold) ---
        cql_alpha_ts, m_lag = state.cql_alpha, {}
        if config.with_lagrange:

            def lag_loss(log_a):
                a_ = jnp.clip(jnp.exp(log_a), 0.0, 1e6)
                loss = -jnp.mean(a_ * (jax.lax.stop_gradient(cons) - config.lagrange_threshold))
                return loss, {"cql_alpha_loss": loss, "cql_alpha": a_}

            assert state.cql_alpha is not None
            cql_alpha_ts, m_lag = sgd_step(state.cql_alpha, tx_cql_alpha, lag_loss)

        new = state.replace(
            actor=actor_ts,
            critic=critic_ts,
            alpha=alpha_ts,
            cql_alpha=cql_alpha_ts,
            critic_target=sac.polyak(state.critic_target, critic_ts.params, config.tau),
            step=state.step + 1,
        )
        return new, {**m_actor, **m_alpha, **m_critic, **m_lag, "alpha": alpha}

    return update


def make_act(config: CQLConfig, act_dim: int, anchor_fn: AnchorFn | None = None):
    actor, _ = _nets(config, act_dim)
    return sac.make_tanh_gaussian_act(actor, config.cocoa, anchor_fn)


def policy_params(state: CQLState) -> PolicyParams:
    return PolicyParams(state.actor.params, state.cocoa)
