"""Evaluating policy snapshots: learning-curve groups, their evaluation keys, and the evaluator.

MJX evaluation is latency-bound (up to ~1,000 episodes cost about what 40 do), so snapshots are
evaluated together: the learning curve's (every ``eval_every`` epochs) ``eval_group`` at a time, and
the paper's metric, the last ``last_k`` epochs' actors, in one call at the end. A snapshot's episodes
depend only on (run seed, epoch, global seed index), never on its group or the seeds beside it.

In C MuJoCo (``eval_backend="cpu"``) a curve group is evaluated in a background thread while the
epochs go on (``async_eval``): the envs step in worker processes and the policy on the host's CPU
device, so neither waits behind the accelerator's queue of training work.
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import functools
import json
import math
import os
import pathlib
import time
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from cocoa_jax import algos
from cocoa_jax import data as data_lib
from cocoa_jax.networks import check_compute_dtype_backend
from cocoa_jax.train.config import TrainConfig


class CurveGroup:
    """Learning-curve snapshots waiting to be evaluated together: ``buffer`` [G, S, ...actor], one slot
    per pending epoch in ``epochs``. A group is evaluated when G are pending or at the last curve
    epoch, so its members (and their evaluation keys) depend only on the schedule, not on where a run
    was stopped and resumed. Unused slots are evaluated too (free on a latency-bound MJX batch, and one
    compiled shape); the CPU evaluator gets only the pending slots (its cost grows with episodes)."""

    def __init__(self, size: int, actor_like, last_epoch: int):
        self.size, self.last_epoch = size, last_epoch
        self.buffer = jax.tree.map(lambda x: jnp.zeros((size,) + x.shape, x.dtype), actor_like)
        self.epochs: list[int] = []

    def add(self, epoch: int, actor) -> None:
        slot = len(self.epochs)
        self.buffer = jax.tree.map(lambda buf, x: buf.at[slot].set(x), self.buffer, actor)
        self.epochs.append(epoch)

    def full_at(self, epoch: int) -> bool:
        return bool(self.epochs) and (len(self.epochs) == self.size or epoch == self.last_epoch)


@dataclasses.dataclass
class InFlight:
    """A curve group under evaluation: its epochs, its actors ``[n, S]`` (a checkpoint taken meanwhile
    saves them as still pending, and a resumed run evaluates them again) and the evaluation's future,
    whose result is ``(returns, scores, lengths, seconds)``."""

    epochs: list[int]
    actors: Any
    future: concurrent.futures.Future


def eval_keys(k_eval: jax.Array, epochs: list[int], n: int, global_seeds: jax.Array) -> jax.Array:
    """``[n, S]`` evaluation keys: slot j holds the snapshot of ``epochs[j]`` (spare slots: epoch 0),
    seed g's key ``fold_in(fold_in(k_eval, epoch), g)``."""
    ep = jnp.asarray(list(epochs) + [0] * (n - len(epochs)), jnp.int32)

    def one(e, g):
        return jax.random.fold_in(jax.random.fold_in(k_eval, e), g)

    return jax.vmap(lambda e: jax.vmap(lambda g: one(e, g))(global_seeds))(ep)


def resolve_eval_group(cfg: TrainConfig, workdir: pathlib.Path, actor_bytes: Callable[[], int]) -> TrainConfig:
    """Fix ``eval_group`` for this run: the value a resumed run started with (its checkpoints hold
    groups of that size), else ``curve_group_size`` (``actor_bytes()`` is only traced
    then). config.json records the result."""
    if cfg.eval_group is not None:
        return cfg
    config_path = workdir / "config.json"
    if config_path.exists():
        saved = json.loads(config_path.read_text()).get("train", {}).get("eval_group")
        if isinstance(saved, int):
            return dataclasses.replace(cfg, eval_group=saved)
    return dataclasses.replace(cfg, eval_group=cfg.curve_group_size(actor_bytes()))


def actor_bytes(algo: algos.Algorithm) -> int:
    """Bytes of one seed's actor parameters (shapes only; nothing is initialised)."""
    shapes = jax.eval_shape(lambda k: algo.policy_params(algo.init(k, None)).actor, jax.random.key(0))
    return int(sum(math.prod(x.shape) * x.dtype.itemsize for x in jax.tree.leaves(shapes)))


def stacked_policy(actors, pp: algos.PolicyParams) -> algos.PolicyParams:
    """A [K, S] stack of actor snapshots with the (frozen) COCOA parameters broadcast alongside."""
    k = jax.tree.leaves(actors)[0].shape[0]
    return algos.PolicyParams(actor=actors, cocoa=jax.tree.map(lambda x: jnp.broadcast_to(x, (k,) + x.shape), pp.cocoa))


@functools.lru_cache(maxsize=16)
def policy_apply(algo: algos.Algorithm, keyed_mean: bool = False):
    """``(policy_params, obs, key | None) -> action``: the mean action when ``key`` is None; with
    ``keyed_mean`` the mean action whatever the key, which goes on to the anchors (heuristic anchors are
    drawn with it)."""

    def apply(pp, obs, key):
        return algo.act(pp, obs, key, keyed_mean or key is None)

    return apply


def _host():
    """The host's CPU device (None where jax was started without its CPU backend, e.g. JAX_PLATFORMS=cuda)."""
    try:
        return jax.devices("cpu")[0]
    except RuntimeError:
        return None


class Evaluator:
    """``run_eval(policy_params [K, S], keys [K, S]) -> (returns, scores, lengths)`` as numpy ``[K, S, E]``, in
    MJX or in gymnasium's C MuJoCo (``cfg.eval_backend``); ``submit`` the same as a future, in a background
    thread when ``asynchronous``; ``close()`` waits for it and ends the C evaluator's worker processes,
    which stay up between the run's evaluations."""

    def __init__(self, cfg: TrainConfig, task: data_lib.Task, algo: algos.Algorithm):
        # Heuristic anchors need a key at every step: the evaluator hands one out (the action stays the mean).
        self.keyed = cfg.heuristic_anchors
        self.cfg, self.task, self.apply = cfg, task, policy_apply(algo, self.keyed)
        self.backend = cfg.resolved_backend(jax.default_backend())
        # MJX evaluation runs on the accelerator that trains: in the background it would only queue behind it.
        background = cfg.async_eval if cfg.async_eval is not None else jax.default_backend() != "cpu"
        self.asynchronous = background and self.backend == "cpu" and _host() is not None
        if self.asynchronous:  # the policy runs on the host's CPU, whatever the default backend
            check_compute_dtype_backend(cfg.compute_dtype, "cpu", "the host CPU (the C-MuJoCo evaluator's policy)")
        self._workers = None
        self._thread: concurrent.futures.ThreadPoolExecutor | None = None
        if self.backend == "mjx":
            from cocoa_jax import envs

            self._env = envs.make(
                task.env_name,
                task.env_version,
                solver_iterations=cfg.solver_iterations,
                ls_iterations=cfg.ls_iterations,
            )

    def submit(self, pp, keys) -> concurrent.futures.Future:
        """The evaluation of ``pp`` as a future of ``(returns, scores, lengths, seconds)``: running in the
        background thread (one evaluation at a time) when ``asynchronous``, else done on return."""
        if not self.asynchronous:
            future = concurrent.futures.Future()
            t0 = time.perf_counter()
            future.set_result((*self(pp, keys), time.perf_counter() - t0))
            return future
        if self._thread is None:
            self._thread = concurrent.futures.ThreadPoolExecutor(max_workers=1, thread_name_prefix="curve-eval")
        pp, keys = jax.device_put((pp, keys), _host())

        def timed():
            t0 = time.perf_counter()
            return (*self(pp, keys), time.perf_counter() - t0)

        return self._thread.submit(timed)

    def __call__(self, pp, keys) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        if self.backend == "mjx":
            from cocoa_jax.evaluation import evaluate

            res = evaluate(
                self._env, self.apply, pp, keys, self.cfg.eval_episodes, batch_ndim=2, deterministic=not self.keyed
            )
            return np.asarray(res.returns), np.asarray(res.scores), np.asarray(res.lengths)
        from cocoa_jax.evaluation.cpu import IN_PROCESS_EPISODES, EnvWorkers, evaluate_cpu

        if self.asynchronous:  # the policy steps on the host, whatever the default device
            pp, keys = jax.device_put((pp, keys), _host())
        if self._workers is None and math.prod(keys.shape[:2]) * self.cfg.eval_episodes > IN_PROCESS_EPISODES:
            self._workers = EnvWorkers(os.cpu_count() or 1)
        out = evaluate_cpu(
            self.task.env_name,
            self.apply,
            pp,
            keys,
            self.cfg.eval_episodes,
            version=self.task.env_version,
            batch_ndim=2,
            workers=self._workers,
            deterministic=not self.keyed,
        )
        return np.asarray(out["returns"]), np.asarray(out["scores"]), np.asarray(out["lengths"])

    def close(self) -> None:
        if self._thread is not None:  # the workers may be serving it
            self._thread.shutdown(wait=True, cancel_futures=True)
            self._thread = None
        if self._workers is not None:
            self._workers.close()
            self._workers = None
