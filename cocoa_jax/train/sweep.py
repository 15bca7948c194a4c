"""A study of many cells (algorithm × variant × task), one after another in one process, restartable.

Each cell trains in its own run directory, ``<workdir>/runs/<cell>``, with :func:`cocoa_jax.train.train`,
so a killed cell resumes from its checkpoint. A finished cell is written once to
``<workdir>/results/<cell>/``: the trainer's ``summary.json`` plus what a table needs to cite it (the
cell, the full config, commit, card) and its ``metrics.jsonl`` (the learning curve). A restarted sweep skips
the cells whose result exists. Cells of one task whose models would be the same (same data convention and
reward scaling, seed and pipeline config) fit them once: later cells reuse the first fit
(``TrainConfig.cocoa_models_from``).

With ``lanes=True``, cells that one program can hold (same algorithm, variant, env and static settings;
they may differ in task and in the algorithm's lane fields, ``cocoa_jax.train.lanes``) train side by side
as one lane group in ``<workdir>/runs/<group>``; each cell's result is cut from the group's, and equals
what the cell would give alone. A grid of hyperparameters (``cells(..., grid=...)``) makes one cell per
value combination.
"""

from __future__ import annotations

import dataclasses
import hashlib
import itertools
import json
import logging
import pathlib
import shutil
import subprocess
import time
from collections.abc import Callable, Iterable
from typing import Any

from cocoa_jax import algos
from cocoa_jax import data as data_lib
from cocoa_jax.run_io import atomic_write_json, jsonable
from cocoa_jax.train import lanes
from cocoa_jax.train.config import LaneCell, TrainConfig

log = logging.getLogger(__name__)

D4RL12 = tuple(
    f"{env}-{kind}-v2"
    for kind in ("random", "medium", "medium-replay", "medium-expert")
    for env in ("halfcheetah", "hopper", "walker2d")
)
# "cocoa_heuristic": +COCOA without anchor seeking (heuristic anchors), the paper's ablation (Table 2)
VARIANTS = ("alone", "cocoa", "cocoa_heuristic")
# Order of work: the datasets most results are compared on first, the cheap algorithms before the
# expensive, CQL+COCOA (the slowest update) last.
_KIND_ORDER = ("medium", "medium-expert", "medium-replay", "random", "expert")
_ALGO_ORDER = ("iql", "mopo", "mobile", "bc", "cql")


@dataclasses.dataclass(frozen=True)
class Cell:
    algo: str
    variant: str  # "alone" | "cocoa"
    task: str
    overrides: tuple[
        tuple[str, Any], ...
    ] = ()  # algorithm config fields of a grid point, e.g. (("penalty_coef", 0.5),)

    def __post_init__(self):
        if self.algo not in algos.ALGORITHMS:
            raise ValueError(f"sweep cell algo={self.algo!r}: expected one of {sorted(algos.ALGORITHMS)}")
        if self.variant not in VARIANTS:
            raise ValueError(f"sweep cell variant={self.variant!r}: expected one of {VARIANTS}")

    @property
    def name(self) -> str:
        return f"{self.algo}-{self.variant}-{self.task}" + "".join(f"-{k}={v}" for k, v in self.overrides)


def cells(
    algo_names: Iterable[str],
    variants: Iterable[str],
    tasks: Iterable[str],
    grid: dict[str, list] | None = None,
) -> list[Cell]:
    """Every (algorithm, variant, task[, grid point]), in the order of work (see the module docstring).
    ``grid``: algorithm config fields and their values; one cell per combination."""
    points = [tuple(zip(grid, vals, strict=True)) for vals in itertools.product(*grid.values())] if grid else [()]
    out = [Cell(a, v, t, p) for a in algo_names for v in variants for t in tasks for p in points]

    def order(c: Cell):
        kind = data_lib.parse_task(c.task).kind
        slowest = c.algo == "cql" and c.variant != "alone"
        return (
            slowest,
            _KIND_ORDER.index(kind) if kind in _KIND_ORDER else len(_KIND_ORDER),
            _ALGO_ORDER.index(c.algo) if c.algo in _ALGO_ORDER else len(_ALGO_ORDER),
            c.variant != "alone",
            c.task,
        )

    return sorted(dict.fromkeys(out), key=order)


def cell_config(base: dict[str, Any], cell: Cell) -> TrainConfig:
    """The run of one cell: the shared TrainConfig fields ``base`` with the cell's algorithm, variant and
    task. Fields ``base`` leaves out (or sets to None) take the algorithm's defaults, e.g. its epochs."""
    clash = {"algo", "cocoa", "task", "cells", "anchor_mode"} & set(base)
    if clash:
        raise ValueError(f"sweep base config sets {sorted(clash)}: those come from each cell")
    overrides = tuple(base.get("algo_overrides", ())) + cell.overrides
    fields = {**base, "algo_overrides": overrides}
    anchor_mode = "heuristic" if cell.variant == "cocoa_heuristic" else "rollout"
    return TrainConfig(**fields, algo=cell.algo, cocoa=cell.variant != "alone", anchor_mode=anchor_mode, task=cell.task)


def lane_groups(base: dict[str, Any], todo: list[Cell]) -> list[list[Cell]]:
    """``todo`` packed into groups one program can train as lanes (``lanes.group_key``), in the order of
    their first cell."""
    groups: dict[tuple, list[Cell]] = {}
    for cell in todo:
        groups.setdefault(lanes.group_key(cell_config(base, cell)), []).append(cell)
    return list(groups.values())


def group_config(base: dict[str, Any], group: list[Cell]) -> TrainConfig:
    """One program for the cells of ``group``: the first cell's config with every cell as lanes."""
    first = cell_config(base, group[0])
    if len(group) == 1:
        return first
    lane_cells = tuple(LaneCell(c.task, cell_config(base, c).algo_overrides) for c in group)
    return dataclasses.replace(first, cells=lane_cells)


def group_name(group: list[Cell]) -> str:
    """A lane group's run directory: its algorithm, variant, env and a digest of its cells' names."""
    if len(group) == 1:
        return group[0].name
    first = group[0]
    digest = hashlib.sha256("\n".join(c.name for c in group).encode()).hexdigest()[:8]
    env = data_lib.parse_task(first.task).env.name
    return f"{first.algo}-{first.variant}-{env}-{len(group)}lanes-{digest}"


def _models_key(cfg: TrainConfig) -> tuple:
    """Runs with equal keys fit the same models: the same data as stored (convention, reward scaling,
    state normalisation), seeds and pipeline config."""
    d = algos.run_defaults(cfg.algo)
    return (cfg.task, cfg.dataset, d.convention, d.reward_scaling, cfg.normalize_states, cfg.seed, cfg.first_seed)


def _needs_models(cfg: TrainConfig) -> bool:
    """+COCOA (not its heuristic-anchor ablation, which fits nothing) or a model-based algorithm."""
    return (cfg.cocoa and not cfg.heuristic_anchors) or algos.run_defaults(cfg.algo).needs_dynamics


def _fitted(run_dir: pathlib.Path) -> bool:
    return (run_dir / "checkpoints" / "cocoa_models").exists()


def provenance() -> dict[str, Any]:
    """The code and card a result comes from, read when the sweep starts (the commit checked out later need
    not be the one that ran); ``+dirty`` marks tracked files changed since that commit."""
    import jax

    here = pathlib.Path(__file__).resolve().parent

    def git(*args: str) -> str | None:
        try:
            return subprocess.run(["git", *args], capture_output=True, text=True, check=True, cwd=here).stdout.strip()
        except (OSError, subprocess.CalledProcessError):
            return None

    commit = git("rev-parse", "--short", "HEAD")
    if commit is not None and git("status", "--porcelain", "--untracked-files=no"):
        commit += "+dirty"
    dev = jax.devices()[0]
    card = "CPU" if dev.platform == "cpu" else dev.device_kind  # e.g. "NVIDIA H100 80GB HBM3"
    return {"commit": commit, "card": card, "jax": jax.__version__}


@dataclasses.dataclass(frozen=True)
class SweepOutcome:
    done: list[str]  # cells finished by this call
    skipped: list[str]  # cells whose result was there already
    stopped: str | None  # the cell the time budget interrupted (it resumes on the next call)
    left: list[str]  # cells without a result


class _Models:
    """Run directories whose fitted models later cells may reuse, by models key: +COCOA cells need a
    +COCOA run's (forward and reverse ensembles, seeker); MOPO/MOBILE alone need a forward ensemble only."""

    def __init__(self):
        self.full: dict[tuple, pathlib.Path] = {}
        self.forward: dict[tuple, pathlib.Path] = {}

    def add(self, cfg: TrainConfig, run_dir: pathlib.Path) -> None:
        if _needs_models(cfg) and _fitted(run_dir):
            key = _models_key(cfg)
            self.forward.setdefault(key, run_dir)
            if cfg.cocoa:
                self.full.setdefault(key, run_dir)

    def source_for(self, cfg: TrainConfig, run_dir: pathlib.Path) -> str | None:
        """Where ``cfg``'s run takes its models from: the value its run directory was started with, else a
        finished fit of the same key, else None (it fits them itself)."""
        config = run_dir / "config.json"
        if config.exists():  # a started run resumes with the config it began with
            return json.loads(config.read_text()).get("train", {}).get("cocoa_models_from")
        if not _needs_models(cfg):
            return None
        src = (self.full if cfg.cocoa else self.forward).get(_models_key(cfg))
        return None if src is None else str(src)


def _write_result(
    dest: pathlib.Path, run_dir: pathlib.Path, cell: Cell, cfg: TrainConfig, summary: dict, made_by: dict
) -> None:
    """The cell's result: the curve first, then the summary, whose presence marks the cell done. A lane
    group's cell gets its own lanes of the group's curve (``summary["lane_group"]["lanes"]``)."""
    dest.mkdir(parents=True, exist_ok=True)
    metrics = run_dir / "metrics.jsonl"
    if metrics.exists():
        tmp = dest / ".metrics.jsonl.tmp"
        group = summary.get("lane_group")
        if group is None:
            shutil.copyfile(metrics, tmp)
        else:
            lo, hi = group["lanes"]
            rows = [_lanes_of_row(json.loads(line), lo, hi) for line in metrics.read_text().splitlines()]
            tmp.write_text("".join(json.dumps(r) + "\n" for r in rows))
        tmp.replace(dest / "metrics.jsonl")
    record = {k: v for k, v in summary.items() if k != "workdir"}  # no machine path in a result
    cell_record = {k: jsonable(v) for k, v in dataclasses.asdict(cell).items() if k != "overrides" or v}
    record.update(cell=cell_record, variant=cell.variant, config=cfg.record(), run=f"runs/{run_dir.name}")
    record.update(made_by)
    atomic_write_json(dest / "summary.json", record)


def _lanes_of_row(row: dict, lo: int, hi: int) -> dict:
    """A metrics.jsonl row of a lane group cut to lanes ``lo .. hi - 1``."""
    out = dict(row)
    out["metrics"] = {k: v[lo:hi] for k, v in row.get("metrics", {}).items()}
    for key in ("score", "return", "length"):
        if key in row:
            out[key] = row[key][lo:hi]
    return out


def _cell_summary(summary: dict, j: int, group: list[Cell]) -> dict:
    """Cell ``j``'s summary from its lane group's: its lanes' scores, its task's data record, the group."""
    if "cells" not in summary:
        return summary
    cell = summary["cells"][j]
    out = {k: v for k, v in summary.items() if k not in ("cells", "num_lanes")}
    out.update({k: v for k, v in cell.items() if k not in ("lanes", "algo_overrides")})
    out["data"] = summary.get("data", {}).get("tasks", {}).get(cell["task"], summary.get("data"))
    out["lane_group"] = {"run": group_name(group), "cells": [c.name for c in group], "lanes": cell["lanes"]}
    return out


def run_sweep(
    base: dict[str, Any],
    todo: list[Cell],
    workdir: str | pathlib.Path,
    *,
    time_budget_s: float | None = None,
    progress: bool = True,
    train_fn: Callable[..., dict] | None = None,
    lanes: bool = False,
    command: str | None = None,
) -> SweepOutcome:
    """Train the cells of ``todo`` in order (``base``: the TrainConfig fields they share, see
    :func:`cell_config`), skipping those with a result; stop at the first run the time budget interrupts
    (it resumes on the next call). ``lanes``: the cells left are packed into lane groups
    (:func:`lane_groups`), one program each. ``command``: the command line, recorded in each result.
    Returns the cells done now, skipped, and left."""
    if train_fn is None:
        from cocoa_jax.train.loop import train as train_fn
    workdir = pathlib.Path(workdir).expanduser()
    runs, results = workdir / "runs", workdir / "results"
    start, models = time.monotonic(), _Models()
    made_by = provenance() | ({} if command is None else {"command": command})
    for cell in todo:  # fits already on disk, from an earlier call
        models.add(cell_config(base, cell), runs / cell.name)
    skipped = [c.name for c in todo if (results / c.name / "summary.json").exists()]
    pending = [c for c in todo if c.name not in skipped]
    # The cells of a group finish together, so a restart packs the cells left into the same groups.
    groups = lane_groups(base, pending) if lanes else [[c] for c in pending]
    done, stopped = [], None
    for i, group in enumerate(groups, 1):
        name = group_name(group)
        left = None if time_budget_s is None else time_budget_s - (time.monotonic() - start)
        if left is not None and left <= 0:
            stopped = name
            break
        run_dir = runs / name
        cfg = group_config(base, group)
        if len(group) == 1:
            cfg = dataclasses.replace(cfg, cocoa_models_from=models.source_for(cfg, run_dir))
        as_lanes = f" ({len(group)} cells as lanes: {', '.join(c.name for c in group)})" * (len(group) > 1)
        models_from = f" (models from {cfg.cocoa_models_from})" * bool(cfg.cocoa_models_from)
        log.info("run %d/%d: %s%s%s", i, len(groups), name, as_lanes, models_from)
        if progress:
            print(f"[{i}/{len(groups)}] {name}{as_lanes}", flush=True)
        summary = train_fn(cfg, run_dir, progress=progress, time_budget_s=left)
        if len(group) == 1:
            models.add(cfg, run_dir)
        if not summary.get("complete"):
            stopped = name
            break
        for j, cell in enumerate(group):
            _write_result(
                results / cell.name, run_dir, cell, cell_config(base, cell), _cell_summary(summary, j, group), made_by
            )
            done.append(cell.name)
    left_cells = [c.name for c in todo if not (results / c.name / "summary.json").exists()]
    return SweepOutcome(done, skipped, stopped, left_cells)
