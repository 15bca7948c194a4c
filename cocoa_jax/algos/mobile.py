"""MOBILE as OfflineRL-Kit runs it (``yihaosun1124/OfflineRL-Kit`` ``offlinerlkit/policy/model_based/mobile.py``,
``run_example/run_mobile.py``; +COCOA: the same files in ``runamu/compositional-conservatism``).

Model rollouts as MOPO's (``model_based.make_rollouts``), with unpenalised rewards. One step on the
mixed batch (B rows, the first ``int(B · real_ratio)`` from the dataset), in the Kit's order:

1. Bellman-inconsistency penalty (no gradient): M next states from each of the K elites,
   s'_{m,k} = s + μ_k(s, a) + σ_k(s, a)·ε (reward dimension dropped), a'_{m,k} ~ π(s'_{m,k}) from the
   current actor, q_{m,k} = min_j Q̄_j(s'_{m,k}, a'_{m,k}); U(s, a) = std_k(mean_m q_{m,k}), unbiased
   (K − 1); U = 0 on the dataset rows;
2. critics: y = max(r − β·U + γ(1−d)·min_j Q̄_j(s', a'), 0), a' ~ π(s') (``deterministic_backup``: no
   entropy term), L = mean over critics and rows of (Q_j(s, a) − y)², one Adam;
3. actor against the updated critics, α clamped to [0, 1], Polyak (as MOPO).

Under +COCOA the penalty's sampled next states get their anchors here (the only states an update makes
itself), from the anchor function the algorithm was built with.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from cocoa_jax import dynamics
from cocoa_jax.algos import model_based as mb
from cocoa_jax.algos import sac_common as sac
from cocoa_jax.algos.common import AnchorFn, RunDefaults, batch_anchors, flat_scalars, real_rows

Array = jax.Array

# run_mobile.py: 3000 epochs (MOBILE+COCOA: at most 2000, COCOA paper appendix), 10 evaluation episodes.
RUN_DEFAULTS = RunDefaults(
    epochs=3000,
    cocoa_epochs=2000,
    eval_episodes=10,
    convention="stored_next",
    schedule_spans_run=True,
    needs_dynamics=True,
)
# Config fields that may differ between the lanes of one program (cocoa_jax.train.lanes): used only as
# numbers in the update and the rollouts, so they can be traced per lane (h_r changes shapes: not one).
LANE_FIELDS = ("penalty_coef",)

# (β, h_r) per task. Alone: the official MOBILE configs (yihaosun1124/mobile configs/gym/*.py; they differ
# from the Kit's run_example/run_mobile.py docstring on halfcheetah-medium-expert), with their
# extras. The walker2d-medium config's dynamics cap of 30 epochs is a pipeline setting
# (--dynamics_max_epochs=30), not applied here. +COCOA: the COCOA paper's hyperparameter table (appendix).
ALONE = {
    "halfcheetah-random": (0.5, 5),
    "hopper-random": (5.0, 5),
    "walker2d-random": (2.0, 5),
    "halfcheetah-medium": (0.5, 5),
    "hopper-medium": (1.5, 5),
    "walker2d-medium": (0.5, 5),
    "halfcheetah-medium-replay": (0.1, 5),
    "hopper-medium-replay": (0.1, 5),
    "walker2d-medium-replay": (0.5, 1),
    "halfcheetah-medium-expert": (1.0, 5),
    "hopper-medium-expert": (1.5, 5),
    "walker2d-medium-expert": (1.5, 1),
}
ALONE_EXTRAS = {
    "hopper-medium": {"auto_alpha": False},
    "hopper-medium-replay": {"auto_alpha": False},
    "halfcheetah-medium-expert": {"real_ratio": 0.5},
}
COCOA = {
    "halfcheetah-random": (1.0, 10),
    "hopper-random": (0.1, 1),
    "walker2d-random": (1.0, 5),
    "halfcheetah-medium": (1.0, 5),
    "hopper-medium": (1.5, 10),
    "walker2d-medium": (1.0, 10),
    "halfcheetah-medium-replay": (1.0, 10),
    "hopper-medium-replay": (1.0, 10),
    "walker2d-medium-replay": (1.0, 3),
    "halfcheetah-medium-expert": (2.5, 10),
    "hopper-medium-expert": (2.0, 10),
    "walker2d-medium-expert": (1.0, 10),
}


@dataclasses.dataclass(frozen=True)
class MOBILEConfig(mb.ModelBasedConfig):
    penalty_coef: float = 1.5  # β
    num_samples: int = 10  # M next states per elite
    deterministic_backup: bool = True  # run_mobile.py's default since 2024-04 (the class default is False)

    algo_name = "mobile"

    def __post_init__(self):
        super().__post_init__()
        if self.num_samples < 1:
            raise ValueError(f"MOBILEConfig.num_samples must be >= 1, got {self.num_samples}")


def task_settings(task: str, cocoa: bool) -> dict:
    """β, h_r, the termination rule and any extras of ``task`` (alone: the MOBILE configs; +COCOA: the paper's)."""
    return mb.task_settings(task, COCOA, None) if cocoa else mb.task_settings(task, ALONE, ALONE_EXTRAS)


init = mb.init
make_act = mb.make_act
policy_params = mb.policy_params


def make_collect(config: MOBILEConfig, obs_dim: int, act_dim: int, anchor_fn: AnchorFn | None):
    return mb.make_rollouts(config, act_dim, anchor_fn, reward_penalty=0.0)


def penalty_from_q(q: Array) -> Array:
    """U from next-state values ``[M, K, B]``: the unbiased std over the K elites of the mean over M."""
    return jnp.std(q.mean(axis=0), axis=0, ddof=1)


def critic_loss(params, critic, obs: Array, act: Array, anc: Array | None, target: Array):
    q = critic.apply(params, obs, act, anc)  # [C, B]
    loss = jnp.mean((q - target) ** 2)
    return loss, {"critic_loss": loss, "q_data_mean": q.mean(), "target_q_mean": target.mean()}


def make_penalty(config: MOBILEConfig, act_dim: int, anchor_fn: AnchorFn | None = None):
    """``penalty(state, obs [B], act [B], key) -> U [B]``, zero on the first ``real_rows`` (dataset) rows."""
    actor, critic = mb.nets(config, act_dim)
    if config.cocoa and anchor_fn is None:
        raise ValueError("MOBILE+COCOA's update anchors its sampled next states: make_update(..., anchor_fn=...)")

    def penalty(state: mb.ModelBasedState, obs: Array, act: Array, key: Array) -> Array:
        k_model, k_act = jax.random.split(key)
        samples = dynamics.sample_next_obs(mb.forward_model(state), obs, act, config.num_samples, k_model)  # [M,K,B,od]
        flat = samples.reshape(-1, samples.shape[-1])
        anc = jax.lax.stop_gradient(anchor_fn(state.cocoa, flat, None)) if config.cocoa else None  # pyright: ignore[reportOptionalCall]
        q, _ = mb.next_values(actor, critic, state, flat, anc, k_act)
        u = penalty_from_q(q.reshape(samples.shape[:-1]))
        return jax.lax.stop_gradient(u.at[: real_rows(obs.shape[0], config.real_ratio)].set(0.0))

    return penalty


def make_update(config: MOBILEConfig, act_dim: int, anchor_fn: AnchorFn | None = None):
    actor, critic = mb.nets(config, act_dim)
    target_entropy = mb.target_entropy_of(config, act_dim)
    penalty = make_penalty(config, act_dim, anchor_fn)

    def update(state: mb.ModelBasedState, batch, key: Array):
        k_pen, k_next, k_pi = jax.random.split(key, 3)
        anc, next_anc = batch_anchors(batch, config.cocoa)
        obs, act, next_obs = batch.observations, batch.actions, batch.next_observations
        r, d = flat_scalars(batch)
        u = penalty(state, obs, act, k_pen)
        v_next, logp_next = mb.next_values(actor, critic, state, next_obs, next_anc, k_next)
        if not config.deterministic_backup:
            v_next = v_next - sac.alpha_value(state.alpha.params, clamp=True) * logp_next
        y = jax.lax.stop_gradient(jnp.maximum(r - config.penalty_coef * u + config.gamma * (1.0 - d) * v_next, 0.0))
        new, metrics = mb.sac_steps(config, actor, critic, state, (obs, act, anc), y, critic_loss, k_pi, target_entropy)
        return new, {**metrics, "penalty_mean": u.mean()}

    return update
