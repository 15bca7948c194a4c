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


def seed_keys(key: jax.Array, num_seeds: int, caller: str) -> jax.Array:
    """``[num_seeds]`` keys: split from one key, or ``key`` itself when it is already one key per seed
    (so a seed's result need not depend on ``num_seeds``); any other batch is a ValueError naming ``caller``."""
    batch = key_batch_shape(key)
    if batch == ():
        return jax.random.split(key, num_seeds)
    if len(batch) == 1:
        if batch[0] != num_seeds:
            raise ValueError(f"{caller}: {batch[0]} seed keys for num_seeds={num_seeds}")
        return key
    raise ValueError(f"{caller}: key must be one PRNG key or [num_seeds] keys, got keys of shape {batch}")
