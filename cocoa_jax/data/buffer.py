"""A device-resident dataset pytree and jit-compatible uniform sampling.

One copy of the dataset lives on the device and is shared by every vmapped seed: sampling takes one
key per seed (``sample_per_seed``), so S seeds draw S independent batches from the same arrays
without S copies of them. Sampling is uniform with replacement, as OfflineRL-Kit's ``ReplayBuffer``.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from cocoa_jax.data.qlearning import Transitions


class Batch(struct.PyTreeNode):
    """A batch of transitions (also the type of the whole dataset; leading axis = rows)."""

    observations: jax.Array
    actions: jax.Array
    rewards: jax.Array
    next_observations: jax.Array
    terminals: jax.Array  # float32, 1.0 where the env terminated

    @property
    def size(self) -> int:
        return self.observations.shape[-2]


def to_device(t: Transitions, dtype=jnp.float32) -> Batch:
    """Move host transitions onto the default device as one pytree."""
    return Batch(
        observations=jnp.asarray(t.observations, dtype),
        actions=jnp.asarray(t.actions, dtype),
        rewards=jnp.asarray(t.rewards, dtype),
        next_observations=jnp.asarray(t.next_observations, dtype),
        terminals=jnp.asarray(t.terminals, dtype),
    )


def uniform_rows(key: jax.Array, num_rows: int | jax.Array, batch_size: int) -> jax.Array:
    """``batch_size`` row indices uniform in ``[0, num_rows)``, with replacement: the one sampler of datasets
    and ring buffers. ``num_rows`` may be traced (a buffer's fill level); ``batch_size`` is static.
    Default integer dtype (int32; int64 under x64), so the draws stay bitwise those of earlier runs."""
    return jax.random.randint(key, (batch_size,), 0, num_rows)


class LaneRows(struct.PyTreeNode):
    """Rows ``[start, start + size)`` of a dataset that several lanes share: the datasets of several cells
    concatenated once on the device (``cocoa_jax.train.lanes``), each lane drawing from its own cell's rows.
    Under ``vmap`` the data is shared (in_axes None) and ``start``/``size`` are per lane."""

    data: Batch
    start: jax.Array  # int32 []
    size: jax.Array  # int32 []


def row_indices(rows: Batch | LaneRows, key: jax.Array, n: int) -> jax.Array:
    """``n`` uniform row indices of ``rows``, local to it (``[0, size)``): what anchors and rows are taken by."""
    if isinstance(rows, LaneRows):
        return uniform_rows(key, rows.size, n)
    return uniform_rows(key, rows.observations.shape[0], n)


def take_rows(rows: Batch | LaneRows, idx: jax.Array) -> Batch:
    """The rows at local indices ``idx`` (from :func:`row_indices`)."""
    if isinstance(rows, LaneRows):
        return jax.tree.map(lambda x: x[rows.start + idx], rows.data)
    return jax.tree.map(lambda x: x[idx], rows)


def sample(data: Batch, key: jax.Array, batch_size: int) -> Batch:
    """``batch_size`` rows drawn uniformly with replacement (jit-able; batch_size is static)."""
    idx = uniform_rows(key, data.observations.shape[0], batch_size)
    return jax.tree.map(lambda x: jnp.take(x, idx, axis=0), data)


def sample_per_seed(data: Batch, keys: jax.Array, batch_size: int) -> Batch:
    """One batch per key from the shared dataset: leaves get a leading seed axis [S, B, ...]."""
    return jax.vmap(sample, in_axes=(None, 0, None))(data, keys, batch_size)
