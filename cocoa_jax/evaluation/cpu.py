"""Policy evaluation on gymnasium's C MuJoCo envs, with the contract of ``evaluation.mjx.evaluate``.

``evaluate_cpu`` runs the same ``policy_apply(params, obs, key)`` on ``N x E`` C envs
(``cocoa_jax.envs.cpu.make_cpu``) spread over worker processes (one chunk of envs per process, stepped
in lock-step; the policy runs batched in jax in the parent). Reset noise comes from gymnasium's own
RNG seeded from ``key``, so episodes are statistically, not bitwise, the same as the MJX ones.
"""

from __future__ import annotations

import functools
import math
import multiprocessing as mp
import os

import jax
import numpy as np

from cocoa_jax.data.tasks import normalized_score
from cocoa_jax.envs.cpu import make_cpu
from cocoa_jax.envs.locomotion import parse_env_name
from cocoa_jax.evaluation.mjx import _flatten_lead, flat_policy_keys  # shared params and key handling

# Evaluations of at most this many episodes step their envs in the calling process: starting workers
# (each imports jax and mujoco, seconds apiece) would cost more.
IN_PROCESS_EPISODES = 16


class _EnvChunk:
    """A group of C envs stepped in lock-step; finished envs stay put (no autoreset)."""

    def __init__(self, name, version, seeds, max_steps, terminate):
        self.envs = [
            make_cpu(name, version, max_episode_steps=max_steps, terminate_when_unhealthy=terminate) for _ in seeds
        ]
        self.obs = np.stack([e.reset(seed=int(s))[0] for e, s in zip(self.envs, seeds)])
        self.alive = np.ones(len(self.envs), bool)

    def step(self, actions):
        rew = np.zeros(len(self.envs))
        done = ~self.alive
        for i, e in enumerate(self.envs):
            if self.alive[i]:
                o, r, term, trunc, _ = e.step(actions[i])
                self.obs[i], rew[i], done[i] = o, r, term or trunc
        self.alive &= ~done
        return self.obs, rew, done


def _serve(conn):
    """A worker: ("reset", env args) builds its chunk of envs and answers their first observations;
    ("step", actions) steps them; None ends it."""
    chunk = None
    while True:
        msg = conn.recv()
        if msg is None:
            break
        kind, payload = msg
        if kind == "reset":
            chunk = _EnvChunk(*payload)
            conn.send(chunk.obs)
        else:
            conn.send(chunk.step(payload))  # pyright: ignore[reportOptionalMemberAccess]  # a reset comes first
    conn.close()


class EnvWorkers:
    """Worker processes that step C envs for :func:`evaluate_cpu` and stay up between its calls: each
    worker imports jax and mujoco when it starts (seconds apiece), which a run that evaluates every few
    epochs would otherwise pay on every call. Use as a context manager, or ``close()`` it."""

    def __init__(self, num_workers: int):
        if num_workers < 1:
            raise ValueError(f"EnvWorkers: num_workers={num_workers} must be >= 1")
        ctx = mp.get_context("spawn")  # fork after jax initialised is unsafe
        self.pipes, self._procs = [], []
        for _ in range(num_workers):
            parent, child = ctx.Pipe()
            proc = ctx.Process(target=_serve, args=(child,), daemon=True)
            proc.start()
            self.pipes.append(parent)
            self._procs.append(proc)

    @property
    def size(self) -> int:
        return len(self.pipes)

    def close(self) -> None:
        for pipe in self.pipes:
            try:
                pipe.send(None)
            except (BrokenPipeError, OSError):
                pass
        for proc in self._procs:
            proc.join(timeout=10)
        self.pipes, self._procs = [], []

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


class _InProcess:
    """A worker's pipe protocol without a process: for few envs, where starting workers (each
    imports jax and mujoco, seconds apiece) costs more than stepping the envs here."""

    def __init__(self):
        self._chunk, self._reply = None, None

    def send(self, msg):
        kind, payload = msg
        if kind == "reset":
            self._chunk = _EnvChunk(*payload)
            self._reply = self._chunk.obs
        else:
            self._reply = self._chunk.step(payload)  # pyright: ignore[reportOptionalMemberAccess]  # a reset comes first

    def recv(self):
        return self._reply


@functools.partial(jax.jit, static_argnames=("policy_apply", "deterministic", "per_policy"))
def _batched_act(policy_apply, deterministic, flat, obs, key, t, per_policy=False):
    """obs [N, E, obs_dim] -> actions [N, E, act_dim]; module-level so repeated evaluations reuse it.
    ``per_policy``: ``key`` is ``[N]``, one per policy (as in ``evaluation.mjx.evaluate``)."""
    n, e = obs.shape[:2]
    if deterministic:
        return jax.vmap(lambda p, o: jax.vmap(lambda oo: policy_apply(p, oo, None))(o))(flat, obs)
    if per_policy:
        keys = jax.vmap(lambda k: jax.random.split(jax.random.fold_in(k, t), e))(key)
    else:
        keys = jax.random.split(jax.random.fold_in(key, t), (n, e))
    return jax.vmap(lambda p, o, k: jax.vmap(lambda oo, kk: policy_apply(p, oo, kk))(o, k))(flat, obs, keys)


def evaluate_cpu(
    name: str,
    policy_apply,
    params,
    key: jax.Array,
    num_episodes: int,
    max_steps: int = 1000,
    *,
    version: str | None = None,
    batch_ndim: int = 1,
    deterministic: bool = True,
    num_workers: int | None = None,
    terminate_when_unhealthy: bool = True,
    workers: EnvWorkers | None = None,
) -> dict:
    """Same contract as ``evaluation.mjx.evaluate`` (one key, or one per policy) on gymnasium's C envs;
    returns numpy arrays ``returns``, ``lengths``, ``scores`` of shape ``[*lead, E]``.

    ``num_workers``: worker processes; default all cores (or ``workers.size``), or none (0: step every
    env in this process) for at most ``IN_PROCESS_EPISODES`` episodes. ``workers``: processes kept up between calls
    (:class:`EnvWorkers`); without them, this call starts its own and ends them."""
    name, version = parse_env_name(name, version)
    flat, lead = _flatten_lead(params, batch_ndim)
    n, e = math.prod(lead), num_episodes
    total = n * e
    if num_workers is None:
        num_workers = (
            0 if total <= IN_PROCESS_EPISODES else (workers.size if workers is not None else (os.cpu_count() or 1))
        )
    num_workers = min(num_workers, total, workers.size) if workers is not None else min(num_workers, total)
    key, per_policy = flat_policy_keys(key, lead)
    if per_policy:  # policy i's episodes depend only on its own key
        seeds = np.asarray(jax.vmap(lambda k: jax.random.randint(k, (e,), 0, 2**31 - 1))(key)).reshape(total)
    else:
        seeds = np.asarray(jax.random.randint(key, (total,), 0, 2**31 - 1))
    chunks = np.array_split(np.arange(total), max(num_workers, 1))
    owned = EnvWorkers(num_workers) if num_workers > 0 and workers is None else None
    pipes = [_InProcess()] if num_workers == 0 else (owned or workers).pipes[:num_workers]  # pyright: ignore[reportOptionalMemberAccess]
    act = lambda obs, t: _batched_act(policy_apply, deterministic, flat, obs, key, t, per_policy)
    try:
        for pipe, c in zip(pipes, chunks):
            pipe.send(("reset", (name, version, seeds[c], max_steps, terminate_when_unhealthy)))
        ret, length = _run_episodes(name, pipes, chunks, act, (n, e), max_steps)
    except BaseException:
        if workers is not None:  # a worker may owe a reply: the processes cannot serve another call
            workers.close()
        raise
    finally:
        if owned is not None:
            owned.close()
    shape = lead + (e,)
    ret = ret.reshape(shape)
    return {"returns": ret, "lengths": length.reshape(shape), "scores": np.asarray(normalized_score(name, ret))}


def _run_episodes(name: str, pipes, chunks, act, ne: tuple[int, int], max_steps: int):
    """Step every env in lock-step until all are done: (returns [N·E], lengths [N·E])."""
    n, e = ne
    total = n * e
    obs = np.concatenate([p.recv() for p in pipes])
    ret, length, alive = np.zeros(total), np.zeros(total, np.int32), np.ones(total, bool)
    for t in range(max_steps):
        # numpy in: jit places it beside the policy's parameters (the host's CPU under asynchronous evaluation)
        a = np.asarray(act(obs.reshape(n, e, -1).astype(np.float32), t)).reshape(total, -1)
        if not np.all(np.isfinite(a[alive])):
            raise ValueError(f"evaluate_cpu({name}): policy produced non-finite actions")
        for p, c in zip(pipes, chunks):
            p.send(("step", a[c]))
        outs = [p.recv() for p in pipes]
        obs = np.concatenate([o[0] for o in outs])
        rew = np.concatenate([o[1] for o in outs])
        done = np.concatenate([o[2] for o in outs])
        ret += np.where(alive, rew, 0.0)
        length += alive
        alive &= ~done
        if not alive.any():
            break
    return ret, length
