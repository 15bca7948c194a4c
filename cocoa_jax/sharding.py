"""Spreading the leading seed axis over all local devices (one code path for 1 or N devices).

Seeds are independent, so placing seed-axis arrays with ``NamedSharding(mesh, P("seed"))`` and the
shared dataset replicated is all it takes: ``jit`` partitions the vmapped program along that axis and
each device runs its seeds with no communication. With one device (or one seed) every placement is the
identity. Multi-host runs (``jax.distributed.initialize``) are described in BUILD.md.
"""

from __future__ import annotations

import dataclasses
import logging
import math
from typing import Any

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

log = logging.getLogger(__name__)


@dataclasses.dataclass(frozen=True)
class SeedSharding:
    """Placement of seed-axis arrays (``seeds``) and shared arrays (``replicated``) on a 1-D mesh."""

    mesh: Mesh | None

    @property
    def num_devices(self) -> int:
        return 1 if self.mesh is None else self.mesh.devices.size

    def seeds(self, tree: Any) -> Any:
        """Put every leaf's leading (seed) axis across the mesh; without one, commit it to the default
        device. Arrays restored from a checkpoint come back committed, and a compiled program's inputs'
        placement is part of it: a resumed run must hand the epoch the placement a fresh run does, or it
        compiles again (and misses the persistent compilation cache)."""
        if self.mesh is None:
            return jax.device_put(tree, jax.devices()[0])
        return jax.device_put(tree, NamedSharding(self.mesh, PartitionSpec("seed")))

    def replicated(self, tree: Any) -> Any:
        if self.mesh is None:
            return tree
        return jax.device_put(tree, NamedSharding(self.mesh, PartitionSpec()))


def seed_sharding(num_seeds: int, devices: list | None = None, enabled: bool = True) -> SeedSharding:
    """A mesh over as many devices as divide ``num_seeds`` evenly (all of them when they do)."""
    devices = list(jax.devices() if devices is None else devices)
    if not enabled or len(devices) == 1 or num_seeds == 1:
        return SeedSharding(None)
    n = math.gcd(num_seeds, len(devices))
    if n < len(devices):
        log.warning("%d seeds do not divide over %d devices; using %d of them", num_seeds, len(devices), n)
    if n == 1:
        return SeedSharding(None)
    return SeedSharding(Mesh(np.asarray(devices[:n]), ("seed",)))
