"""MOPO as OfflineRL-Kit runs it (``yihaosun1124/OfflineRL-Kit`` ``offlinerlkit/policy/model_based/mopo.py`` on
``sac.py``, ``run_example/run_mopo.py``; +COCOA: the same files in ``runamu/compositional-conservatism``).

Model rollouts (``model_based.make_rollouts``) carry MOPO's aleatoric penalty in their rewards:
r̃ = r̂ − λ·max_e ‖σ_e(s, a)‖₂ over all members (``dynamics.sample_step``); dataset rows are not
penalised. One step of ``SACPolicy.learn`` on the mixed batch, in the Kit's order:

1. critics: y = r + γ(1−d)·(min_j Q̄_j(s', a') − α·log π(a'|s')), a' ~ π(s') (the entropy term stays);
   L = Σ_j mean((Q_j(s, a) − y)²) (one ensemble Adam = the Kit's two Adams, each critic's gradient
   comes from its own loss);
2. actor against the updated critics: L_π = mean(α·log π − min_j Q_j(s, a~π));
3. α = clamp(exp(log α), 0, 1), L_α = −mean(log α·(log π + H));
4. Polyak on the target critics.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from cocoa_jax.algos import model_based as mb
from cocoa_jax.algos import sac_common as sac
from cocoa_jax.algos.common import AnchorFn, RunDefaults, batch_anchors, flat_scalars

Array = jax.Array

# run_mopo.py: 3000 epochs of 1000 updates, 10 evaluation episodes, the Kit's own loader, no reward scaling.
RUN_DEFAULTS = RunDefaults(
    epochs=3000, eval_episodes=10, convention="stored_next", schedule_spans_run=True, needs_dynamics=True
)
# Config fields that may differ between the lanes of one program (cocoa_jax.train.lanes): used only as
# numbers in the update and the rollouts, so they can be traced per lane (h_r changes shapes: not one).
LANE_FIELDS = ("penalty_coef",)

# (λ, h_r) per task. Alone: the docstring at the top of the Kit's run_example/run_mopo.py (it names no
# random task, which keep the script's defaults 2.5 / 1). +COCOA: the COCOA paper's hyperparameter table
# (Song et al., ICLR 2024, appendix).
ALONE = {
    "halfcheetah-medium": (0.5, 5),
    "hopper-medium": (5.0, 5),
    "walker2d-medium": (0.5, 5),
    "halfcheetah-medium-replay": (0.5, 5),
    "hopper-medium-replay": (2.5, 5),
    "walker2d-medium-replay": (2.5, 1),
    "halfcheetah-medium-expert": (2.5, 5),
    "hopper-medium-expert": (5.0, 5),
    "walker2d-medium-expert": (2.5, 1),
}
COCOA = {
    "halfcheetah-random": (0.1, 7),
    "hopper-random": (10.0, 5),
    "walker2d-random": (0.5, 5),
    "halfcheetah-medium": (0.5, 7),
    "hopper-medium": (5.0, 10),
    "walker2d-medium": (1.0, 7),
    "halfcheetah-medium-replay": (1.0, 10),
    "hopper-medium-replay": (0.1, 5),
    "walker2d-medium-replay": (0.5, 10),
    "halfcheetah-medium-expert": (2.5, 5),
    "hopper-medium-expert": (5.0, 10),
    "walker2d-medium-expert": (1.0, 10),
}


@dataclasses.dataclass(frozen=True)
class MOPOConfig(mb.ModelBasedConfig):
    penalty_coef: float = 2.5  # λ

    algo_name = "mopo"


def task_settings(task: str, cocoa: bool) -> dict:
    """λ, h_r and the termination rule of ``task`` (alone: the Kit's; +COCOA: the paper's)."""
    return mb.task_settings(task, COCOA if cocoa else ALONE)


init = mb.init
make_act = mb.make_act
policy_params = mb.policy_params


def make_collect(config: MOPOConfig, obs_dim: int, act_dim: int, anchor_fn: AnchorFn | None):
    return mb.make_rollouts(config, act_dim, anchor_fn, reward_penalty=config.penalty_coef)


def critic_loss(params, critic, obs: Array, act: Array, anc: Array | None, target: Array):
    q = critic.apply(params, obs, act, anc)  # [C, B]
    td = jnp.mean((q - target) ** 2, axis=1)
    metrics = {"critic_loss": td.sum(), "q_data_mean": q.mean(), "target_q_mean": target.mean()}
    metrics.update({f"critic{i + 1}_loss": td[i] for i in range(q.shape[0])})
    return td.sum(), metrics


def make_update(config: MOPOConfig, act_dim: int):
    actor, critic = mb.nets(config, act_dim)
    target_entropy = mb.target_entropy_of(config, act_dim)

    def update(state: mb.ModelBasedState, batch, key: Array):
        k_next, k_pi = jax.random.split(key)
        anc, next_anc = batch_anchors(batch, config.cocoa)
        obs, act, next_obs = batch.observations, batch.actions, batch.next_observations
        r, d = flat_scalars(batch)
        v_next, logp_next = mb.next_values(actor, critic, state, next_obs, next_anc, k_next)
        v_next = v_next - sac.alpha_value(state.alpha.params, clamp=True) * logp_next  # the entropy term stays
        y = jax.lax.stop_gradient(r + config.gamma * (1.0 - d) * v_next)
        return mb.sac_steps(config, actor, critic, state, (obs, act, anc), y, critic_loss, k_pi, target_entropy)

    return update
