"""The typed configuration of one training run: S seeds of one (algorithm, variant, task)."""

from __future__ import annotations

import dataclasses
import math
from typing import Any

from cocoa_jax import algos
from cocoa_jax import data as data_lib
from cocoa_jax.cocoa.pipeline import CocoaPipelineConfig
from cocoa_jax.run_io import jsonable

EVAL_BACKENDS = ("auto", "mjx", "cpu")
ANCHOR_MODES = ("rollout", "heuristic")
# Fields added after runs were started: config.json records them only when they differ from their default,
# so that those runs resume (their config.json lacks them).
_LATER_FIELDS = {
    "cells": (),
    "anchor_mode": "rollout",
    "fused_head_impl": "jnp",
    "async_eval": None,
    "matmul_precision": "default",
}
# The same for fields of the nested CocoaPipelineConfig ("cocoa_pipeline" in config.json).
_LATER_PIPELINE_FIELDS = {"dynamics_revert_each_epoch": True}
MATMUL_PRECISIONS = ("default", "float32", "tensorfloat32", "bfloat16")
MODEL_BUFFER_FORMATS = ("rows", "replay")
MIN_EVAL_GROUP = 10  # the floor of the automatic eval_group
EVAL_BATCH = 1024  # episodes per evaluation call the automatic eval_group aims for
# The automatic eval_group keeps its [G, S] actor buffer (on the device and in every checkpoint) under
# this: CQL+COCOA's 8192-wide actor is 19 MB a seed, so 4 seeds get groups of 3, not 26.
MAX_CURVE_BUFFER_BYTES = 256 * 2**20


def _record(config: Any, later_fields: dict[str, Any]) -> dict[str, Any]:
    """``config`` as JSON, without those of ``later_fields`` that are at their defaults."""
    out = jsonable(config)
    for name, default in later_fields.items():
        if getattr(config, name) == default:
            del out[name]
    return out


@dataclasses.dataclass(frozen=True)
class LaneCell:
    """One cell of a lane group: a task and the algorithm overrides that set it apart (``TrainConfig.cells``).
    The cells of one program share everything else; they may differ in the task (one env's datasets) and
    in the algorithm's ``LANE_FIELDS`` (numbers, traced per lane)."""

    task: str
    algo_overrides: tuple[tuple[str, Any], ...] = ()


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """One training run of ``num_seeds`` seeds. ``None`` defaults come from the algorithm's reference
    run script (``algos.run_defaults``).

    ``epochs`` and ``eval_episodes`` accept None and are never None after ``__post_init__``, hence their
    ``int`` type (and the type checker's ignore on their None default)."""

    algo: str = "iql"
    task: str = "hopper-medium-v2"
    cocoa: bool = False
    num_seeds: int = 4
    seed: int = 0
    first_seed: int = 0  # index of this run's first seed (rerun seed i alone: num_seeds=1, first_seed=i)
    epochs: int = None  # pyright: ignore[reportAssignmentType]  # None: the reference run script's
    steps_per_epoch: int = 1000
    batch_size: int = 256
    eval_episodes: int = None  # pyright: ignore[reportAssignmentType]  # per seed and evaluation; None: the reference run script's
    eval_every: int = 10  # learning-curve evaluation every this many epochs (before the final window)
    # Learning-curve evaluations batched into one call: MJX evaluation is latency-bound (a step of
    # 1,024 episodes costs about what a step of 40 does), so the curve's scores are logged when a group
    # of this many is full. None: ``curve_group_size`` picks it (see there).
    eval_group: int | None = None
    last_k: int = 10  # the paper's score: mean over the last k epochs' evaluations
    checkpoint_every: int = 10
    precompute_anchors: bool = True  # +COCOA: anchors of all dataset s, s' once (same values as on the fly)
    shard_seeds: bool = True  # spread the seed axis over all local devices (no-op with one device)
    # Evaluation backend: "mjx" (batched on the accelerator), "cpu" (gymnasium's C MuJoCo in worker
    # processes; much faster than MJX on a CPU-only machine), "auto" (mjx unless the backend is the CPU).
    eval_backend: str = "auto"
    # C MuJoCo: evaluate a learning-curve group in a background thread while the next epochs train (the policy
    # on the host's CPU device); the scores are the same either way (on a CPU-only machine bitwise). None:
    # when training runs on an accelerator (on a CPU-only machine both would share the cores).
    async_eval: bool | None = None
    solver_iterations: int | None = None  # MJX evaluation solver override (None: the XML's own)
    ls_iterations: int | None = None
    dataset: str | None = None  # an HDF5 file to use instead of resolving the task name
    dataset_size: int | None = None  # size of a generated dataset (None: the recipe's default)
    algo_overrides: tuple[tuple[str, Any], ...] = ()  # algorithm config fields, e.g. (("expectile", 0.8),)
    compute_dtype: str = "float32"  # network trunks: "float32" (reference) | "bfloat16" (mixed precision)
    fused_head: bool = False  # +COCOA: the bilinear block's last layer, LayerNorm and product fused (NetConfig)
    fused_head_impl: str = "jnp"  # +COCOA, fused: "jnp" (XLA, any backend) | "pallas" (Mosaic GPU, Hopper only)
    remat_head: bool = False  # +COCOA, unfused: f/g's wide outputs recomputed in the backward (NetConfig)
    # float32 matmuls of the compiled epochs (updates, and the model rollouts between them): "default" (TF32 on
    # a GPU), "float32" (strict), "tensorfloat32", "bfloat16". The models' fit, the anchors and the evaluation
    # keep the default, so that runs which differ only in it share their models and their simulator.
    matmul_precision: str = "default"
    cocoa_pipeline: CocoaPipelineConfig = CocoaPipelineConfig()
    # +COCOA, MOPO, MOBILE: a run directory whose fitted models to reuse instead of fitting them again (they
    # depend only on the data, the pipeline config, --seed and the seed index, not on the algorithm).
    cocoa_models_from: str | None = None
    # Standardise observations with the dataset's per-dimension mean and std + 1e-3, in the data and in
    # the policy's input (tinkoff-ai/CORL's `normalize`, on in its BC and TD3+BC; the Kit has none).
    # Model-free and alone only: model rollouts and anchors live in the raw state space.
    normalize_states: bool = False
    # MOPO, MOBILE: how checkpoints hold the model buffer: "rows" (the ring as it is) or "replay" (the
    # record of its last rollouts, run again on resume: megabytes instead of gigabytes, to move a run
    # between machines; see train.model_buffer). replay_rollouts: the record's length (None: automatic).
    model_buffer_checkpoint: str = "rows"
    replay_rollouts: int | None = None
    # Several cells side by side as lanes of one program (cocoa_jax.train.lanes): lane c·S + s is seed s of
    # cells[c]. Empty: the one cell (task, algo_overrides). When set, task and algo_overrides are cells[0]'s.
    cells: tuple[LaneCell, ...] = ()
    # +COCOA's anchors: "rollout" (anchor seeking, the method) or "heuristic" (the ablation "+COCOA w/o
    # A.S.", COCOA paper Table 2: the candidate of N = 30 dataset states whose delta is nearest a dataset
    # delta; cocoa_jax.cocoa.anchors). Heuristic anchors are random, so they are drawn per batch and per
    # evaluation step, never precomputed; model-free algorithms only.
    anchor_mode: str = "rollout"

    def record(self) -> dict[str, Any]:
        """The config as JSON (config.json's "train"); the fields of ``_LATER_FIELDS`` only when they differ
        from their defaults, so that the runs started before those fields existed resume."""
        return _record(self, _LATER_FIELDS) | {"cocoa_pipeline": _record(self.cocoa_pipeline, _LATER_PIPELINE_FIELDS)}

    def cell_list(self) -> tuple[LaneCell, ...]:
        """The cells this run trains as lanes (one when ``cells`` is empty)."""
        return self.cells or (LaneCell(self.task, self.algo_overrides),)

    @property
    def num_lanes(self) -> int:
        """The length of the vmapped axis: cells × seeds."""
        return len(self.cell_list()) * self.num_seeds

    def cell_config(self, i: int) -> TrainConfig:
        """Cell ``i`` as a run of its own (what it trains, and what its lanes must equal)."""
        cell = self.cell_list()[i]
        return dataclasses.replace(self, task=cell.task, algo_overrides=cell.algo_overrides, cells=())

    @property
    def needs_frozen_models(self) -> bool:
        """+COCOA (seeker and forward ensemble; heuristic anchors: a pool of dataset states) or a model-based
        algorithm (its forward ensemble)."""
        return self.cocoa or algos.run_defaults(self.algo).needs_dynamics

    @property
    def heuristic_anchors(self) -> bool:
        return self.cocoa and self.anchor_mode == "heuristic"

    def __post_init__(self):
        if self.model_buffer_checkpoint not in MODEL_BUFFER_FORMATS:
            raise ValueError(
                f"TrainConfig.model_buffer_checkpoint={self.model_buffer_checkpoint!r}: expected one of "
                f"{MODEL_BUFFER_FORMATS}"
            )
        if self.anchor_mode not in ANCHOR_MODES:
            raise ValueError(f"TrainConfig.anchor_mode={self.anchor_mode!r}: expected one of {ANCHOR_MODES}")
        if self.anchor_mode == "heuristic" and self.cocoa_models_from is not None:
            raise ValueError("TrainConfig.anchor_mode='heuristic' fits no models; cocoa_models_from does not apply")
        if self.anchor_mode == "heuristic" and (not self.cocoa or algos.run_defaults(self.algo).needs_dynamics):
            raise ValueError(
                f"TrainConfig.anchor_mode='heuristic' is the +COCOA ablation of a model-free algorithm; got "
                f"{self.algo}{'+COCOA' if self.cocoa else ' alone'}"
            )
        if self.eval_backend not in EVAL_BACKENDS:
            raise ValueError(f"TrainConfig.eval_backend={self.eval_backend!r}: expected one of {EVAL_BACKENDS}")
        if self.matmul_precision not in MATMUL_PRECISIONS:
            raise ValueError(
                f"TrainConfig.matmul_precision={self.matmul_precision!r}: expected one of {MATMUL_PRECISIONS}"
            )
        if self.algo not in algos.registered():
            raise ValueError(f"unknown algorithm {self.algo!r}: expected one of {list(algos.registered())}")
        defaults = algos.run_defaults(self.algo)
        if self.epochs is None:
            object.__setattr__(self, "epochs", defaults.epochs_for(self.cocoa))
        if self.eval_episodes is None:
            object.__setattr__(self, "eval_episodes", defaults.eval_episodes)
        data_lib.parse_task(self.task)
        if self.normalize_states and self.needs_frozen_models:
            raise ValueError(
                f"TrainConfig.normalize_states: only for a model-free algorithm alone, not {self.algo}"
                f"{'+COCOA' if self.cocoa else ''} (its models and anchors work on raw states)"
            )
        if self.cells:
            self._check_cells()
        for name in (
            "num_seeds",
            "epochs",
            "steps_per_epoch",
            "batch_size",
            "eval_episodes",
            "eval_every",
            "eval_group",
            "last_k",
            "checkpoint_every",
            "replay_rollouts",
        ):
            if getattr(self, name) is not None and getattr(self, name) < 1:  # eval_group None: automatic
                raise ValueError(f"TrainConfig.{name} must be >= 1, got {getattr(self, name)}")

    def _check_cells(self) -> None:
        first = self.cells[0]
        if (self.task, tuple(self.algo_overrides)) != (first.task, tuple(first.algo_overrides)):
            raise ValueError(
                f"TrainConfig.cells: task and algo_overrides must be cells[0]'s ({first.task!r}, "
                f"{first.algo_overrides!r}), got ({self.task!r}, {self.algo_overrides!r})"
            )
        envs = {data_lib.parse_task(c.task).env.name for c in self.cells}
        if len(envs) > 1:
            raise ValueError(f"TrainConfig.cells: the lanes of one program share an env, got tasks of {sorted(envs)}")
        one_task = len({c.task for c in self.cells}) == 1
        for name, bad in (
            ("dataset", self.dataset is not None and not one_task),  # one file: cells of one task only
            ("normalize_states", self.normalize_states),
            ("cocoa_models_from", self.cocoa_models_from is not None),
            ("model_buffer_checkpoint='replay'", self.model_buffer_checkpoint == "replay"),
        ):
            if bad and len(self.cells) > 1:
                raise ValueError(f"TrainConfig.{name} applies to one cell; it is not supported with several cells")

    def algo_config(self) -> algos.AlgoConfig:
        cfg = algos.run_config(
            self.algo, self.task, self.cocoa, self.epochs, self.steps_per_epoch, **dict(self.algo_overrides)
        )
        return cfg.with_net(
            compute_dtype=self.compute_dtype,
            fused_head=self.fused_head,
            fused_head_impl=self.fused_head_impl,
            remat_head=self.remat_head,
        )

    def curve_group_size(self, actor_bytes: int = 0) -> int:
        """``eval_group``, or when None: enough snapshots for at least ``EVAL_BATCH`` episodes per call, at
        least ``MIN_EVAL_GROUP``, at most the run's curve evaluations; the group's actors (``actor_bytes``
        per seed) stay under ``MAX_CURVE_BUFFER_BYTES``. Both evaluators pay per step of a call, whatever
        its episodes: an MJX step is latency-bound, and the C-MuJoCo evaluator's lock-step round trip
        (policy, then every worker) costs as much as stepping tens of envs."""
        if self.eval_group is not None:
            return self.eval_group
        wanted = max(MIN_EVAL_GROUP, math.ceil(EVAL_BATCH / (self.num_lanes * self.eval_episodes)))
        wanted = min(wanted, len(self.eval_epochs()))
        if actor_bytes > 0:
            wanted = min(wanted, MAX_CURVE_BUFFER_BYTES // (self.num_lanes * actor_bytes))
        return max(1, wanted)

    def eval_epochs(self) -> list[int]:
        """1-based epochs with a learning-curve evaluation (the last k are evaluated at the end)."""
        window_start = self.epochs - min(self.last_k, self.epochs) + 1
        return [e for e in range(self.eval_every, window_start, self.eval_every)]

    def resolved_backend(self, default_backend: str) -> str:
        """``eval_backend`` with "auto" resolved against JAX's default backend."""
        if self.eval_backend == "auto":
            return "cpu" if default_backend == "cpu" else "mjx"
        return self.eval_backend
