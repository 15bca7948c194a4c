"""Compiled online SAC on vectorised MJX envs: the behaviour policies of the D4RL-style datasets.

rlkit-like (d4rl.md §1, §7; offlinerlkit.md §1.3-1.4): 2x256 ReLU actor and twin critics, the project's
tanh-Gaussian actor (``networks.TanhGaussianActor``), auto-entropy with target ``-act_dim``, Adam 3e-4,
gamma 0.99, tau 0.005, batch 256, uniform random actions for the first ``random_steps`` env steps.
Update order per step: critics -> actor -> alpha -> Polyak (as the Kit's SACPolicy).

Structure (style.md §2.8-2.9): one compiled program per checkpoint interval ("chunk"), a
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
from typing import Any, Callable

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct
from flax.training.train_state import TrainState

from cocoa_jax import envs as envs_lib
from cocoa_jax import networks
from cocoa_jax.behavior import policy_io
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
    random_steps: int = 10_000  # uniform-random warm-up, no updates (rlkit's min_num_steps_before_training)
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

    def validate(self) -> None:
        for name in ("checkpoint_every", "random_steps"):
            if getattr(self, name) % self.num_envs:
                raise ValueError(f"SACConfig.{name}={getattr(self, name)} must be a multiple of num_envs={self.num_envs}")
        if self.num_chunks < 1:
            raise ValueError(f"SACConfig.total_steps={self.total_steps} leaves no training chunk after random_steps="
                             f"{self.random_steps} with checkpoint_every={self.checkpoint_every}")
        if self.random_steps < self.batch_size:
            raise ValueError(f"SACConfig.random_steps={self.random_steps} must be >= batch_size={self.batch_size} "
                             f"(the first update samples from the warm-up data)")


# --------------------------------------------------------------------------------------------------
# Replay buffer: fixed-capacity arrays, ring pointer
# --------------------------------------------------------------------------------------------------


@struct.dataclass
class Buffer:
    obs: Array  # [C, obs_dim]
    action: Array  # [C, act_dim]
    reward: Array  # [C]
    next_obs: Array  # [C, obs_dim]
    mask: Array  # [C] 1 - terminated: bootstrap through truncation, not termination
    policy_id: Array  # [C] int32 checkpoint that produced the row (-1 random warm-up)
    ptr: Array  # [] int32 next write position
    size: Array  # [] int32 rows filled

    @property
    def capacity(self) -> int:
        return self.reward.shape[0]


def buffer_init(capacity: int, obs_dim: int, act_dim: int) -> Buffer:
    f = jnp.float32
    return Buffer(jnp.zeros((capacity, obs_dim), f), jnp.zeros((capacity, act_dim), f), jnp.zeros(capacity, f),
                  jnp.zeros((capacity, obs_dim), f), jnp.zeros(capacity, f), jnp.full(capacity, -2, jnp.int32),
                  jnp.zeros((), jnp.int32), jnp.zeros((), jnp.int32))


def buffer_push(buf: Buffer, rows: dict[str, Array]) -> Buffer:
    """Write n rows at the ring pointer, wrapping and overwriting the oldest."""
    n = rows["reward"].shape[0]
    idx = (buf.ptr + jnp.arange(n)) % buf.capacity
    new = {k: getattr(buf, k).at[idx].set(v.astype(getattr(buf, k).dtype)) for k, v in rows.items()}
    return buf.replace(**new, ptr=(buf.ptr + n) % buf.capacity, size=jnp.minimum(buf.size + n, buf.capacity))


def buffer_sample(buf: Buffer, key: Array, batch_size: int) -> dict[str, Array]:
    idx = jax.random.randint(key, (batch_size,), 0, buf.size)
    return {k: getattr(buf, k)[idx] for k in ("obs", "action", "reward", "next_obs", "mask")}


def buffer_histogram(buf: Buffer, num_policies: int) -> np.ndarray:
    """Rows held per producing checkpoint: index 0 = random warm-up, i + 1 = checkpoint i."""
    valid = jnp.arange(buf.capacity) < buf.size
    ids = jnp.where(valid, buf.policy_id + 1, 0)
    return np.asarray(jnp.bincount(ids, weights=valid.astype(jnp.int32), length=num_policies + 1)).astype(np.int64)


# --------------------------------------------------------------------------------------------------
# Networks, state, losses
# --------------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class SACNets:
    actor: nn.Module
    critic: nn.Module  # twin ensemble: output [2, *batch]


def make_nets(cfg: SACConfig, act_dim: int) -> SACNets:
    net_cfg = networks.NetConfig(hidden_dims=tuple(cfg.hidden_dims), init="torch")
    return SACNets(networks.make_actor(net_cfg, act_dim, "tanh_gaussian"), networks.make_critic(net_cfg, 2))


@struct.dataclass
class Learner:
    actor: TrainState
    critic: TrainState
    critic_target: Any
    alpha: TrainState  # params: {'log_alpha': scalar}, starts at 0 (alpha = 1)


@struct.dataclass
class RunState:
    learner: Learner
    env_state: envs_lib.State  # batched [num_envs]
    ep_return: Array  # [num_envs] running return of the current training episode
    buffer: Buffer


def init_learner(cfg: SACConfig, nets: SACNets, obs_dim: int, act_dim: int, key: Array) -> Learner:
    k_a, k_c = jax.random.split(key)
    obs, act = jnp.zeros((1, obs_dim)), jnp.zeros((1, act_dim))
    actor_p = nets.actor.init(k_a, obs)
    critic_p = nets.critic.init(k_c, obs, act)
    return Learner(
        actor=TrainState.create(apply_fn=nets.actor.apply, params=actor_p, tx=optax.adam(cfg.actor_lr)),
        critic=TrainState.create(apply_fn=nets.critic.apply, params=critic_p, tx=optax.adam(cfg.critic_lr)),
        critic_target=critic_p,
        alpha=TrainState.create(apply_fn=None, params={"log_alpha": jnp.zeros((), jnp.float32)},
                               tx=optax.adam(cfg.alpha_lr)),
    )


def critic_loss(critic_p, learner: Learner, batch, key, cfg: SACConfig):
    """mean over critics of mean((Q_j(s,a) - y)^2), y = r + gamma * mask * (min_j Qbar_j(s',a') - alpha log pi)."""
    dist = learner.actor.apply_fn(learner.actor.params, batch["next_obs"])
    a2, logp2 = dist.sample_and_log_prob(key)
    q_next = learner.critic.apply_fn(learner.critic_target, batch["next_obs"], a2).min(0)
    alpha = jnp.exp(learner.alpha.params["log_alpha"])
    y = jax.lax.stop_gradient(batch["reward"] + cfg.gamma * batch["mask"] * (q_next - alpha * logp2))
    q = learner.critic.apply_fn(critic_p, batch["obs"], batch["action"])
    loss = jnp.mean(jnp.square(q - y)) * q.shape[0]  # sum over critics of their MSE
    return loss, {"critic_loss": loss, "q": q.mean()}


def actor_loss(actor_p, learner: Learner, batch, key):
    dist = learner.actor.apply_fn(actor_p, batch["obs"])
    a, logp = dist.sample_and_log_prob(key)
    q = learner.critic.apply_fn(learner.critic.params, batch["obs"], a).min(0)
    alpha = jnp.exp(learner.alpha.params["log_alpha"])
    loss = jnp.mean(alpha * logp - q)
    return loss, {"actor_loss": loss, "entropy": -logp.mean(), "logp": logp}


def alpha_loss(alpha_p, logp, target_entropy: float):
    """L = -mean(log_alpha * (log pi + H_target)), log pi detached."""
    log_alpha = alpha_p["log_alpha"]
    loss = -jnp.mean(log_alpha * jax.lax.stop_gradient(logp + target_entropy))
    return loss, {"alpha_loss": loss, "alpha": jnp.exp(log_alpha)}


def sac_update(learner: Learner, batch, key, cfg: SACConfig, target_entropy: float):
    k_c, k_a = jax.random.split(key)
    g, m_c = jax.grad(critic_loss, has_aux=True)(learner.critic.params, learner, batch, k_c, cfg)
    learner = learner.replace(critic=learner.critic.apply_gradients(grads=g))
    g, m_a = jax.grad(actor_loss, has_aux=True)(learner.actor.params, learner, batch, k_a)
    learner = learner.replace(actor=learner.actor.apply_gradients(grads=g))
    g, m_t = jax.grad(alpha_loss, has_aux=True)(learner.alpha.params, m_a.pop("logp"), target_entropy)
    learner = learner.replace(alpha=learner.alpha.apply_gradients(grads=g))
    target = optax.incremental_update(learner.critic.params, learner.critic_target, cfg.tau)
    return learner.replace(critic_target=target), m_c | m_a | m_t


# --------------------------------------------------------------------------------------------------
# Vectorised env step with auto-reset
# --------------------------------------------------------------------------------------------------


def env_step(env: envs_lib.Env, state: envs_lib.State, action: Array, key: Array):
    """One env: step, then reset if the episode ended. Returns (next state, transition, done, reward)."""
    s2 = env.step(state, action)
    finite = jnp.isfinite(s2.reward) & jnp.all(jnp.isfinite(s2.obs))
    # A non-finite physics state ends the episode; keep it out of the buffer's targets.
    trans = {
        "obs": state.obs, "action": action, "reward": jnp.where(finite, s2.reward, 0.0),
        "next_obs": jnp.where(finite, s2.obs, state.obs),
        "mask": jnp.where(finite & ~s2.terminated, 1.0, 0.0),
    }
    fresh = env.reset(key)
    nxt = jax.tree.map(lambda a, b: jnp.where(s2.done, a, b), fresh, s2)
    return nxt, trans, s2.done, trans["reward"]


def make_chunk(cfg: SACConfig, env: envs_lib.Env, nets: SACNets, steps: int, learn: bool) -> Callable:
    """``chunk(run, key, policy_id) -> (run, metrics)``: ``steps`` vector env steps, each followed by
    ``updates_per_step`` SAC updates if ``learn`` (else uniform random actions, no updates)."""
    act_dim = env.action_size
    target_entropy = float(-act_dim if cfg.target_entropy is None else cfg.target_entropy)
    v_step = jax.vmap(env_step, in_axes=(None, 0, 0, 0))

    def vec_step(carry, key):
        run, policy_id = carry
        k_act, k_reset, k_upd = jax.random.split(key, 3)
        obs = run.env_state.obs
        if learn:
            action, _ = nets.actor.apply(run.learner.actor.params, obs).sample_and_log_prob(k_act)
        else:
            action = jax.random.uniform(k_act, (obs.shape[0], act_dim), minval=-1.0, maxval=1.0)
        env_state, trans, done, reward = v_step(env, run.env_state, action, jax.random.split(k_reset, obs.shape[0]))
        trans["policy_id"] = jnp.full(obs.shape[0], policy_id, jnp.int32)
        buffer = buffer_push(run.buffer, trans)
        ep_return = run.ep_return + reward
        finished = {"return_sum": jnp.sum(jnp.where(done, ep_return, 0.0)), "episodes": jnp.sum(done)}
        run = run.replace(env_state=env_state, buffer=buffer, ep_return=jnp.where(done, 0.0, ep_return))
        metrics = finished
        if learn:
            def one(learner, k):
                k_b, k_u = jax.random.split(k)
                return sac_update(learner, buffer_sample(run.buffer, k_b, cfg.batch_size), k_u, cfg, target_entropy)

            learner, m = jax.lax.scan(one, run.learner, jax.random.split(k_upd, cfg.updates_per_step))
            run = run.replace(learner=learner)
            metrics = metrics | jax.tree.map(jnp.mean, m)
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
    run = RunState(learner=learner, env_state=env_state, ep_return=jnp.zeros(cfg.num_envs),
                   buffer=buffer_init(cfg.buffer_size, env.obs_dim, env.action_size))
    # Distinct buffers for every leaf (the target starts as the critic's arrays): the chunk donates them.
    return jax.tree.map(lambda x: jnp.array(x, copy=True), run)


def save_checkpoint(out: pathlib.Path, index: int, step: int, actor_params, cfg: SACConfig) -> pathlib.Path:
    """The actor in the shipped format (``checkpoints/ckpt_0007.npz`` + card without eval numbers yet)."""
    card = policy_io.PolicyCard(env=cfg.env, name=f"ckpt_{index:04d}", version=cfg.version, training_step=step,
                                checkpoint_index=index, seed=cfg.seed, hidden_dims=tuple(cfg.hidden_dims))
    stem = out / "checkpoints" / card.name
    return policy_io.write_policy_files(stem.with_suffix(".npz"), stem.with_suffix(".json"),
                                        policy_io.policy_from_flax(actor_params), card)


def train(cfg: SACConfig, out_dir: str | pathlib.Path, log_fn: Callable[[dict], None] | None = None,
          env: Any = None, *, state_every: int = 1, state_every_s: float | None = None,
          stop_after: int | None = None) -> dict:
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
    if state_every < 1:
        raise ValueError(f"state_every={state_every} must be >= 1 (chunks between resumable states)")
    if state_every_s is not None and state_every_s < 0:
        raise ValueError(f"state_every_s={state_every_s} must be >= 0 (seconds between resumable states)")
    out = pathlib.Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    config_path, config_text = out / "config.json", json.dumps(dataclasses.asdict(cfg), indent=1, sort_keys=True)
    # env: any object with reset(key)/step(state, a) on one env, obs_dim, action_size, max_episode_steps
    # and State fields obs/reward/done/terminated (tests pass a toy env); default: the MJX env of cfg.
    env = make_env(cfg) if env is None else env
    nets = make_nets(cfg, env.action_size)
    key = jax.random.key(cfg.seed)
    k_init, k_run, k_eval = jax.random.split(key, 3)
    run = init_run(cfg, env, nets, k_init)
    n_ckpt = cfg.num_chunks + 1
    log_path = out / "train_log.jsonl"

    store = CheckpointStore(out / "state", max_to_keep=1)
    start, wall_offset, line = 0, 0.0, None
    if store.latest_step() is not None:
        # Config first: other shapes (buffer_size, num_envs) would otherwise fail inside orbax's restore.
        previous = json.loads(config_path.read_text()) if config_path.exists() else {}
        diff = config_diff(previous, json.loads(config_text))
        if diff:
            raise ValueError(f"{config_path}: the run in {out} was started with another SACConfig (differs in "
                             f"{diff}); resume with the same settings or train into a new directory")
        run, meta = store.restore_latest(run)
        start, wall_offset = meta["checkpoint"] + 1, meta["wall_s"]
        # Cut the log back to the restored state: chunks after it are recomputed, identically.
        kept = [ln for ln in read_log(out) if ln["checkpoint"] < start] if log_path.exists() else []
        atomic_write_text(log_path, "".join(json.dumps(ln) + "\n" for ln in kept))
        line = kept[-1] if kept else None
        logging.info("SAC %s: resumed after checkpoint %d (env step %d)", cfg.env, start - 1, meta["env_step"])
    else:
        atomic_write_text(config_path, config_text)
        atomic_write_text(log_path, "")
    warmup = make_chunk(cfg, env, nets, cfg.random_steps // cfg.num_envs, learn=False) if start == 0 else None
    chunk = make_chunk(cfg, env, nets, cfg.steps_per_chunk, learn=True)
    evaluate = make_mjx_evaluate(env, nets, cfg.eval_episodes) if cfg.eval_episodes > 0 else None
    t0 = time.time() - wall_offset
    first = max(start, 1)  # first learning chunk of this call (the warm-up is checkpoint 0)
    end = n_ckpt if stop_after is None else min(n_ckpt, first + stop_after)
    last_save = time.time()

    def due(index: int) -> bool:
        if index >= end - 1:  # the call's last chunk: stop_after leaves the run resumable right here
            return True
        if state_every_s is not None:
            return time.time() - last_save >= state_every_s
        return index % state_every == 0

    def record(index: int, step: int, metrics: dict) -> dict:
        nonlocal last_save
        params = run.learner.actor.params
        save_checkpoint(out, index, step, params, cfg)
        line = {"checkpoint": index, "env_step": step, "wall_s": round(time.time() - t0, 2)}
        line |= {k: float(v) for k, v in metrics.items()}
        eps, ret_sum = line.pop("train_episodes", 0.0), line.pop("train_return_sum", 0.0)
        line["train_episodes"] = int(eps)
        line["train_return"] = ret_sum / eps if eps else float("nan")  # training episodes ended in the chunk
        if evaluate is not None and (index % cfg.eval_every == 0 or index == n_ckpt - 1):
            sto, det = evaluate(params, jax.random.fold_in(k_eval, index))
            line |= {"eval_stochastic_mean": float(sto.mean()), "eval_stochastic_std": float(sto.std()),
                     "eval_deterministic_mean": float(det.mean())}
        line["buffer_histogram"] = buffer_histogram(run.buffer, n_ckpt).tolist()
        with log_path.open("a") as f:
            f.write(json.dumps(line) + "\n")
        if log_fn is not None:
            log_fn(line)
        if due(index):
            # After the log line: a kill between the two only repeats this chunk on resume.
            store.save(index, run, {"checkpoint": index, "env_step": step, "wall_s": line["wall_s"]})
            last_save = time.time()
        return line

    if start == 0:
        run, m = warmup(run, jax.random.fold_in(k_run, 0), jnp.int32(-1))
        line = record(0, cfg.random_steps, m)
        start = 1
    for k in range(start, end):
        # Chunk k's rows are tagged with checkpoint k-1: the params that started collecting them.
        run, m = chunk(run, jax.random.fold_in(k_run, k), jnp.int32(k - 1))
        line = record(k, cfg.random_steps + k * cfg.checkpoint_every, m)
    return line


def read_log(out_dir: str | pathlib.Path) -> list[dict]:
    path = pathlib.Path(out_dir) / "train_log.jsonl"
    return [json.loads(s) for s in path.read_text().splitlines() if s.strip()]
