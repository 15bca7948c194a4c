"""The model buffer in a checkpoint: its rows, or the record of the rollouts that wrote them.

MOPO's and MOBILE's per-seed ring holds ``rollout_batch_size · rollout_length · retain_epochs`` rows
(hopper alone at h = 5: 1.25M rows, 135 MB a seed; +COCOA at h = 10 with anchors: 2.5M rows, 490 MB),
too much to move a long run between machines. Yet a rollout's rows follow from the actor it rolled out
with, its key, and the frozen models and data; and where they went, from the ring's pointer before it.
So with ``TrainConfig.model_buffer_checkpoint="replay"`` the carry keeps a small ring of the last K rollouts'
(actor, key, pointer, size, rows kept), and a checkpoint holds that record instead of the rows. On
resume the rollouts are run again, in order, into an empty ring, from the oldest one needed: the newest
rollouts whose kept rows add up to the capacity (then every slot is rewritten, and holds what its last
write left), or every rollout since the start. If K rollouts are not enough, that checkpoint holds the
rows (and says so in the log).

A replay is another compiled program than the epoch that ran the rollouts; on a backend where the two
round differently the regenerated rows differ in the last bits. A fingerprint of the rows saved with
the checkpoint tells: the run then goes on from the regenerated rows, with a warning, and its summary
lists the epochs resumed inexactly.
"""

from __future__ import annotations

import functools
import logging
import math
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from cocoa_jax import algos
from cocoa_jax.data.ring import RingBuffer, ring_init, ring_push

log = logging.getLogger(__name__)


def replay_capacity(collect: algos.ModelRollouts, rows_per_rollout: int, requested: int | None) -> int:
    """K, the rollouts the record keeps: ``requested``, or twice the rollouts that fill the ring, plus one
    (room for rollouts that keep half their rows, terminated rows being dropped)."""
    if requested is not None:
        return requested
    return 2 * math.ceil(collect.capacity / rows_per_rollout) + 1


def init_record(policy_template: Any, key_template: jax.Array, capacity: int) -> RingBuffer:
    """An empty record of ``capacity`` rollouts for one seed."""
    row = {
        "policy": policy_template,
        "key": _key_data(key_template),
        "ptr": jnp.zeros((), jnp.int32),
        "size": jnp.zeros((), jnp.int32),
        "count": jnp.zeros((), jnp.int32),
    }
    return ring_init(jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype), row), capacity)


def record_rollout(record: RingBuffer, policy: Any, key: jax.Array, buffer: RingBuffer, count: jax.Array) -> RingBuffer:
    """``record`` with one more rollout: its policy and key, and the model ring's pointer and size before
    it pushed ``count`` rows."""
    row = {"policy": policy, "key": _key_data(key), "ptr": buffer.ptr, "size": buffer.size, "count": count}
    return ring_push(record, jax.tree.map(lambda x: jnp.asarray(x)[None], row))


def _key_data(key: jax.Array) -> jax.Array:
    return jax.random.key_data(key) if jnp.issubdtype(key.dtype, jax.dtypes.prng_key) else key


def _chronological(record: RingBuffer) -> jax.Array:
    """Slots of the record, oldest first (filled slots are [0, size); a full ring's oldest is at ptr)."""
    k = record.capacity
    return jnp.where(record.size == k, (record.ptr + jnp.arange(k)) % k, jnp.arange(k))


def replay_starts(record: RingBuffer, capacity: int) -> np.ndarray | None:
    """``[S]`` the position (oldest first) of each seed's first rollout to replay, or None where the record
    cannot rebuild a seed's ring (then the checkpoint keeps the rows)."""
    order = np.asarray(jax.vmap(_chronological)(record))
    logged = np.asarray(record.size)
    counts = np.take_along_axis(np.asarray(record.data["count"]), order, axis=1)
    sizes = np.take_along_axis(np.asarray(record.data["size"]), order, axis=1)
    starts = []
    for n, c, s in zip(logged, counts, sizes):
        suffix = np.cumsum(c[:n][::-1])[::-1]  # rows written from rollout j to the newest
        covering = np.nonzero(suffix >= capacity)[0]
        if covering.size:
            starts.append(int(covering[-1]))  # the newest start that rewrites every slot
        elif n and s[0] == 0:
            starts.append(0)  # the ring was empty before the oldest rollout logged: all since the start
        elif n == 0:
            starts.append(0)  # no rollout yet: an empty ring
        else:
            return None
    return np.asarray(starts, np.int32)


@functools.lru_cache(maxsize=8)
def make_regenerate(algo: algos.Algorithm):
    """``regenerate(agent[S], record[S], starts[S], data, empty[S], lo, hi) -> model ring[S]``: the rollouts
    of the record from ``starts`` on, run again in order into the empty ring (one compiled, vmapped call).
    It runs the chronological positions [lo, hi) only (static: the earliest start and the longest record
    over the seeds); a seed's positions outside its own [start, size) are masked, pushes that write nothing."""
    collect = algo.collect
    assert collect is not None and collect.with_policy is not None  # a replayable model-based algorithm
    rollout, with_policy = collect.rollout, collect.with_policy

    def one_seed(agent, record: RingBuffer, start, data, empty: RingBuffer, lo: int, hi: int):
        recs = jax.tree.map(lambda x: x[_chronological(record)], record.data)
        ring = empty.replace(ptr=recs["ptr"][start], size=recs["size"][start])

        def body(ring, xs):
            i, rec = xs
            key = jax.random.wrap_key_data(rec["key"])  # stored as key data (_key_data)
            rows, valid = rollout(with_policy(agent, rec["policy"]), data, key)
            return ring_push(ring, rows, valid & (i >= start) & (i < record.size)), None

        needed = jax.tree.map(lambda x: x[lo:hi], recs)
        ring, _ = jax.lax.scan(body, ring, (jnp.arange(lo, hi), needed))
        return ring

    def regenerate_seeds(agent, record, starts, data, empty, lo: int, hi: int):
        seed = functools.partial(one_seed, lo=lo, hi=hi)
        return jax.vmap(seed, in_axes=(0, 0, 0, None, 0))(agent, record, starts, data, empty)

    return jax.jit(regenerate_seeds, static_argnames=("lo", "hi"))


def _slots(rings: RingBuffer) -> int:
    """Slots per seed of a ring with a leading seed axis."""
    return jax.tree.leaves(rings.data)[0].shape[1]


def save_format(record: RingBuffer | None, buffer: RingBuffer | None) -> dict:
    """The checkpoint meta's ``model_buffer``: the format this checkpoint can use (with the record, "replay"
    unless it is too short to rebuild every seed's ring) and, for "replay", the rows' fingerprint."""
    if buffer is None:
        return {}
    if record is None:
        return {"format": "rows"}
    if replay_starts(record, _slots(buffer)) is None:
        log.warning(
            "model buffer: the last %d rollouts do not rewrite every slot of the ring (%d rows); this "
            "checkpoint holds its rows (a larger TrainConfig.replay_rollouts avoids it)",
            _slots(record),
            _slots(buffer),
        )
        return {"format": "rows"}
    return {"format": "replay", "fingerprint": np.asarray(fingerprint(buffer)).tolist()}


def regenerate(algo: algos.Algorithm, agent, record: RingBuffer, data, empty: RingBuffer, meta: dict):
    """``(ring[S], exact)``: the model buffer rebuilt from the record, and whether its fingerprint is the
    saved one (see the module docstring)."""
    starts = replay_starts(record, _slots(empty))
    if starts is None:
        raise ValueError("model buffer: the checkpoint's rollout record cannot rebuild the ring it claims to")
    lo, hi = int(starts.min()), int(np.asarray(record.size).max())
    ring = make_regenerate(algo)(agent, record, jnp.asarray(starts), data, empty, lo=lo, hi=hi)
    exact = np.array_equal(np.asarray(fingerprint(ring)), np.asarray(meta["fingerprint"], np.float32), equal_nan=True)
    if not exact:
        log.warning(
            "model buffer: the rows regenerated from the rollout record differ from the saved ones (this "
            "backend rounds the replay differently); the run goes on from them, no longer bitwise an "
            "uninterrupted run"
        )
    return ring, exact


@jax.jit
def fingerprint(buffer: RingBuffer) -> jax.Array:
    """``[S, 2·leaves + 2]``: per seed, every leaf's sum and slot-weighted sum, then pointer and size."""

    def one_seed(buf: RingBuffer):
        w = (jnp.arange(buf.capacity) % 97 + 1).astype(jnp.float32)
        sums = []
        for leaf in jax.tree.leaves(buf.data):
            x = leaf.astype(jnp.float32).reshape(buf.capacity, -1).sum(-1)
            sums += [x.sum(), (x * w).sum()]
        return jnp.stack(sums + [buf.ptr.astype(jnp.float32), buf.size.astype(jnp.float32)])

    return jax.vmap(one_seed)(buffer)
