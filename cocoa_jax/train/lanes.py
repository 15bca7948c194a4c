"""Cells as lanes: several cells (a task and algorithm overrides) × seeds trained side by side in one program.

Small updates are launch-bound on a GPU, so the cells of one study that share an algorithm, a variant
and an env train as lanes of one vmapped program (``TrainConfig.cells``). Lane ``c·S + s`` is seed ``s``
of cell ``c``:

* **data**: the distinct tasks' transitions are concatenated once on the device; a lane draws its rows
  from its task's range (``data.LaneRows``), so nothing is padded or copied per lane;
* **frozen models and anchors**: one slot per (task, seed), ``t·S + s``; a lane carries its slot's models
  and reads its anchors from ``[slots, N_max]`` arrays (padded to the longest task; rows past a task's
  end are never drawn);
* **hyperparameters**: the algorithm's ``LANE_FIELDS`` that differ between cells are traced per lane
  (:func:`with_values`); every other setting is static and must agree (shapes: e.g. h_r or the anchor
  horizon, put such cells in separate groups, :func:`group_key`);
* **keys**: a lane uses its seed's keys, so it trains, and is evaluated, as that seed of its cell run
  alone (``tests/test_lanes.py`` checks it on the CPU).
"""

from __future__ import annotations

import copy
import dataclasses
import json
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from cocoa_jax import algos
from cocoa_jax import data as data_lib
from cocoa_jax.cocoa.anchors import DatasetAnchors
from cocoa_jax.run_io import jsonable
from cocoa_jax.train.config import TrainConfig


class LaneIndex(struct.PyTreeNode):
    """What sets the lanes apart inside the program, each leaf ``[L]``."""

    start: jax.Array  # int32: the lane's task's first row in the concatenated data
    size: jax.Array  # int32: its row count
    slot: jax.Array  # int32: its (task, seed) slot of frozen models and anchors
    values: dict[str, jax.Array]  # traced hyperparameters, float32


class LaneAnchors(struct.PyTreeNode):
    """A lane's view of the slots' anchors ``[slots, N_max, obs]``: ``take`` as ``DatasetAnchors.take``."""

    anchors: DatasetAnchors
    slot: jax.Array

    def take(self, idx: jax.Array) -> tuple[jax.Array, jax.Array]:
        return self.anchors.obs[self.slot, idx], self.anchors.next_obs[self.slot, idx]


def _field_value(config: algos.AlgoConfig, name: str) -> float:
    """A lane field's number; a None field resolves through the config's ``<name>_value`` (IQL's expectile)."""
    v = getattr(config, name)
    return float(getattr(config, f"{name}_value") if v is None else v)


def _differing(a: algos.AlgoConfig, b: algos.AlgoConfig) -> list[str]:
    return [f.name for f in dataclasses.fields(a) if getattr(a, f.name) != getattr(b, f.name)]


@dataclasses.dataclass(frozen=True)
class LaneLayout:
    """Which lane is which: cells, their tasks, the traced fields and each cell's values of them."""

    num_seeds: int
    tasks: tuple[str, ...]  # the distinct tasks, in order of first appearance
    cell_task: tuple[int, ...]  # per cell: its index in ``tasks``
    fields: tuple[str, ...]  # traced per lane: the lane fields whose values differ between cells
    values: tuple[tuple[float, ...], ...]  # per cell, per field

    @classmethod
    def of(cls, cfg: TrainConfig) -> LaneLayout:
        """The layout of ``cfg``'s cells; ValueError if two cells differ in a setting that is not a lane field."""
        cells = cfg.cell_list()
        configs = [cfg.cell_config(i).algo_config() for i in range(len(cells))]
        allowed = set(algos.lane_fields(cfg.algo))
        differing: set[str] = set()
        for i, c in enumerate(configs[1:], 1):
            diff = _differing(configs[0], c)
            bad = sorted(set(diff) - allowed)
            if bad:
                raise ValueError(
                    f"TrainConfig.cells[{i}] ({cells[i].task}, {cells[i].algo_overrides}) differs from cells[0] in "
                    f"{bad}, which one program cannot trace per lane (lane fields of {cfg.algo}: {sorted(allowed)}); "
                    f"train such cells in separate programs"
                )
            differing |= set(diff)
        fields = tuple(f for f in algos.lane_fields(cfg.algo) if f in differing)
        tasks = tuple(dict.fromkeys(c.task for c in cells))
        return cls(
            num_seeds=cfg.num_seeds,
            tasks=tasks,
            cell_task=tuple(tasks.index(c.task) for c in cells),
            fields=fields,
            values=tuple(tuple(_field_value(c, f) for f in fields) for c in configs),
        )

    @property
    def num_cells(self) -> int:
        return len(self.cell_task)

    def lane_cell(self) -> np.ndarray:
        return np.repeat(np.arange(self.num_cells), self.num_seeds)

    def lane_seed(self) -> np.ndarray:
        """Each lane's seed position (0..S-1) within its cell."""
        return np.tile(np.arange(self.num_seeds), self.num_cells)

    def lane_slot(self) -> np.ndarray:
        return np.asarray(self.cell_task)[self.lane_cell()] * self.num_seeds + self.lane_seed()

    def index(self, starts: np.ndarray, sizes: np.ndarray) -> LaneIndex:
        """The per-lane leaves, from each task's first row and row count in the concatenated data."""
        task = np.asarray(self.cell_task)[self.lane_cell()]
        vals = np.asarray(self.values, np.float32).reshape(self.num_cells, len(self.fields))[self.lane_cell()]
        return LaneIndex(
            start=jnp.asarray(np.asarray(starts)[task], jnp.int32),
            size=jnp.asarray(np.asarray(sizes)[task], jnp.int32),
            slot=jnp.asarray(self.lane_slot(), jnp.int32),
            values={f: jnp.asarray(vals[:, j]) for j, f in enumerate(self.fields)},
        )


def group_key(cfg: TrainConfig) -> tuple:
    """Cells with equal keys can share one program: the same run settings but for the task and the
    algorithm overrides (e.g. the variant and its anchor mode), the same env, and the same algorithm
    config once the lane fields are set aside."""
    config = cfg.algo_config()
    fields = set(algos.lane_fields(cfg.algo))
    static = tuple((f.name, getattr(config, f.name)) for f in dataclasses.fields(config) if f.name not in fields)
    run = {k: v for k, v in cfg.record().items() if k not in ("task", "algo_overrides")}
    return (json.dumps(run, sort_keys=True), data_lib.parse_task(cfg.task).env.name, static)


def with_values(algo: algos.Algorithm, values: dict[str, Any]) -> algos.Algorithm:
    """``algo`` with some config fields set to (traced) per-lane values; the other fields stay static.

    The config is copied without ``__post_init__``: the values were checked as numbers when each cell's
    own config was built (:meth:`LaneLayout.of`), and a traced one cannot be compared in Python."""
    if not values:
        return algo
    config = copy.copy(algo.config)
    for name, v in values.items():
        object.__setattr__(config, name, v)
    return algos.make_algorithm(algo.name, algo.obs_dim, algo.act_dim, config=config, anchor_fn=algo.anchor_fn)


def concat_rows(parts: list[data_lib.Transitions]) -> tuple[data_lib.Transitions, np.ndarray, np.ndarray]:
    """The tasks' transitions as one, and each task's first row and row count."""
    sizes = np.asarray([len(t) for t in parts])
    starts = np.concatenate([[0], np.cumsum(sizes)[:-1]])
    if len(parts) == 1:
        return parts[0], starts, sizes
    arrays = {
        f.name: np.concatenate([getattr(t, f.name) for t in parts])
        for f in dataclasses.fields(parts[0])
        if isinstance(getattr(parts[0], f.name), np.ndarray)
    }
    return dataclasses.replace(parts[0], **arrays), starts, sizes


def slot_anchors(per_task: list[DatasetAnchors]) -> DatasetAnchors:
    """Each task's ``[S, N_t, obs]`` anchors as one ``[T·S, N_max, obs]`` (zero rows past a task's end)."""
    n_max = max(a.obs.shape[1] for a in per_task)
    pad = lambda x: jnp.pad(x, ((0, 0), (0, n_max - x.shape[1]), (0, 0)))  # noqa: E731
    return DatasetAnchors(
        obs=jnp.concatenate([pad(a.obs) for a in per_task]),
        next_obs=jnp.concatenate([pad(a.next_obs) for a in per_task]),
    )


def tile_lanes(x, num_cells: int):
    """A per-seed pytree ``[S, ...]`` as per-lane ``[C·S, ...]``: every cell's lanes take the same seeds."""
    if num_cells == 1:
        return x
    return jax.tree.map(lambda v: jnp.concatenate([v] * num_cells), x)


def cell_summaries(summary: dict[str, Any], layout: LaneLayout, cfg: TrainConfig) -> list[dict[str, Any]]:
    """The run's summary split by cell: each cell's lanes' per-seed scores, as if it had been run alone."""
    s = layout.num_seeds
    out = []
    for c, cell in enumerate(cfg.cell_list()):
        lanes = slice(c * s, (c + 1) * s)
        last = np.asarray(summary["last_k_score_per_seed"][lanes])
        best = np.asarray(summary["best_score_per_seed"][lanes])
        out.append(
            {
                "task": cell.task,
                "algo_overrides": jsonable(cell.algo_overrides),
                "lanes": [c * s, (c + 1) * s],
                "last_k_score_per_seed": last.tolist(),
                "last_k_score_mean": float(last.mean()),
                "last_k_score_std": float(last.std()),
                "last_k_score_per_epoch": [row[lanes] for row in summary["last_k_score_per_epoch"]],
                "best_score_per_seed": best.tolist(),
                "best_score_mean": float(best.mean()),
                "best_score_std": float(best.std()),
            }
        )
    return out
