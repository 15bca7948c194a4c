"""One compiled epoch: ``jit(vmap_seeds(scan_periods(collect ► scan_updates(sample ► update))))``.

The per-seed carry is the agent state plus, for algorithms with model rollouts (``Algorithm.collect``),
a ring buffer of model rows; the whole carry is checkpointed. An epoch of ``steps`` updates runs
``steps / collect.every`` periods: each period rolls the model out once (for all seeds in one vmapped
call), pushes the rows into the buffer, then scans ``every`` updates on mixed real/model batches. The
period count is a scan length shared by every seed, so no per-seed ``lax.cond`` runs both branches.
Without rollouts an epoch is one scan of ``steps`` updates on dataset batches.

Seed i's randomness in epoch e is ``fold_in(seed_key_i, e)`` (:func:`epoch_keys`), so a run resumed from
a checkpoint continues to exactly the results of an uninterrupted run.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

from cocoa_jax import algos
from cocoa_jax import data as data_lib
from cocoa_jax.data.ring import RingBuffer, ring_init, ring_push, ring_sample
from cocoa_jax.train.lanes import LaneAnchors, with_values
from cocoa_jax.train.model_buffer import init_record, record_rollout, replay_capacity


class Carry(struct.PyTreeNode):
    """What one seed carries from epoch to epoch (a leading seed axis on every leaf in the trainer)."""

    agent: Any  # the algorithm's state
    buffer: RingBuffer | None = None  # model rows (Algorithm.collect); None: the dataset alone
    rollouts: RingBuffer | None = None  # the last rollouts' record (model_buffer), to checkpoint the rows by


def scan_mean_metrics(step: Callable, state, xs, unroll: int = 1):
    """``lax.scan`` of ``step(state, x) -> (state, metrics)`` over ``xs``; returns the metrics' mean.

    The mean is kept as a running float32 sum in the carry. Stacking the per-step metrics instead
    writes each of them into a ``[steps]`` buffer on every update, which is one dynamic-update-slice
    kernel per metric on the GPU (10 of IQL's ~100 kernels per update).
    """
    n = jax.tree.leaves(xs)[0].shape[0]
    _, m_shapes = jax.eval_shape(step, state, jax.tree.map(lambda x: x[0], xs))
    zeros = jax.tree.map(lambda m: jnp.zeros(m.shape, jnp.float32), m_shapes)

    def body(carry, x):
        st, acc = carry
        st, m = step(st, x)
        return (st, jax.tree.map(lambda a, v: a + v.astype(jnp.float32), acc, m)), None

    (state, acc), _ = jax.lax.scan(body, (state, zeros), xs, unroll=unroll)
    return state, jax.tree.map(lambda a: a / n, acc)


def epoch_keys(seed_keys: jax.Array, epoch: int) -> jax.Array:
    """``[S]`` keys of one epoch: ``fold_in(seed_key_i, epoch)``."""
    return _epoch_keys(seed_keys, epoch)


# compiled once (the epoch a traced scalar): run eagerly, the vmap is traced again every epoch
_epoch_keys = jax.jit(jax.vmap(jax.random.fold_in, in_axes=(0, None)))


def dataset_rows(algo: algos.Algorithm, agent, data: data_lib.Batch | data_lib.LaneRows, anchors, key, n: int):
    """``n`` dataset rows drawn uniformly, with their anchors under +COCOA: the precomputed ones
    (``anchors``: a ``DatasetAnchors``, or a lane's ``lanes.LaneAnchors``) or, without them, computed on the fly."""
    idx = data_lib.row_indices(data, key, n)
    b = data_lib.take_rows(data, idx)
    if anchors is not None:
        anc, nxt = anchors.take(idx)
        return algos.AnchoredBatch(b.observations, b.actions, b.rewards, b.next_observations, b.terminals, anc, nxt)
    if algo.config.cocoa:
        assert algo.anchor_fn is not None  # every +COCOA algorithm has one
        return algos.with_anchors(b, algo.anchor_fn, agent.cocoa, jax.random.fold_in(key, 1))
    return b


def mixed_rows(algo: algos.Algorithm, carry: Carry, data, anchors, key: jax.Array, batch_size: int):
    """A batch of ``algos.real_rows`` dataset rows followed by model rows from the buffer."""
    assert algo.collect is not None and carry.buffer is not None  # a model-based run
    n_real = algos.real_rows(batch_size, algo.collect.real_ratio)
    k_real, k_model = jax.random.split(key)
    real = dataset_rows(algo, carry.agent, data, anchors, k_real, n_real)
    model = ring_sample(carry.buffer, k_model, batch_size - n_real)
    return jax.tree.map(lambda a, b: jnp.concatenate([a, b.astype(a.dtype)]), real, model)


def init_buffer(algo: algos.Algorithm, agent_one, data: data_lib.Batch) -> RingBuffer | None:
    """An empty model buffer for one seed, its rows shaped as ``collect.rollout`` makes them."""
    if algo.collect is None:
        return None
    rows, _ = jax.eval_shape(algo.collect.rollout, agent_one, data, jax.random.key(0))
    return ring_init(jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape[1:], x.dtype), rows), algo.collect.capacity)


def seed_copies(tree, n: int):
    """``n`` copies of a one-seed pytree (an empty buffer) along a new leading seed axis, each its own array."""
    return jax.tree.map(lambda x: jnp.broadcast_to(x, (n,) + x.shape).copy(), tree)


def init_rollout_record(algo: algos.Algorithm, agent_one, data: data_lib.Batch, requested: int | None) -> RingBuffer:
    """An empty record of the last rollouts for one seed (``model_buffer``), of ``replay_capacity`` slots."""
    collect = algo.collect
    if collect is None or collect.policy is None or collect.with_policy is None:
        raise ValueError(
            "TrainConfig.model_buffer_checkpoint='replay' needs an algorithm whose ModelRollouts has policy "
            "and with_policy (how a rollout's actor is taken out and put back); use 'rows'"
        )
    key = jax.random.key(0)
    _, valid = jax.eval_shape(collect.rollout, agent_one, data, key)
    k = replay_capacity(collect, valid.shape[0], requested)
    return init_record(jax.eval_shape(collect.policy, agent_one), key, k)


def _updates(algo: algos.Algorithm, batch_fn: Callable, agent, keys: jax.Array):
    """Scan ``update(state, batch_fn(state, k_batch), k_update)`` over ``keys``; mean metrics."""

    def body(st, k):
        k_idx, k_up = jax.random.split(k)
        return algo.update(st, batch_fn(st, k_idx), k_up)

    return scan_mean_metrics(body, agent, keys)


def rollout_metrics(rows, valid: jax.Array) -> dict[str, jax.Array]:
    """What one rollout stored: its rows kept (terminated rows stop) and their mean reward (the Kit's
    ``rollout_info``; MOPO's is the penalised reward)."""
    kept = valid.sum().astype(jnp.float32)
    reward = jnp.sum(jnp.where(valid, rows.rewards.reshape(valid.shape), 0.0)) / jnp.maximum(kept, 1.0)
    return {"rollout_rows": kept, "rollout_reward_mean": reward}


def _periods(algo: algos.Algorithm, carry: Carry, data, anchors, key: jax.Array, steps: int, batch_size: int):
    """``steps / every`` periods of (rollout ► push ► ``every`` updates on mixed batches)."""
    collect = algo.collect
    assert collect is not None and carry.buffer is not None  # a model-based run
    every = collect.every
    update_keys = jax.random.split(key, steps)
    update_keys = update_keys.reshape((steps // every, every) + update_keys.shape[1:])  # typed or raw keys
    collect_keys = jax.random.split(jax.random.fold_in(key, 1), steps // every)

    def period(c: Carry, xs):
        k_collect, ks = xs
        rows, valid = collect.rollout(c.agent, data, k_collect)
        buffer = c.buffer
        assert buffer is not None
        if c.rollouts is not None:
            assert collect.policy is not None  # a record is kept only for algorithms that can replay
            count = valid.sum(dtype=jnp.int32)
            c = c.replace(rollouts=record_rollout(c.rollouts, collect.policy(c.agent), k_collect, buffer, count))
        c = c.replace(buffer=ring_push(buffer, rows, valid))
        agent, m = _updates(
            algo, lambda st, k: mixed_rows(algo, c.replace(agent=st), data, anchors, k, batch_size), c.agent, ks
        )
        return c.replace(agent=agent), {**m, **rollout_metrics(rows, valid)}

    carry, m = jax.lax.scan(period, carry, (collect_keys, update_keys))
    metrics = jax.tree.map(lambda x: x.mean(0), m)  # equal-sized periods: the mean over all updates
    assert carry.buffer is not None
    return carry, {**metrics, "model_rows": carry.buffer.size.astype(jnp.float32)}


def _one_seed(algo: algos.Algorithm, carry: Carry, data, anchors, key, steps: int, batch_size: int):
    if algo.collect is not None:
        return _periods(algo, carry, data, anchors, key, steps, batch_size)
    batch_fn = lambda st, k: dataset_rows(algo, st, data, anchors, k, batch_size)  # noqa: E731
    agent, metrics = _updates(algo, batch_fn, carry.agent, jax.random.split(key, steps))
    return carry.replace(agent=agent), metrics


@functools.lru_cache(maxsize=16)
def make_epoch_fn(algo: algos.Algorithm, steps: int, batch_size: int, with_anchors: bool, lanes: bool = False):
    """``epoch(carry[S], data, anchors[S] | None, keys[S]) -> (carry, mean metrics[S])``, jitted; the
    dataset is shared by the seeds (never copied per seed) and the carry is donated.

    ``lanes``: cells as lanes (``train.lanes``), ``epoch(carry[L], data, anchors[slots] | None, keys[L],
    index[L])``: each lane draws from its task's rows of the concatenated data, reads its slot's anchors
    and trains with its own values of the traced hyperparameters (``lanes.LaneIndex``)."""
    if algo.collect is not None and steps % algo.collect.every:
        raise ValueError(
            f"steps_per_epoch={steps} must be a multiple of the algorithm's rollout period "
            f"({algo.collect.every} updates)"
        )
    if not lanes:

        def one_seed(carry: Carry, data: data_lib.Batch, anchors, key):  # (its name shows in compile logs)
            return _one_seed(algo, carry, data, anchors, key, steps, batch_size)

        return jax.jit(jax.vmap(one_seed, in_axes=(0, None, 0 if with_anchors else None, 0)), donate_argnums=0)

    def one_lane(carry: Carry, data: data_lib.Batch, anchors, key, index):
        rows = data_lib.LaneRows(data, index.start, index.size)
        anc = None if anchors is None else LaneAnchors(anchors, index.slot)
        return _one_seed(with_values(algo, index.values), carry, rows, anc, key, steps, batch_size)

    return jax.jit(jax.vmap(one_lane, in_axes=(0, None, None, 0, 0)), donate_argnums=0)
