"""What MOPO and MOBILE share: the config fields, the state, model rollouts, the actor and temperature steps,
acting (``yihaosun1124/OfflineRL-Kit`` ``offlinerlkit/policy/model_based/{mopo,mobile}.py`` ``rollout``,
``offlinerlkit/policy_trainer/mb_policy_trainer.py``; the same in ``runamu/compositional-conservatism``).

Both are SAC on mixed batches: ``int(B · real_ratio)`` dataset rows followed by rows from a per-seed
model buffer. Every ``rollout_every`` updates, ``rollout_batch_size`` dataset states are rolled out for
``rollout_length`` steps in the frozen forward ensemble with actions sampled from the current actor (a
random elite per row; the env's termination rule; a terminated row stops and later steps of it are not
stored), into a FIFO ring of ``rollout_batch_size · rollout_length · retain_epochs`` rows. Under +COCOA
the rollout computes the anchors of every state it visits and stores them with the rows.

The frozen models sit in ``state.cocoa``, a ``CocoaState``: the forward ensemble always (rollouts,
MOBILE's penalty), the anchor seeker under +COCOA (``seeker_params`` is None alone).
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

from cocoa_jax import dynamics
from cocoa_jax.algos import sac_common as sac
from cocoa_jax.algos.common import (
    AlgoConfig,
    AnchoredBatch,
    AnchorFn,
    ModelRollouts,
    PolicyParams,
    TrainState,
    adam,
    cosine_per_epoch,
    init_train_state,
    sgd_step,
)
from cocoa_jax.data.buffer import Batch, LaneRows, row_indices, take_rows
from cocoa_jax.networks import make_actor, make_critic

Array = jax.Array
# Model-rollout termination: an env's rule (cocoa_jax.envs.termination.ENV_NAMES), or for toy problems
# every step ("always") / none ("never"). (cocoa_jax.envs is imported where used: it loads MuJoCo.)
TOY_TERMINATIONS = ("always", "never")


def terminations() -> tuple[str, ...]:
    from cocoa_jax.envs.termination import ENV_NAMES

    return ENV_NAMES + TOY_TERMINATIONS


@dataclasses.dataclass(frozen=True)
class ModelBasedConfig(AlgoConfig):
    """SAC + model rollouts; defaults are the Kit's ``run_mopo.py`` / ``run_mobile.py``."""

    actor_lr: float = 1e-4  # cosine per epoch over num_epochs (both scripts)
    critic_lr: float = 3e-4
    alpha_lr: float = 1e-4
    gamma: float = 0.99
    tau: float = 0.005
    auto_alpha: bool = True
    alpha: float = 0.2  # fixed α when auto_alpha is False
    target_entropy: float | None = None  # None -> −act_dim
    num_critics: int = 2
    lr_decay: bool = True
    num_epochs: int = 3000  # of the actor's cosine schedule (the trainer sets the run's)
    steps_per_epoch: int = 1000
    penalty_coef: float = 2.5  # MOPO λ / MOBILE β
    rollout_length: int = 1  # h_r
    rollout_batch_size: int = 50_000  # start states per rollout
    rollout_every: int = 1000  # updates between rollouts (the Kit's rollout_freq)
    retain_epochs: int = 5  # the model buffer holds this many rollouts
    real_ratio: float = 0.05
    termination: str = "hopper"  # set from the task by paper_config
    # True (default, faithful): OfflineRL-Kit's termination_fns.py, which adds bounds the envs do not
    # have (hopper: finite and obs[1:] < 100; walker2d, halfcheetah: |obs| < 100). False: the env's rule.
    kit_termination: bool = True

    def __post_init__(self):
        super().__post_init__()
        if self.termination not in TOY_TERMINATIONS and self.termination not in terminations():
            raise ValueError(
                f"{type(self).__name__}.termination={self.termination!r}: expected one of {terminations()}"
            )
        if not 0.0 <= self.real_ratio < 1.0:
            raise ValueError(f"{type(self).__name__}.real_ratio={self.real_ratio} must lie in [0, 1)")
        for name in ("rollout_length", "rollout_batch_size", "rollout_every", "retain_epochs", "num_critics"):
            if getattr(self, name) < 1:
                raise ValueError(f"{type(self).__name__}.{name} must be >= 1, got {getattr(self, name)}")


def task_settings(task: str, table: dict[str, tuple[float, int]], extras: dict[str, dict] | None = None) -> dict:
    """``penalty_coef`` and ``rollout_length`` of ``task`` from ``table`` (keyed by ``env-kind``, e.g.
    ``hopper-medium``), its extras, and the termination rule of its env; {} for an unnamed task."""
    if not task:
        return {}
    from cocoa_jax.data import parse_task

    parsed = parse_task(task)
    name = f"{parsed.env.name}-{parsed.kind.replace('_', '-')}"
    settings: dict[str, Any] = {"termination": parsed.env.name}
    if name in table:
        settings["penalty_coef"], settings["rollout_length"] = table[name]
    settings.update((extras or {}).get(name, {}))
    return settings


class ModelBasedState(struct.PyTreeNode):
    actor: TrainState
    critic: TrainState  # ensemble params, leading critic axis inside
    critic_target: Any
    alpha: TrainState  # params = log α
    cocoa: Any  # frozen models (CocoaState): the forward ensemble, and the seeker under +COCOA
    step: Array


def nets(config: ModelBasedConfig, act_dim: int):
    net = config.net_config()
    return make_actor(net, act_dim, "tanh_gaussian", config.max_action), make_critic(net, config.num_critics)


def actor_tx(config: ModelBasedConfig):
    if not config.lr_decay:
        return adam(config.actor_lr)
    return adam(cosine_per_epoch(config.actor_lr, config.num_epochs, config.steps_per_epoch))


def forward_model(state: ModelBasedState):
    """The frozen forward ensemble the rollouts (and MOBILE's penalty) step in."""
    model = getattr(state.cocoa, "model", None)
    if model is None:
        raise ValueError(
            "MOPO / MOBILE need their frozen forward ensemble: init(key, cocoa_state) with a "
            "cocoa_jax.cocoa.anchors.CocoaState whose `model` is the ensemble (seeker_params None alone)"
        )
    return model


def init(key: Array, config: ModelBasedConfig, obs_dim: int, act_dim: int, cocoa_state: Any = None) -> ModelBasedState:
    """``cocoa_state``: the frozen models (see the module docstring); the update needs them, shapes do not."""
    actor, critic = nets(config, act_dim)
    k_actor, k_critic = jax.random.split(key)
    obs, act = jnp.zeros((1, obs_dim)), jnp.zeros((1, act_dim))
    anc = obs if config.cocoa else None
    critic_params = critic.init(k_critic, obs, act, anc)
    log_alpha0 = 0.0 if config.auto_alpha else math.log(config.alpha)
    return ModelBasedState(
        actor=init_train_state(actor.init(k_actor, obs, anchor=anc), actor_tx(config)),
        critic=init_train_state(critic_params, adam(config.critic_lr)),
        critic_target=jax.tree.map(jnp.copy, critic_params),
        alpha=init_train_state(jnp.asarray(log_alpha0, jnp.float32), adam(config.alpha_lr)),
        cocoa=cocoa_state,
        step=jnp.zeros((), jnp.int32),
    )


def next_values(actor, critic, state: ModelBasedState, states: Array, anc: Array | None, key: Array):
    """(min_j Q̄_j(s, a), log π(a|s)) with a ~ π(s) from the current actor, for states ``[N, obs_dim]``:
    the TD target's next-state value (both), and MOBILE's penalty states."""
    a, logp = sac.sample_tanh_gaussian(actor.apply(state.actor.params, states, anchor=anc), key)
    return sac.min_q(critic.apply(state.critic_target, states, a, anc)), logp


def sac_steps(
    config: ModelBasedConfig,
    actor,
    critic,
    state: ModelBasedState,
    batch: tuple[Array, Array, Array | None],
    target: Array,
    critic_loss,
    key: Array,
    target_entropy: float,
) -> tuple[ModelBasedState, dict]:
    """SACPolicy.learn's order once the TD target is known: one critic step on
    ``critic_loss(params, critic, obs, act, anc, target)``, the actor step against the updated critics,
    the temperature step (α clamped to [0, 1]), then Polyak. ``batch``: (obs, act, anchors of obs)."""
    obs, act, anc = batch
    critic_ts, metrics = sgd_step(
        state.critic, adam(config.critic_lr), lambda p: critic_loss(p, critic, obs, act, anc, target)
    )
    alpha = sac.alpha_value(state.alpha.params, clamp=True)

    def actor_loss(p):
        a, logp = sac.sample_tanh_gaussian(actor.apply(p, obs, anchor=anc), key)
        loss = sac.sac_actor_loss(alpha, logp, sac.min_q(critic.apply(critic_ts.params, obs, a, anc)))
        return loss, (logp, {"actor_loss": loss, "entropy": -logp.mean()})

    actor_ts, (logp, m_actor) = sgd_step(state.actor, actor_tx(config), actor_loss)
    metrics.update(m_actor)
    alpha_ts = state.alpha
    if config.auto_alpha:
        alpha_ts, m_alpha = sac.update_alpha(state.alpha, adam(config.alpha_lr), logp, target_entropy)
        metrics.update(m_alpha)
    new = state.replace(
        actor=actor_ts,
        critic=critic_ts,
        alpha=alpha_ts,
        step=state.step + 1,
        critic_target=sac.polyak(state.critic_target, critic_ts.params, config.tau),
    )
    return new, {**metrics, "alpha": sac.alpha_value(alpha_ts.params, clamp=True)}


def target_entropy_of(config: ModelBasedConfig, act_dim: int) -> float:
    return -float(act_dim) if config.target_entropy is None else float(config.target_entropy)


# --------------------------------------------------------------------------------------------------
# Model rollouts
# --------------------------------------------------------------------------------------------------


def rollout_done_fn(config: ModelBasedConfig):
    """``next_obs -> done`` for model rollouts (see ``ModelBasedConfig.termination``)."""
    if config.termination in TOY_TERMINATIONS:
        value = config.termination == "always"
        return lambda next_obs: jnp.full(next_obs.shape[:-1], value)
    from cocoa_jax.envs.termination import termination_fn

    return termination_fn(config.termination, offlinerlkit_compat=config.kit_termination)


def make_rollouts(
    config: ModelBasedConfig, act_dim: int, anchor_fn: AnchorFn | None, reward_penalty: float
) -> ModelRollouts:
    """The trainer's rollout hook: ``rollout(state, data, key) -> (rows [h·R], valid [h·R])``, step-major
    (the Kit pushes step 1's rows, then step 2's). ``reward_penalty``: MOPO's λ (rewards r − λ·u), 0 for
    MOBILE (its dynamics are built without a penalty)."""
    actor, _ = nets(config, act_dim)
    done_fn = rollout_done_fn(config)
    h, n = config.rollout_length, config.rollout_batch_size
    anchors_of = (lambda cocoa, x: jax.lax.stop_gradient(anchor_fn(cocoa, x, None))) if config.cocoa else None  # pyright: ignore[reportOptionalCall]

    def rollout(state: ModelBasedState, data: Batch | LaneRows, key: Array):
        k_start, k_steps = jax.random.split(key)
        obs0 = take_rows(data, row_indices(data, k_start, n)).observations
        model = forward_model(state)

        def step(carry, k):
            obs, anc, alive = carry
            k_act, k_model = jax.random.split(k)
            a, _ = actor.apply(state.actor.params, obs, anchor=anc).sample_and_log_prob(k_act)
            next_obs, reward, info = dynamics.sample_step(model, obs, a, k_model, done_fn, reward_penalty)
            done = info["done"]
            next_anc = anchors_of(state.cocoa, next_obs) if anchors_of else None
            row = (obs, a, reward, next_obs, done.astype(jnp.float32), anc, next_anc)
            # a terminated row stops: later steps are not stored, and it restarts from a finite state
            keep = alive & ~done
            carry = (
                jnp.where(keep[:, None], next_obs, obs),
                None if anc is None else jnp.where(keep[:, None], next_anc, anc),  # pyright: ignore[reportArgumentType]
                keep,
            )
            return carry, (row, alive)

        anc0 = anchors_of(state.cocoa, obs0) if anchors_of else None
        _, (rows, valid) = jax.lax.scan(step, (obs0, anc0, jnp.ones((n,), bool)), jax.random.split(k_steps, h))
        rows = jax.tree.map(lambda x: x.reshape((h * n,) + x.shape[2:]), rows)
        obs, a, r, nxt, d, anc, next_anc = rows
        batch = AnchoredBatch(obs, a, r, nxt, d, anc, next_anc) if config.cocoa else Batch(obs, a, r, nxt, d)
        return batch, valid.reshape(h * n)

    return ModelRollouts(
        every=config.rollout_every,
        capacity=n * h * config.retain_epochs,
        real_ratio=config.real_ratio,
        rollout=rollout,
        policy=lambda state: state.actor.params,
        with_policy=lambda state, params: state.replace(actor=state.actor.replace(params=params)),
    )


# --------------------------------------------------------------------------------------------------
# Acting
# --------------------------------------------------------------------------------------------------


def make_act(config: ModelBasedConfig, act_dim: int, anchor_fn: AnchorFn | None = None):
    actor, _ = nets(config, act_dim)
    return sac.make_tanh_gaussian_act(actor, config.cocoa, anchor_fn)


def policy_params(state: ModelBasedState) -> PolicyParams:
    """The actor, and the frozen models only where acting needs them (+COCOA's anchors): alone, the
    forward ensemble stays out of evaluation."""
    cocoa = state.cocoa if getattr(state.cocoa, "seeker_params", None) is not None else None
    return PolicyParams(state.actor.params, cocoa)
