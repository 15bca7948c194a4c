"""PRNG key arrays: one key, or one key per seed / policy.

Several functions take either one key or a batch of keys (``[S]`` per seed, ``[*lead]`` per policy),
typed (``jax.random.key``) or raw ``uint32`` (``jax.random.PRNGKey``); raw keys carry a trailing
key-data axis that is not part of the batch.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def key_batch_shape(key: jax.Array) -> tuple[int, ...]:
    """The batch shape of a key array: ``()`` for one key, ``(S,)`` for S keys, typed or raw."""
    return tuple(key.shape) if jnp.issubdtype(key.dtype, jax.dtypes.prng_key) else tuple(key.shape[:-1])
