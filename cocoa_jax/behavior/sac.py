"""Compiled online SAC on vectorised MJX envs: the behaviour policies of the D4RL-style datasets.

rlkit-like, as D4RL's behaviour policies (``Farama-Foundation/D4RL`` ``scripts/generation/mujoco/collect_data.py``
stores rlkit SAC ``TanhGaussianPolicy`` weights), with the SAC of ``yihaosun1124/OfflineRL-Kit``
(``offlinerlkit/modules/dist_module.py``, ``offlinerlkit/policy/model_free/sac.py``): 2x256 ReLU actor and twin
critics, the project's tanh-Gaussian actor (``networks.TanhGaussianActor``), auto-entropy with target
``-act_dim``, Adam 3e-4, gamma 0.99, tau 0.005, batch 256, uniform random actions for the first
``random_steps`` env steps. Update order per step: critics -> actor -> alpha -> Polyak (as the Kit's SACPolicy).
The shared pieces (train states and Adam steps, tanh-Gaussian sampling, critic minimum, actor and
alpha losses, Polyak) are ``algos.common`` / ``algos.sac_common``'s; the replay buffer is a
``cocoa_jax.data`` ring buffer of transition rows.

Structure (nested scans and one compiled program per evaluation interval, as in ``google/brax``
``brax/training/agents/sac/train.py``): one compiled program per checkpoint interval ("chunk"), a
``lax.scan`` over vector env steps, each followed by a ``lax.scan`` of ``updates_per_step`` SAC
updates. Envs auto-reset; the 1000-step time limit is a truncation, so the bootstrap mask is
``1 - terminated`` (through truncation, not through termination). The host loop saves the actor
after every chunk (D4RL policy naming, see policy_io) with the training-episode returns, and the
replay buffer's provenance: every stored transition carries the index of the checkpoint whose
params started the chunk that produced it (-1 = uniform random warm-up), so medium-replay can be
regenerated from shipped checkpoints in the buffer's own proportions.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import pathlib
import time
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from cocoa_jax import envs as envs_lib
from cocoa_jax import networks
from cocoa_jax.algos.sac_common import (
    alpha_value,
    init_alpha,
    min_q,
    polyak,
    sac_actor_loss,
    sample_tanh_gaussian,
    update_alpha,
)
from cocoa_jax.behavior import policy_io
from cocoa_jax.data.ring import RingBuffer, ring_init, ring_push, ring_sample
from cocoa_jax.optim import TrainState, adam, init_train_state, sgd_step
from cocoa_jax.run_io import CheckpointStore, atomic_write_text, config_diff

Array = jax.Array


@dataclasses.dataclass(frozen=True)
class SACConfig:
    """One SAC run (one env, one seed)."""

    env: str = "hopper"
    version: str = "v4"  # env semantics (gymnasium v4 = D4RL's gym v2)
    seed: int = 0
    # --- schedule (env steps count transitions over all envs) ---
    total_steps: int = 1_000_000
    num_envs: int = 64  # vectorised MJX envs
    updates_per_step: int = 64  # SAC updates per vector step (UTD = updates_per_step / num_envs)
    # (until_env_step, updates_per_step) pairs: the chunks that start before until_env_step use that count
    # (the first pair that applies); later chunks updates_per_step. Shapes a run's learning curve, e.g. fast
    # early learning then slow progress, so its replay buffer holds what D4RL's did up to the medium.
    updates_schedule: tuple[tuple[int, int], ...] = ()
    # Uniform-random warm-up, no updates. (rlkit's examples/sac.py, min_num_steps_before_training, collects
    # 1,000 steps with the untrained policy instead.)
    random_steps: int = 10_000
    checkpoint_every: int = 10_000  # env steps per compiled chunk = between saved actors
    # --- SAC ---
    buffer_size: int = 1_000_000
    batch_size: int = 256
    hidden_dims: tuple[int, ...] = (256, 256)
    actor_lr: float = 3e-4
    critic_lr: float = 3e-4
    alpha_lr: float = 3e-4
    gamma: float = 0.99
    tau: float = 0.005
    target_entropy: float | None = None  # None: -act_dim
    # --- env ---
    max_episode_steps: int = 1000
    solver_iterations: int | None = None  # MJX solver override for training only (None: the XML's)
    ls_iterations: int | None = None
    # --- in-training MJX evaluation (0 episodes: off; C MuJoCo evaluation happens at selection) ---
    eval_episodes: int = 0
    eval_every: int = 10  # checkpoints between evaluations

    @property
    def steps_per_chunk(self) -> int:
        return self.checkpoint_every // self.num_envs

    @property
    def num_chunks(self) -> int:
        return (self.total_steps - self.random_steps) // self.checkpoint_every

    def updates_for_chunk(self, k: int) -> int:
        """SAC updates per vector step in training chunk ``k`` >= 1 (its rows start at env step
        ``random_steps + (k - 1) * checkpoint_every``)."""
        start = self.random_steps + (k - 1) * self.checkpoint_every
        return next((u for until, u in self.updates_schedule if start < until), self.updates_per_step)

    def validate(self) -> None:
        for name in ("checkpoint_every", "random_steps"):
            if getattr(self, name) % self.num_envs:
                raise ValueError(
                    f"SACConfig.{name}={getattr(self, name)} must be a multiple of num_envs={self.num_envs}"
                )
        if self.num_chunks < 1:
            raise ValueError(
                f"SACConfig.total_steps={self.total_steps} leaves no training chunk after random_steps="
                f"{self.random_steps} with checkpoint_every={self.checkpoint_every}"
            )
        untils = [until for until, _ in self.updates_schedule]
        bad = [
            (until, u)
            for until, u in self.updates_schedule
            if u < 1 or until <= self.random_steps or (until - self.random_steps) % self.checkpoint_every
        ]
        if bad or untils != sorted(set(untils)):
            raise ValueError(
                f"SACConfig.updates_schedule={self.updates_schedule}: expected (until_env_step, updates) pairs "
                f"with increasing until_env_step = random_steps + a multiple of checkpoint_every "
                f"({self.random_steps} + k * {self.checkpoint_every}) and updates >= 1"
            )
        if self.random_steps < self.batch_size:
            raise ValueError(
                f"SACConfig.random_steps={self.random_steps} must be >= batch_size={self.batch_size} "
                f"(the first update samples from the warm-up data)"
            )


# --------------------------------------------------------------------------------------------------
# Replay buffer: a ring buffer of transition rows (cocoa_jax.data.ring)
# --------------------------------------------------------------------------------------------------


def buffer_init(capacity: int, obs_dim: int, act_dim: int) -> RingBuffer:
    """Rows: obs, action, reward, next_obs, mask (1 - terminated: bootstrap through truncation, not
    termination) and policy_id (int32 checkpoint that produced the row, -1 = random warm-up)."""
    f32 = lambda *shape: jax.ShapeDtypeStruct(shape, jnp.float32)
    row = {
        "obs": f32(obs_dim),
        "action": f32(act_dim),
        "reward": f32(),
        "next_obs": f32(obs_dim),
        "mask": f32(),
        "policy_id": jax.ShapeDtypeStruct((), jnp.int32),
    }
    return ring_init(row, capacity)


def buffer_histogram(buf: RingBuffer, num_policies: int) -> np.ndarray:
    """Rows held per producing checkpoint: index 0 = random warm-up, i + 1 = checkpoint i."""
    valid = buf.filled()
    ids = jnp.where(valid, buf.data["policy_id"] + 1, 0)
    return np.asarray(jnp.bincount(ids, weights=valid.astype(jnp.int32), length=num_policies + 1)).astype(np.int64)


# --------------------------------------------------------------------------------------------------
# Networks, state, losses
# --------------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class SACNets:
    actor: networks.Net
    critic: networks.Net  # twin ensemble: output [2, *batch]


def make_nets(cfg: SACConfig, act_dim: int) -> SACNets:
    net_cfg = networks.NetConfig(hidden_dims=tuple(cfg.hidden_dims), init="torch")
    return SACNets(networks.make_actor(net_cfg, act_dim, "tanh_gaussian"), networks.make_critic(net_cfg, 2))


class Learner(struct.PyTreeNode):
    actor: TrainState
    critic: TrainState
    critic_target: Any
    alpha: TrainState  # params: log alpha (scalar), starts at 0 (alpha = 1)


class RunState(struct.PyTreeNode):
    learner: Learner
    env_state: envs_lib.State  # batched [num_envs]
    ep_return: Array  # [num_envs] running return of the current training episode
    buffer: RingBuffer


def init_learner(cfg: SACConfig, nets: SACNets, obs_dim: int, act_dim: int, key: Array) -> Learner:
    k_a, k_c = jax.random.split(key)
    obs, act = jnp.zeros((1, obs_dim)), jnp.zeros((1, act_dim))
    critic_p = nets.critic.init(k_c, obs, act)
    return Learner(
        actor=init_train_state(nets.actor.init(k_a, obs), adam(cfg.actor_lr)),
        critic=init_train_state(critic_p, adam(cfg.critic_lr)),
        critic_target=critic_p,
        alpha=init_alpha(cfg.alpha_lr)[0],
    )


def critic_loss(critic_p, nets: SACNets, learner: Learner, batch, key, gamma: float):
    """sum over critics of mean((Q_j(s,a) - y)^2), y = r + gamma * mask * (min_j Qbar_j(s',a') - alpha log pi).

    Local (CQL's TD loss has no entropy term and reduces per critic first): this reduction keeps the
    trained behaviour runs' numerics."""
    a2, logp2 = sample_tanh_gaussian(nets.actor.apply(learner.actor.params, batch["next_obs"]), key)
    q_next = min_q(nets.critic.apply(learner.critic_target, batch["next_obs"], a2))
    alpha = alpha_value(learner.alpha.params, clamp=False)
    y = jax.lax.stop_gradient(batch["reward"] + gamma * batch["mask"] * (q_next - alpha * logp2))
    q = nets.critic.apply(critic_p, batch["obs"], batch["action"])
    loss = jnp.mean(jnp.square(q - y)) * q.shape[0]
    return loss, {"critic_loss": loss, "q": q.mean()}


def actor_loss(actor_p, nets: SACNets, learner: Learner, batch, key):
    """L_pi with the freshly updated critics; aux: (log pi for the alpha step, metrics)."""
    a, logp = sample_tanh_gaussian(nets.actor.apply(actor_p, batch["obs"]), key)
    q = min_q(nets.critic.apply(learner.critic.params, batch["obs"], a))
    loss = sac_actor_loss(alpha_value(learner.alpha.params, clamp=False), logp, q)
    return loss, (logp, {"actor_loss": loss, "entropy": -logp.mean()})


def make_sac_update(cfg: SACConfig, nets: SACNets, act_dim: int) -> Callable:
    """``update(learner, batch, key) -> (learner, metrics)``: critics -> actor -> alpha -> Polyak, as the
    Kit's SACPolicy, with alpha = exp(log alpha) unclamped and target entropy -act_dim by default."""
    target_entropy = float(-act_dim if cfg.target_entropy is None else cfg.target_entropy)
    tx_actor, tx_critic, tx_alpha = adam(cfg.actor_lr), adam(cfg.critic_lr), adam(cfg.alpha_lr)

    def update(learner: Learner, batch, key):
        k_c, k_a = jax.random.split(key)
        critic, m_c = sgd_step(learner.critic, tx_critic, critic_loss, nets, learner, batch, k_c, cfg.gamma)
        learner = learner.replace(critic=critic)
        actor, (logp, m_a) = sgd_step(learner.actor, tx_actor, actor_loss, nets, learner, batch, k_a)
        alpha, m_t = update_alpha(learner.alpha, tx_alpha, logp, target_entropy)
        m_t["alpha"] = alpha_value(learner.alpha.params, clamp=False)  # the alpha this step used
        learner = learner.replace(
            actor=actor, alpha=alpha, critic_target=polyak(learner.critic_target, critic.params, cfg.tau)
        )
        return learner, m_c | m_a | m_t

    return update


# --------------------------------------------------------------------------------------------------
# Vectorised env step with auto-reset
# --------------------------------------------------------------------------------------------------


def env_step(env: envs_lib.Env, state: envs_lib.State, action: Array, key: Array):
    """One env: step, then reset if the episode ended. Returns (next state, transition, done, reward)."""
    s2 = env.step(state, action)
    finite = jnp.isfinite(s2.reward) & jnp.all(jnp.isfinite(s2.obs))
    # A non-finite physics state ends the episode; keep it out of the buffer's targets.
    trans = {
        "obs": state.obs,
        "action": action,
        "reward": jnp.where(finite, s2.reward, 0.0),
        "next_obs": jnp.where(finite, s2.obs, state.obs),
        "mask": jnp.where(finite & ~s2.terminated, 1.0, 0.0),
    }
    fresh = env.reset(key)
    nxt = jax.tree.map(lambda a, b: jnp.where(s2.done, a, b), fresh, s2)
    return nxt, trans, s2.done, trans["reward"]


def make_chunk(cfg: SACConfig, env: envs_lib.Env, nets: SACNets, steps: int, n_updates: int) -> Callable:
    """``chunk(run, key, policy_id) -> (run, metrics)``: ``steps`` vector env steps, each followed by
    ``n_updates`` SAC updates (0: uniform random actions, no updates: the warm-up)."""
    learn = n_updates > 0
    act_dim = env.action_size
    v_step = jax.vmap(env_step, in_axes=(None, 0, 0, 0))
    update = make_sac_update(cfg, nets, act_dim)

    def act(run: RunState, key):
        obs = run.env_state.obs
        if learn:
            return sample_tanh_gaussian(nets.actor.apply(run.learner.actor.params, obs), key)[0]
        return jax.random.uniform(key, (obs.shape[0], act_dim), minval=-1.0, maxval=1.0)

    def updates(learner: Learner, buffer: RingBuffer, key):
        def one(learner, k):
            k_b, k_u = jax.random.split(k)
            return update(learner, ring_sample(buffer, k_b, cfg.batch_size), k_u)

        learner, m = jax.lax.scan(one, learner, jax.random.split(key, n_updates))
        return learner, jax.tree.map(jnp.mean, m)

    def vec_step(carry, key):
        run, policy_id = carry
        k_act, k_reset, k_upd = jax.random.split(key, 3)
        n = run.env_state.obs.shape[0]
        env_state, trans, done, reward = v_step(env, run.env_state, act(run, k_act), jax.random.split(k_reset, n))
        trans["policy_id"] = jnp.full(n, policy_id, jnp.int32)
        ep_return = run.ep_return + reward
        metrics = {"return_sum": jnp.sum(jnp.where(done, ep_return, 0.0)), "episodes": jnp.sum(done)}
        run = run.replace(
            env_state=env_state, buffer=ring_push(run.buffer, trans), ep_return=jnp.where(done, 0.0, ep_return)
        )
        if learn:  # from the buffer including this step's rows
            learner, m = updates(run.learner, run.buffer, k_upd)
            run, metrics = run.replace(learner=learner), metrics | m
        return (run, policy_id), metrics

    def chunk(run: RunState, key: Array, policy_id: Array):
        (run, _), m = jax.lax.scan(vec_step, (run, policy_id), jax.random.split(key, steps))
        out = {k: v.mean() for k, v in m.items() if k not in ("return_sum", "episodes")}
        out["train_return_sum"], out["train_episodes"] = m["return_sum"].sum(), m["episodes"].sum()
        return run, out

    return jax.jit(chunk, donate_argnums=(0,))


def make_mjx_evaluate(env: envs_lib.Env, nets: SACNets, episodes: int) -> Callable:
    """``evaluate(actor_params, key) -> (stochastic returns [E], deterministic returns [E])`` in MJX."""

    def episode(params, key, deterministic):
        k_reset, k_act = jax.random.split(key)

        def step(carry, k):
            s, ret, alive = carry
            dist = nets.actor.apply(params, s.obs)
            a = jnp.where(deterministic, dist.mode(), dist.sample_and_log_prob(k)[0])
            s = env.step(s, a)
            ret = ret + jnp.where(alive, s.reward, 0.0)  # where, not *: NaN-safe after an end
            return (s, ret, alive & ~s.done), None

        init = (env.reset(k_reset), jnp.float32(0.0), jnp.bool_(True))
        (_, ret, _), _ = jax.lax.scan(step, init, jax.random.split(k_act, env.max_episode_steps))
        return ret

    def evaluate(params, key):
        keys = jax.random.split(key, episodes)
        modes = jnp.array([False, True])
        rets = jax.vmap(lambda d: jax.vmap(episode, in_axes=(None, 0, None))(params, keys, d))(modes)
        return rets[0], rets[1]

    return jax.jit(evaluate)


# --------------------------------------------------------------------------------------------------
# Host loop
# --------------------------------------------------------------------------------------------------


def make_env(cfg: SACConfig) -> envs_lib.Env:
    overrides = {"max_episode_steps": cfg.max_episode_steps}
    if cfg.solver_iterations is not None:
        overrides["solver_iterations"] = cfg.solver_iterations
    if cfg.ls_iterations is not None:
        overrides["ls_iterations"] = cfg.ls_iterations
    return envs_lib.make(cfg.env, cfg.version, **overrides)


def init_run(cfg: SACConfig, env: envs_lib.Env, nets: SACNets, key: Array) -> RunState:
    k_learn, k_env = jax.random.split(key)
    learner = init_learner(cfg, nets, env.obs_dim, env.action_size, k_learn)
    env_state = jax.vmap(env.reset)(jax.random.split(k_env, cfg.num_envs))
    run = RunState(
        learner=learner,
        env_state=env_state,
        ep_return=jnp.zeros(cfg.num_envs),
        buffer=buffer_init(cfg.buffer_size, env.obs_dim, env.action_size),
    )
    # Distinct buffers for every leaf (the target starts as the critic's arrays): the chunk donates them.
    return jax.tree.map(lambda x: jnp.array(x, copy=True), run)


def save_checkpoint(out: pathlib.Path, index: int, step: int, actor_params, cfg: SACConfig) -> pathlib.Path:
    """The actor in the shipped format (``checkpoints/ckpt_0007.npz`` + card without eval numbers yet)."""
    card = policy_io.PolicyCard(
        env=cfg.env,
        name=f"ckpt_{index:04d}",
        version=cfg.version,
        training_step=step,
        checkpoint_index=index,
        seed=cfg.seed,
        hidden_dims=tuple(cfg.hidden_dims),
    )
    stem = out / "checkpoints" / card.name
    return policy_io.write_policy_files(
        stem.with_suffix(".npz"), stem.with_suffix(".json"), policy_io.policy_from_flax(actor_params), card
    )


def _check_intervals(state_every: int, state_every_s: float | None) -> None:
    if state_every < 1:
        raise ValueError(f"state_every={state_every} must be >= 1 (chunks between resumable states)")
    if state_every_s is not None and state_every_s < 0:
        raise ValueError(f"state_every_s={state_every_s} must be >= 0 (seconds between resumable states)")


def _start_or_resume(
    cfg: SACConfig, out: pathlib.Path, store: CheckpointStore, run: RunState
) -> tuple[RunState, int, float, dict | None]:
    """(run state, first checkpoint to compute, wall-clock so far, last log line kept): a fresh run writes
    config and an empty log; a resumed one restores the newest state and cuts the log back to it."""
    config_path, log_path = out / "config.json", out / "train_log.jsonl"
    config_text = json.dumps(dataclasses.asdict(cfg), indent=1, sort_keys=True)
    if store.latest_step() is None:
        atomic_write_text(config_path, config_text)
        atomic_write_text(log_path, "")
        return run, 0, 0.0, None
    # Config first: other shapes (buffer_size, num_envs) would otherwise fail inside orbax's restore.
    previous = json.loads(config_path.read_text()) if config_path.exists() else {}
    # a field added since the run started, at its default, is the run's own program
    previous = {**json.loads(json.dumps(dataclasses.asdict(SACConfig()))), **previous} if previous else {}
    diff = config_diff(previous, json.loads(config_text))
    if diff == ["total_steps"] and cfg.total_steps >= previous["total_steps"]:
        # a longer run of the same program (chunk keys fold in the chunk index, not the chunk count)
        logging.info("SAC %s: extending the run from %d to %d steps", cfg.env, previous["total_steps"], cfg.total_steps)
        atomic_write_text(config_path, config_text)
        diff = []
    if diff:
        raise ValueError(
            f"{config_path}: the run in {out} was started with another SACConfig (differs in "
            f"{diff}); resume with the same settings or train into a new directory"
        )
    restored = store.restore_latest(run)
    assert restored is not None  # latest_step() found a checkpoint
    run, meta = restored
    start = meta["checkpoint"] + 1
    # Chunks after the restored state are recomputed, identically: their log lines go.
    kept = [ln for ln in read_log(out) if ln["checkpoint"] < start] if log_path.exists() else []
    atomic_write_text(log_path, "".join(json.dumps(ln) + "\n" for ln in kept))
    logging.info("SAC %s: resumed after checkpoint %d (env step %d)", cfg.env, start - 1, meta["env_step"])
    return run, start, meta["wall_s"], (kept[-1] if kept else None)


def env_step_at(cfg: SACConfig, index: int) -> int:
    """Env steps done when checkpoint ``index`` is taken (0: after the random warm-up)."""
    return cfg.random_steps + index * cfg.checkpoint_every


def make_recorder(cfg: SACConfig, out: pathlib.Path, evaluate: Callable | None, eval_key: Array) -> Callable:
    """``record(run, index, metrics, t0) -> line``: save checkpoint ``index``'s actor and append its log
    line (chunk metrics, mean return of the training episodes that ended in the chunk, optional MJX eval,
    buffer provenance)."""
    n_ckpt = cfg.num_chunks + 1

    def record(run: RunState, index: int, metrics: dict, t0: float) -> dict:
        params, step = run.learner.actor.params, env_step_at(cfg, index)
        save_checkpoint(out, index, step, params, cfg)
        line = {"checkpoint": index, "env_step": step, "wall_s": round(time.time() - t0, 2)}
        line |= {k: float(v) for k, v in metrics.items()}
        eps, ret_sum = line.pop("train_episodes", 0.0), line.pop("train_return_sum", 0.0)
        line |= {"train_episodes": int(eps), "train_return": ret_sum / eps if eps else float("nan")}
        if evaluate is not None and (index % cfg.eval_every == 0 or index == n_ckpt - 1):
            sto, det = evaluate(params, jax.random.fold_in(eval_key, index))
            line |= {
                "eval_stochastic_mean": float(sto.mean()),
                "eval_stochastic_std": float(sto.std()),
                "eval_deterministic_mean": float(det.mean()),
            }
        line["buffer_histogram"] = buffer_histogram(run.buffer, n_ckpt).tolist()
        with (out / "train_log.jsonl").open("a") as f:
            f.write(json.dumps(line) + "\n")
        return line

    return record


def _state_due(index: int, end: int, state_every: int, state_every_s: float | None, since_save_s: float) -> bool:
    if index >= end - 1:  # the call's last chunk: stop_after leaves the run resumable right here
        return True
    if state_every_s is not None:
        return since_save_s >= state_every_s
    return index % state_every == 0


def train(
    cfg: SACConfig,
    out_dir: str | pathlib.Path,
    log_fn: Callable[[dict], None] | None = None,
    env: Any = None,
    *,
    state_every: int = 1,
    state_every_s: float | None = None,
    stop_after: int | None = None,
) -> dict:
    """Run (or resume) SAC; write ``out_dir/{config.json, train_log.jsonl, checkpoints/ckpt_XXXX.{npz,json}}``.

    Checkpoint 0 is the initial actor (after the random warm-up); checkpoint k the actor after
    chunk k. Each log line holds the env step, chunk metrics, mean training-episode return,
    wall-clock, optional MJX eval returns, and ``buffer_histogram`` (rows held per producer:
    [random, ckpt 0, ckpt 1, ...]). Returns the last log line.

    Resume: every ``state_every`` chunks -- or, with ``state_every_s``, after the first chunk that
    ends at least that many seconds after the previous save -- and after the last chunk of the call,
    the whole run state (learner, optimisers, vector env states, replay buffer: ~170 MB at 1M rows)
    goes to an orbax checkpoint in ``out_dir/state``. Saving costs ~1 s, so on a GPU, where a chunk
    takes a few seconds, a time interval bounds the overhead and the work a kill can lose.
    Calling ``train`` again on the same directory with the same config continues after the newest
    one, and since chunk k's keys depend only on (seed, k) the run ends exactly where an
    uninterrupted one would (same backend). ``stop_after``: return after this many chunks of this call.
    """
    cfg.validate()
    _check_intervals(state_every, state_every_s)
    out = pathlib.Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    # env: any object with reset(key)/step(state, a) on one env, obs_dim, action_size, max_episode_steps
    # and State fields obs/reward/done/terminated (tests pass a toy env); default: the MJX env of cfg.
    env = make_env(cfg) if env is None else env
    nets = make_nets(cfg, env.action_size)
    k_init, k_run, k_eval = jax.random.split(jax.random.key(cfg.seed), 3)
    store = CheckpointStore(out / "state", max_to_keep=1)
    run, start, wall_offset, line = _start_or_resume(cfg, out, store, init_run(cfg, env, nets, k_init))
    warmup = make_chunk(cfg, env, nets, cfg.random_steps // cfg.num_envs, n_updates=0) if start == 0 else None
    chunks = {}  # compiled chunk per update count (one unless updates_schedule)

    def chunk(k: int) -> Callable:
        u = cfg.updates_for_chunk(k)
        if u not in chunks:
            chunks[u] = make_chunk(cfg, env, nets, cfg.steps_per_chunk, n_updates=u)
        return chunks[u]

    evaluate = make_mjx_evaluate(env, nets, cfg.eval_episodes) if cfg.eval_episodes > 0 else None
    record = make_recorder(cfg, out, evaluate, k_eval)
    n_ckpt = cfg.num_chunks + 1
    end = n_ckpt if stop_after is None else min(n_ckpt, max(start, 1) + stop_after)  # the warm-up is extra
    t0, last_save = time.time() - wall_offset, time.time()
    for k in range(start, end):
        # Chunk 0 is the warm-up; chunk k's rows are tagged with checkpoint k-1, whose params collected them.
        run, m = (warmup if k == 0 else chunk(k))(run, jax.random.fold_in(k_run, k), jnp.int32(k - 1))  # pyright: ignore[reportOptionalCall]
        line = record(run, k, m, t0)
        if log_fn is not None:
            log_fn(line)
        if _state_due(k, end, state_every, state_every_s, time.time() - last_save):
            # After the log line: a kill between the two only repeats this chunk on resume.
            store.save(k, run, {"checkpoint": k, "env_step": line["env_step"], "wall_s": line["wall_s"]})
            last_save = time.time()
    assert line is not None  # the loop ran, or the resumed log kept the restored checkpoint's line
    return line


def read_log(out_dir: str | pathlib.Path) -> list[dict]:
    path = pathlib.Path(out_dir) / "train_log.jsonl"
    return [json.loads(s) for s in path.read_text().splitlines() if s.strip()]
