"""The vmapped offline-RL trainer: S seeds of one algorithm, one compiled program per epoch.

Data flow::

    task / file ──► RawDataset ──► Transitions (the algorithm's convention) ──► device Batch
                                 └► Transitions (stored_next) ──► fit_cocoa ──► CocoaState [S]   (+COCOA)
    init [S] ──► epoch: jit(vmap_S(scan_steps(sample ► update))) ──► snapshots / evaluation ──► logs, ckpt

* One seed axis, leading, on every state leaf. Seed i's randomness is ``fold_in(seed_key_i, epoch)``,
  so a run resumed from a checkpoint continues to exactly the results of an uninterrupted run.
* Evaluation runs in MJX, batched over seeds × episodes and over policy snapshots (MJX is
  latency-bound: up to ~1,000 episodes cost about what 40 do): a sparse learning curve every
  ``eval_every`` epochs, whose snapshots are evaluated ``eval_group`` at a time (their rows are logged
  when scored; by default enough for ~1,024 episodes per call), and the
  paper's metric — the mean over the last ``last_k`` epochs — by keeping those epochs' actor
  parameters and evaluating them together in one call at the end.
* Orbax checkpoints every ``checkpoint_every`` epochs and at the end (atomic); logs are per-seed
  JSONL/CSV and TensorBoard, with the resolved config saved next to them.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import logging
import math
import pathlib
import shutil
import time
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np

from cocoa_jax import algos, data as data_lib
from cocoa_jax.cocoa.anchors import DatasetAnchors, seeds_dataset_anchors, seeds_dataset_anchors_calls
from cocoa_jax.cocoa.anchor_seeker import SeekerConfig
from cocoa_jax.cocoa.pipeline import (ENSEMBLE_STAGES, CocoaPipelineConfig, FitInterrupted, cocoa_state_template,
                                      fit_cocoa)
from cocoa_jax.sharding import seed_sharding
from cocoa_jax.run_io import (CheckpointStore, RunLogger, atomic_write_json, config_diff, jsonable,
                              plot_learning_curves)

log = logging.getLogger(__name__)

# The seconds a run reports, each summed over the calls that made it (a run resumed in legs). A call
# counts once it saves a step checkpoint: one that stops between COCOA ensembles does not (config.json's
# "cocoa" record has each ensemble's own seconds).
TIMING_KEYS = ("compile_s", "train_s", "eval_s", "cocoa_fit_s", "anchors_s")


def summary_cost(cost: dict, this_call: dict[str, float], steps_per_epoch: int) -> dict[str, Any]:
    """The summary's timing fields: the run's totals, this call's share, and updates/s per seed over
    every timed (not compiling) epoch of every call."""
    t = cost["timings"]
    return {"timings": t, "timings_this_call": dict(this_call), "calls": cost["calls"],
            "updates_per_s_per_seed": (steps_per_epoch * cost["train_epochs"] / t["train_s"]
                                       if t["train_s"] > 0 else None)}


EVAL_BACKENDS = ("auto", "mjx", "cpu")
CPU_EVAL_GROUP = 10  # the automatic eval_group with the CPU evaluator, and its floor with MJX
MJX_EVAL_BATCH = 1024  # episodes per MJX evaluation call the automatic eval_group aims for
# The automatic eval_group keeps its [G, S] actor buffer (on the device and in every checkpoint) under
# this: CQL+COCOA's 8192-wide actor is 19 MB a seed, so 4 seeds get groups of 3, not 26.
MAX_CURVE_BUFFER_BYTES = 256 * 2**20


# OfflineRL-Kit's run scripts (offlinerlkit.md §0): run_bc.py trains 200 epochs and evaluates 20 episodes
# per epoch; run_cql.py and run_iql.py train 1000 and evaluate 10.
REFERENCE_EPOCHS = {"bc": 200, "default": 1000}
REFERENCE_EVAL_EPISODES = {"bc": 20, "default": 10}


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """One training run of ``num_seeds`` seeds. Defaults follow OfflineRL-Kit's run scripts."""

    algo: str = "iql"
    task: str = "hopper-medium-v2"
    cocoa: bool = False
    num_seeds: int = 4
    seed: int = 0
    first_seed: int = 0  # index of this run's first seed (rerun seed i alone: num_seeds=1, first_seed=i)
    epochs: int | None = None  # None: the Kit's run script's (REFERENCE_EPOCHS)
    steps_per_epoch: int = 1000
    batch_size: int = 256
    eval_episodes: int | None = None  # per seed and evaluation; None: the Kit's (REFERENCE_EVAL_EPISODES)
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
    solver_iterations: int | None = None  # MJX evaluation solver override (None: the XML's own)
    ls_iterations: int | None = None
    dataset: str | None = None  # an HDF5 file to use instead of resolving the task name
    dataset_size: int | None = None  # size of a generated dataset (None: the recipe's default)
    algo_overrides: tuple[tuple[str, Any], ...] = ()  # algorithm config fields, e.g. (("expectile", 0.8),)
    compute_dtype: str = "float32"  # network trunks: "float32" (reference) | "bfloat16" (mixed precision)
    cocoa_pipeline: CocoaPipelineConfig = CocoaPipelineConfig()
    # +COCOA: a run directory whose fitted COCOA models to reuse instead of fitting them again (they
    # depend only on the data, the pipeline config, --seed and the seed index, not on the algorithm).
    cocoa_models_from: str | None = None

    def __post_init__(self):
        if self.eval_backend not in EVAL_BACKENDS:
            raise ValueError(f"TrainConfig.eval_backend={self.eval_backend!r}: expected one of {EVAL_BACKENDS}")
        if self.algo not in algos.ALGORITHMS:
            raise ValueError(f"unknown algorithm {self.algo!r}: expected one of {list(algos.ALGORITHMS)}")
        for name, table in (("epochs", REFERENCE_EPOCHS), ("eval_episodes", REFERENCE_EVAL_EPISODES)):
            if getattr(self, name) is None:
                object.__setattr__(self, name, table.get(self.algo, table["default"]))
        data_lib.parse_task(self.task)
        for name in ("num_seeds", "epochs", "steps_per_epoch", "batch_size", "eval_episodes", "eval_every",
                     "eval_group", "last_k", "checkpoint_every"):
            if getattr(self, name) is not None and getattr(self, name) < 1:  # eval_group None: automatic
                raise ValueError(f"TrainConfig.{name} must be >= 1, got {getattr(self, name)}")

    def algo_config(self) -> algos.AlgoConfig:
        overrides = dict(self.algo_overrides)
        if self.algo == "iql":  # its cosine actor-LR schedule spans the run
            overrides.setdefault("num_epochs", self.epochs)
            overrides.setdefault("steps_per_epoch", self.steps_per_epoch)
        cfg = algos.paper_config(self.algo, self.task, cocoa=self.cocoa, **overrides)
        return cfg.with_compute_dtype(self.compute_dtype)

    def curve_group_size(self, eval_backend: str, actor_bytes: int = 0) -> int:
        """``eval_group``, or when None: 10 with the CPU evaluator (its cost grows with episodes, so
        batching gains nothing and smaller groups log sooner); with MJX enough snapshots for at least
        ``MJX_EVAL_BATCH`` episodes per call, at least 10, at most the run's curve evaluations. On an
        H200, hopper's MJX step costs 11.5 ms for 40 episodes and 15.5 ms for 1,024 (BENCHMARKS.md), and
        4 seeds × 10 episodes × groups of 10 made evaluation 51 % of a 1M-update IQL run. Either way
        the group's actors (``actor_bytes`` per seed) stay under ``MAX_CURVE_BUFFER_BYTES``."""
        if self.eval_group is not None:
            return self.eval_group
        if eval_backend == "cpu":
            wanted = CPU_EVAL_GROUP
        else:
            wanted = max(CPU_EVAL_GROUP, math.ceil(MJX_EVAL_BATCH / (self.num_seeds * self.eval_episodes)))
            wanted = min(wanted, len(self.eval_epochs()))
        if actor_bytes > 0:
            wanted = min(wanted, MAX_CURVE_BUFFER_BYTES // (self.num_seeds * actor_bytes))
        return max(1, wanted)

    def eval_epochs(self) -> list[int]:
        """1-based epochs with a learning-curve evaluation (the last k are evaluated at the end)."""
        window_start = self.epochs - min(self.last_k, self.epochs) + 1
        return [e for e in range(self.eval_every, window_start, self.eval_every)]


# --------------------------------------------------------------------------------------------------
# Data
# --------------------------------------------------------------------------------------------------


def load_raw(cfg: TrainConfig) -> tuple[data_lib.RawDataset, str]:
    """The task's per-step dataset and a line saying where it came from."""
    task = data_lib.parse_task(cfg.task)
    if cfg.dataset is not None:
        return data_lib.load_task(task, path=cfg.dataset), f"dataset file {cfg.dataset} (from --dataset)"
    from cocoa_jax.datagen.registry import get_dataset

    path, source = get_dataset(task, size=cfg.dataset_size)
    return data_lib.load_task(task, path=path), source


def prepare_transitions(cfg: TrainConfig, raw: data_lib.RawDataset) -> tuple[data_lib.Transitions, dict]:
    t = data_lib.qlearning_dataset(raw, data_lib.DEFAULT_CONVENTION[cfg.algo])
    info = {"convention": t.convention, "transitions": len(t)}
    if cfg.algo == "iql":  # IQL's MuJoCo reward scaling (offlinerlkit.md §4.2)
        t, factor = data_lib.scale_rewards_by_return_range(t)
        info["reward_scale"] = factor
    # What the updates sample from; a resumed run checks it (the file at --dataset may have changed).
    info["sha256"] = _data_fingerprint({"observations": t.observations, "actions": t.actions, "rewards": t.rewards,
                                        "next_observations": t.next_observations, "terminals": t.terminals})
    return t, info


# --------------------------------------------------------------------------------------------------
# The compiled epoch
# --------------------------------------------------------------------------------------------------


@functools.lru_cache(maxsize=16)
def _algorithm(name: str, obs_dim: int, act_dim: int, config: algos.AlgoConfig,
               seeker: SeekerConfig | None = None) -> algos.Algorithm:
    """One Algorithm (and so one set of compiled programs) per configuration and process.

    ``seeker``: for +COCOA, the anchor seeker the pipeline trains (its network must match the fitted
    parameters); None: the default seeker network."""
    anchor_fn = None if seeker is None else algos.default_anchor_fn(config, act_dim, seeker=seeker.network(act_dim))
    return algos.make_algorithm(name, obs_dim, act_dim, config=config, anchor_fn=anchor_fn)


@functools.lru_cache(maxsize=16)
def _init_fn(algo: algos.Algorithm):
    return jax.jit(jax.vmap(algo.init))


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


@functools.lru_cache(maxsize=16)
def make_epoch_fn(algo: algos.Algorithm, steps: int, batch_size: int, with_anchors: bool):
    """``epoch(states[S], data, anchors[S] | None, keys[S]) -> (states, mean metrics[S])``, jitted."""

    def one_seed(state, data: data_lib.Batch, anchors, key):
        n = data.observations.shape[0]

        def body(st, k):
            k_idx, k_up = jax.random.split(k)
            idx = jax.random.randint(k_idx, (batch_size,), 0, n)
            b = jax.tree.map(lambda x: x[idx], data)
            if with_anchors:
                anc, nxt = anchors.take(idx)
                b = algos.AnchoredBatch(b.observations, b.actions, b.rewards, b.next_observations,
                                        b.terminals, anc, nxt)
            return algo.update(st, b, k_up)

        return scan_mean_metrics(body, state, jax.random.split(key, steps))

    anchors_axis = 0 if with_anchors else None
    return jax.jit(jax.vmap(one_seed, in_axes=(0, None, anchors_axis, 0)), donate_argnums=0)


def _eval_keys(k_eval: jax.Array, epochs: list[int], n: int, global_seeds: jax.Array) -> jax.Array:
    """``[n, S]`` evaluation keys: slot j holds the snapshot of ``epochs[j]`` (spare slots: epoch 0).

    A snapshot's episodes depend only on (run seed, epoch, global seed index): not on the group size, the
    slot, or the other seeds in the run, so a seed rerun alone scores exactly as it did beside others."""
    ep = jnp.asarray(list(epochs) + [0] * (n - len(epochs)), jnp.int32)

    def one(e, g):
        return jax.random.fold_in(jax.random.fold_in(k_eval, e), g)

    return jax.vmap(lambda e: jax.vmap(lambda g: one(e, g))(global_seeds))(ep)


def _epoch_keys(seed_keys: jax.Array, epoch: int) -> jax.Array:
    return jax.vmap(jax.random.fold_in, in_axes=(0, None))(seed_keys, epoch)


# --------------------------------------------------------------------------------------------------
# The run
# --------------------------------------------------------------------------------------------------


class CurveGroup:
    """Learning-curve snapshots waiting to be evaluated together: ``buffer`` [G, S, ...actor], one slot
    per pending epoch in ``epochs``. A group is evaluated when G are pending or at the last curve
    epoch, so its members (and their evaluation keys) depend only on the schedule, not on where a run
    was stopped and resumed. Unused slots are evaluated too (free on a latency-bound MJX batch, and one
    compiled shape); the CPU evaluator is given the same [G, S] stack."""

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


def _resolve_eval_group(cfg: TrainConfig, workdir: pathlib.Path, actor_bytes: Callable[[], int]) -> TrainConfig:
    """Fix ``eval_group`` for this run: the value a resumed run started with (its checkpoints hold
    groups of that size), else ``curve_group_size`` of this backend (``actor_bytes()`` is only traced
    then). config.json records the result."""
    if cfg.eval_group is not None:
        return cfg
    config_path = workdir / "config.json"
    if config_path.exists():
        saved = json.loads(config_path.read_text()).get("train", {}).get("eval_group")
        if isinstance(saved, int):
            return dataclasses.replace(cfg, eval_group=saved)
    return dataclasses.replace(cfg, eval_group=cfg.curve_group_size(_eval_backend(cfg), actor_bytes()))


# TrainConfig fields a resumed run may change: they do not touch the results.
RESUME_FREE_FIELDS = ("checkpoint_every", "shard_seeds", "cocoa_models_from")  # models: saved at the start


# Named checkpoints of a run besides its steps: the frozen COCOA models, and the ensembles finished on
# the way to them (kept only until the models are saved).
COCOA_STAGE_PREFIX = "cocoa_stage_"
NAMED_CHECKPOINTS = ("cocoa_models",) + tuple(COCOA_STAGE_PREFIX + stage for stage in ENSEMBLE_STAGES)


def _check_resume_config(cfg: TrainConfig, workdir: pathlib.Path, store: CheckpointStore, data_sha256: str) -> None:
    """Refuse to resume ``workdir`` under another config or other data (before orbax meets mismatched shapes).

    A fresh run writes its TrainConfig and its data's sha256 to config.json at once, so even the COCOA
    models and ensembles saved before the first epoch are guarded."""
    config_path = workdir / "config.json"
    current = jsonable(cfg)
    started = store.latest_step() is not None or any((store.directory / name).exists() for name in NAMED_CHECKPOINTS)
    if not started:
        # The data's sha256 too: a run stopped during its COCOA fit has saved ensembles of these data.
        atomic_write_json(config_path, {"train": current, "data": {"sha256": data_sha256}})
        return
    if not config_path.exists():
        raise ValueError(f"{config_path}: missing, but {store.directory} holds checkpoints; cannot tell "
                         f"which config they belong to (train into a new directory)")
    saved = json.loads(config_path.read_text())
    diff = config_diff(saved.get("train", {}), current, ignore=RESUME_FREE_FIELDS)
    if diff:
        raise ValueError(f"{config_path}: the run in {workdir} was started with another TrainConfig "
                         f"(differs in {diff}); resume with the same settings or train into a new directory")
    started_on = saved.get("data", {}).get("sha256")
    if started_on is not None and started_on != data_sha256:
        raise ValueError(f"{cfg.dataset or cfg.task}: its transitions (sha256 {data_sha256[:12]}…) are not the "
                         f"ones the run in {workdir} started on ({started_on[:12]}…, {config_path}); resume with "
                         f"the same data or train into a new directory")


def train(cfg: TrainConfig, workdir: str | pathlib.Path, *, progress: bool = True,
          stop_after: int | None = None, time_budget_s: float | None = None) -> dict[str, Any]:
    """Train (or resume) a run in ``workdir``; returns the summary (also written to summary.json).

    ``stop_after``: return after this many epochs of this call (the run stays resumable) — to fit a
    long run into limited time slots, and for the kill/resume test.

    ``time_budget_s``: return, resumable, at the first epoch boundary where another epoch as slow as
    the slowest so far (its evaluation included) would end past this many seconds of the call (data
    loading and COCOA fitting count). The pending learning-curve group is scored first (a snapshot's
    score does not depend on when or with whom it is evaluated), so the last checkpoint holds no
    curve snapshots: the smallest a run gets, to carry between machines. Its evaluation and the save
    come on top of the budget.
    """
    t_call = time.perf_counter()

    def past_budget(next_s):
        """Whether work taking ``next_s`` seconds, started now, would end past the time budget."""
        return time_budget_s is not None and time.perf_counter() - t_call + next_s > time_budget_s
    workdir = pathlib.Path(workdir).expanduser()
    workdir.mkdir(parents=True, exist_ok=True)
    task = data_lib.parse_task(cfg.task)
    algo_cfg = cfg.algo_config()
    # This call's seconds; the run's totals over every call add the earlier calls' (saved in each step
    # checkpoint's meta), so a run done in legs reports what it cost in all.
    timings: dict[str, float] = dict.fromkeys(TIMING_KEYS, 0.0)

    raw, source = load_raw(cfg)
    log.info("data: %s", source)
    transitions, data_info = prepare_transitions(cfg, raw)
    data_info["source"] = source
    obs_dim, act_dim = transitions.observations.shape[1], transitions.actions.shape[1]
    placement = seed_sharding(cfg.num_seeds, enabled=cfg.shard_seeds)
    device_data = placement.replicated(data_lib.to_device(transitions))

    # Seed i's init and training keys depend only on (cfg.seed, first_seed + i), so any seed can be
    # rerun alone (num_seeds=1, first_seed=i) and gives the same training results.
    root = jax.random.key(cfg.seed)
    seed_roots = jax.vmap(lambda i: jax.random.fold_in(root, i))(jnp.arange(cfg.num_seeds) + cfg.first_seed)
    init_keys = jax.vmap(lambda k: jax.random.fold_in(k, 0))(seed_roots)
    seed_keys = placement.seeds(jax.vmap(lambda k: jax.random.fold_in(k, 1))(seed_roots))
    # Evaluation: snapshot (epoch e, seed g) gets key fold_in(fold_in(k_eval, e), g) (_eval_keys); the COCOA
    # models of seed g come from fold_in(seed_root_g, 2). Neither depends on the seeds run beside it.
    k_eval = jax.random.fold_in(root, 2**31 - 1)
    global_seeds = jnp.arange(cfg.num_seeds) + cfg.first_seed
    cocoa_keys = jax.vmap(lambda k: jax.random.fold_in(k, 2))(seed_roots)

    store = CheckpointStore(workdir / "checkpoints")
    cfg = _resolve_eval_group(cfg, workdir, lambda: _actor_bytes(cfg, obs_dim, act_dim, algo_cfg))
    _check_resume_config(cfg, workdir, store, data_info["sha256"])
    cocoa_state, cocoa_info = None, {}
    if cfg.cocoa:
        t0 = time.perf_counter()
        # Within a time budget, an ensemble is not started unless one as long as the longest so far still fits.
        try:
            cocoa_state, cocoa_info = _cocoa_models(cfg, raw, cocoa_keys, store, progress,
                                                    lambda stage, longest_stage_s: past_budget(longest_stage_s))
        except FitInterrupted as e:
            log.info("time budget of %.0f s: stopping before the %s ensemble (the finished ones are saved)",
                     time_budget_s, e.stage)
            return {"complete": False, "epoch": 0, "workdir": str(workdir), "stopped_before": f"{e.stage} ensemble"}
        cocoa_state = placement.seeds(cocoa_state)
        timings["cocoa_fit_s"] = time.perf_counter() - t0

    algo = _algorithm(cfg.algo, obs_dim, act_dim, algo_cfg, cfg.cocoa_pipeline.seeker if cfg.cocoa else None)
    states = placement.seeds(_init_fn(algo)(init_keys, cocoa_state))
    anchors = None
    if cfg.cocoa and cfg.precompute_anchors:
        log.info("precomputing the anchors of %d rows for %d seeds", device_data.observations.shape[0], cfg.num_seeds)
        t0 = time.perf_counter()
        anchors = placement.seeds(_dataset_anchors(algo.anchor_fn, cocoa_state, device_data, progress))
        timings["anchors_s"] = time.perf_counter() - t0
    epoch_fn = make_epoch_fn(algo, cfg.steps_per_epoch, cfg.batch_size, anchors is not None)

    eval_backend = _eval_backend(cfg)
    run_eval = _evaluator(cfg, task, _policy_apply(algo))
    last_k = min(cfg.last_k, cfg.epochs)
    actor0 = algo.policy_params(states).actor
    snapshots = jax.tree.map(lambda x: jnp.zeros((last_k,) + x.shape, x.dtype), actor0)
    eval_epochs = cfg.eval_epochs()
    group = CurveGroup(cfg.eval_group, actor0, last_epoch=eval_epochs[-1] if eval_epochs else 0)
    eval_epochs = set(eval_epochs)

    # Resume: the checkpoint holds states, snapshots, the pending learning-curve group and the epoch;
    # logs are cut back to the last row written (rows waiting for their group's scores are rewritten).
    start_epoch, history = 0, []
    earlier = {"timings": dict.fromkeys(TIMING_KEYS, 0.0), "train_epochs": 0, "calls": 0}  # earlier calls' totals
    # Only the filled part of the two actor buffers is saved (the rest is zeros): for IQL+COCOA at 4
    # seeds, 14 MB of state plus ~1 MB per held snapshot instead of all 36, small enough to carry a run
    # between machines.
    def filled_snapshots(epoch):
        return min(last_k, max(0, epoch - (cfg.epochs - last_k)))

    # The frozen COCOA models (14 MB at 4 seeds) are not in the step checkpoints: they never change
    # and are saved once, as "cocoa_models", and restored from there above.
    def checkpoint_tree(states, snapshots, curve, n_snapshots, n_curve, with_cocoa=False):
        return {"states": states if with_cocoa else states.replace(cocoa=None),
                "snapshots": jax.tree.map(lambda b: b[:n_snapshots], snapshots),
                "curve": jax.tree.map(lambda b: b[:n_curve], curve)}

    def restore_template(meta):
        n_snapshots, n_curve = filled_snapshots(meta["epoch"]), len(meta["pending_evals"])
        with_cocoa = not meta.get("cocoa_models_apart", False)  # checkpoints written before the split
        return jax.eval_shape(lambda *trees: checkpoint_tree(*trees, n_snapshots, n_curve, with_cocoa),
                              states, snapshots, group.buffer)

    restored = store.restore_latest(restore_template)
    if restored is not None:
        tree, meta = restored
        refill = lambda full, part: full.at[:part.shape[0]].set(part)
        states = placement.seeds(tree["states"].replace(cocoa=states.cocoa))
        snapshots = jax.tree.map(refill, snapshots, tree["snapshots"])
        start_epoch, history = meta["epoch"], meta["history"]
        if "cost" in meta:  # checkpoints written before the totals were kept lack them
            earlier = meta["cost"]
        group.buffer = jax.tree.map(refill, group.buffer, tree["curve"])
        group.epochs = list(meta["pending_evals"])
        log.info("resumed from epoch %d", start_epoch)
    written_epoch = group.epochs[0] - 1 if group.epochs else start_epoch
    held = [row for row in history if row["epoch"] > written_epoch]  # rows waiting for scores

    config_record = {"train": jsonable(cfg), "algo": jsonable(algo_cfg),
                     "data": data_info, "cocoa": cocoa_info, "backend": jax.default_backend(),
                     "devices": [str(d) for d in jax.devices()], "seed_devices": placement.num_devices}
    atomic_write_json(workdir / "config.json", config_record)
    logger = RunLogger(workdir, cfg.num_seeds, resume_epoch=written_epoch)

    def score_group():
        """Evaluate the pending group in one call and fill in its rows' scores (they are all held)."""
        t0 = time.perf_counter()
        # MJX: the whole buffer (one compiled shape; spare slots are free at this batch). CPU: cost
        # grows with episodes, so only the pending slots.
        n = group.size if eval_backend == "mjx" else len(group.epochs)
        stacked = _stacked_policy(jax.tree.map(lambda b: b[:n], group.buffer), algo.policy_params(states))
        returns, scores = run_eval(stacked, _eval_keys(k_eval, group.epochs, n, global_seeds), 2)  # [n, S, E]
        timings["eval_s"] += time.perf_counter() - t0
        slot = {e: j for j, e in enumerate(group.epochs)}
        for row in held:
            if row["epoch"] in slot:
                row["score"] = scores[slot[row["epoch"]]].mean(-1).tolist()
                row["return"] = returns[slot[row["epoch"]]].mean(-1).tolist()
        group.epochs = []

    end_epoch = cfg.epochs if stop_after is None else min(cfg.epochs, start_epoch + stop_after)
    bar = _progress(progress, cfg.epochs, start_epoch, f"{cfg.algo}{'+cocoa' if cfg.cocoa else ''} {cfg.task}")

    def run_cost(epoch):
        """The run's totals up to ``epoch``: the earlier calls' and this one's. This call's first epoch
        compiles, so its later ones alone are timed into train_s."""
        return {"timings": {k: earlier["timings"].get(k, 0.0) + timings[k] for k in TIMING_KEYS},
                "train_epochs": earlier["train_epochs"] + max(0, epoch - start_epoch - 1),
                "calls": earlier["calls"] + 1}

    def save(epoch):
        store.save(epoch, checkpoint_tree(states, snapshots, group.buffer, filled_snapshots(epoch),
                                          len(group.epochs)),
                   {"epoch": epoch, "history": history, "pending_evals": group.epochs, "cocoa_models_apart": True,
                    "cost": run_cost(epoch)})

    slowest_epoch_s = 0.0  # compile excluded

    def write_held():
        """The held rows go to the logs, in order (call when nothing waits for scores)."""
        for r in held:
            logger.write(r)
        held.clear()

    def out_of_time(epoch):
        return epoch < end_epoch and past_budget(slowest_epoch_s)

    try:
        for epoch in range(start_epoch + 1, end_epoch + 1):
            t0 = time.perf_counter()
            states, metrics = epoch_fn(states, device_data, anchors, _epoch_keys(seed_keys, epoch))
            metrics = jax.device_get(metrics)
            dt = time.perf_counter() - t0
            timings["compile_s" if epoch == start_epoch + 1 else "train_s"] += dt

            slot = epoch - (cfg.epochs - last_k) - 1  # position in the last-k window, if inside it
            if slot >= 0:
                actor = algo.policy_params(states).actor
                snapshots = jax.tree.map(lambda buf, x: buf.at[slot].set(x), snapshots, actor)
            row = {"epoch": epoch, "metrics": {k: np.asarray(v).tolist() for k, v in metrics.items()}}
            history.append(row)
            held.append(row)
            if epoch in eval_epochs:
                group.add(epoch, algo.policy_params(states).actor)
            if group.full_at(epoch):
                score_group()
            if not group.epochs:  # nothing waits for scores
                write_held()
            if bar is not None:
                bar.update(1)
                post = {"loss": f"{_headline(metrics):.3g}"}
                scored = [h for h in history if "score" in h]
                if scored:
                    post["score"] = f"{np.mean(scored[-1]['score']):.1f}"
                bar.set_postfix(post)
            if epoch > start_epoch + 1:
                slowest_epoch_s = max(slowest_epoch_s, time.perf_counter() - t0)
            stopping = out_of_time(epoch)
            if stopping:
                log.info("time budget of %.0f s: stopping after epoch %d", time_budget_s, epoch)
                end_epoch = epoch
                if group.epochs:
                    score_group()
                    write_held()
            if epoch % cfg.checkpoint_every == 0 or epoch == end_epoch:
                save(epoch)
            if stopping:
                break
    finally:
        if bar is not None:
            bar.close()
        logger.close()

    if end_epoch < cfg.epochs:  # stopped early; the loop saved the last epoch
        return {"complete": False, "epoch": end_epoch, "workdir": str(workdir)}

    # The paper's metric: the last k epochs' policies, evaluated together in one call.
    t0 = time.perf_counter()
    stacked = _stacked_policy(snapshots, algo.policy_params(states))
    window = list(range(cfg.epochs - last_k + 1, cfg.epochs + 1))
    _, last_scores = run_eval(stacked, _eval_keys(k_eval, window, last_k, global_seeds), 2)  # [K, S, E]
    timings["eval_s"] += time.perf_counter() - t0
    per_seed = last_scores.mean(axis=(0, 2))
    # CORL's "best": each seed's maximum over every evaluation (curve and last k), then the seed mean.
    every_eval = [h["score"] for h in history if h.get("score") is not None] + list(last_scores.mean(axis=2))
    best_per_seed = np.max(np.asarray(every_eval, np.float64), axis=0)
    summary = {
        "complete": True,
        "algo": cfg.algo, "cocoa": cfg.cocoa, "task": cfg.task, "num_seeds": cfg.num_seeds,
        "epochs": cfg.epochs, "steps_per_epoch": cfg.steps_per_epoch,
        "last_k": last_k, "last_k_score_per_seed": per_seed.tolist(),
        "last_k_score_mean": float(per_seed.mean()), "last_k_score_std": float(per_seed.std()),
        "last_k_score_per_epoch": last_scores.mean(axis=2).tolist(),  # [K, S]
        "best_score_per_seed": best_per_seed.tolist(), "best_score_mean": float(best_per_seed.mean()),
        "best_score_std": float(best_per_seed.std()),
        "data": data_info, **summary_cost(run_cost(end_epoch), timings, cfg.steps_per_epoch),
        "workdir": str(workdir),
    }
    atomic_write_json(workdir / "summary.json", summary)
    plot_learning_curves(history, summary, workdir / "learning_curve.png")
    return summary


class _StageCheckpoints:
    """``fit_cocoa``'s StageCache in the run's checkpoint directory (guarded by the run's config.json)."""

    def __init__(self, store: CheckpointStore):
        self.store = store

    def load(self, stage, template):
        return self.store.restore_named(COCOA_STAGE_PREFIX + stage, template)

    def save(self, stage, model, info):
        self.store.save_named(COCOA_STAGE_PREFIX + stage, model, info)

    def clear(self):
        for stage in ENSEMBLE_STAGES:
            shutil.rmtree(self.store.directory / (COCOA_STAGE_PREFIX + stage), ignore_errors=True)


def _cocoa_models(cfg: TrainConfig, raw, key, store: CheckpointStore, progress: bool,
                  stop_before: Callable[[str, float], bool] | None = None):
    """Fit (or restore) the frozen COCOA models; they are saved once so a resumed run skips this.

    On the way, each finished ensemble is saved as a stage checkpoint, so a run killed (or stopped by
    ``stop_before``) during the fit resumes after its last finished ensemble. Once the models are
    saved, the stage checkpoints go: the forward ensemble is in the models, and the reverse ensemble
    is only needed to make the seeker (keeping it would double what a run carries between machines)."""
    stored = data_lib.qlearning_dataset(raw, "stored_next")
    arrays = {"observations": stored.observations, "actions": stored.actions,
              "next_observations": stored.next_observations, "rewards": stored.rewards}
    cached = store.restore_named("cocoa_models", cocoa_state_template(
        cfg.cocoa_pipeline, stored.observations.shape[1], stored.actions.shape[1], cfg.num_seeds))
    if cached is not None:
        return cached
    fingerprint = _data_fingerprint(arrays)
    stages = _StageCheckpoints(store)
    if cfg.cocoa_models_from is not None:
        cocoa_state, info = _reuse_cocoa_models(cfg, stored, fingerprint)
    else:
        cocoa_state, info = fit_cocoa(arrays, key, cfg.num_seeds, cfg.cocoa_pipeline, progress=progress,
                                      cache=stages, stop_before=stop_before)
        info = {**info, "data_sha256": fingerprint, "global_seeds": list(range(cfg.first_seed,
                                                                               cfg.first_seed + cfg.num_seeds))}
    store.save_named("cocoa_models", cocoa_state, info)
    stages.clear()  # also those of a fit begun before the run was resumed with --cocoa_models_from
    return cocoa_state, info


def _data_fingerprint(arrays: dict[str, np.ndarray]) -> str:
    """sha256 of named arrays (keys sorted; dtype, shape and bytes): the training data, the COCOA models' data."""
    h = hashlib.sha256()
    for name in sorted(arrays):
        a = np.ascontiguousarray(arrays[name])
        h.update(f"{name}:{a.dtype.str}:{a.shape}".encode())
        h.update(a.tobytes())
    return h.hexdigest()


def _reuse_cocoa_models(cfg: TrainConfig, stored: data_lib.Transitions, fingerprint: str):
    """The models another run fitted, for this run's seeds, after checking they are the ones it would fit."""
    src = pathlib.Path(cfg.cocoa_models_from).expanduser()
    where = f"cocoa_models_from={str(src)!r}"
    config_path = src / "config.json"
    if not config_path.exists():
        raise ValueError(f"{where}: no {config_path}; expected the directory of a +COCOA training run")
    src_train = json.loads(config_path.read_text()).get("train", {})
    src_store = CheckpointStore(src / "checkpoints")
    if not src_train.get("cocoa") or not (src_store.directory / "cocoa_models").exists():
        raise ValueError(f"{where}: that run has no fitted COCOA models (was it a +COCOA run past its start?)")
    diff = config_diff({k: src_train.get(k) for k in ("seed", "cocoa_pipeline")},
                       {k: jsonable(getattr(cfg, k)) for k in ("seed", "cocoa_pipeline")})
    if diff:
        raise ValueError(f"{where}: its models were fitted with another {diff}; they would not be this run's")
    src_seeds = list(range(src_train["first_seed"], src_train["first_seed"] + src_train["num_seeds"]))
    wanted = list(range(cfg.first_seed, cfg.first_seed + cfg.num_seeds))
    missing = sorted(set(wanted) - set(src_seeds))
    if missing:
        raise ValueError(f"{where}: holds the models of seeds {src_seeds}, not of {missing}")
    template = cocoa_state_template(cfg.cocoa_pipeline, stored.observations.shape[1], stored.actions.shape[1],
                                    len(src_seeds))
    try:
        tree, info = src_store.restore_named("cocoa_models", template)
    except (ValueError, KeyError) as e:  # other observation/action widths: other data
        raise ValueError(f"{where}: its models do not fit this run's data ({type(e).__name__}: {e})") from None
    if "data_sha256" not in info:
        raise ValueError(f"{where}: its models carry no data fingerprint (fitted by an older version); refit them")
    if info["data_sha256"] != fingerprint:
        raise ValueError(f"{where}: its models were fitted on other data (sha256 {info['data_sha256'][:12]}… "
                         f"against this run's {fingerprint[:12]}…); pass the same --dataset/--task")
    idx = np.asarray([src_seeds.index(g) for g in wanted])
    tree = jax.tree.map(lambda x: x[idx], tree)
    log.info("COCOA models of seeds %s reused from %s", wanted, src)
    return tree, {**info, "global_seeds": wanted, "reused_from": str(src)}


def _actor_bytes(cfg: TrainConfig, obs_dim: int, act_dim: int, algo_cfg: algos.AlgoConfig) -> int:
    """Bytes of one seed's actor parameters (shapes only; nothing is initialised)."""
    algo = _algorithm(cfg.algo, obs_dim, act_dim, algo_cfg)
    shapes = jax.eval_shape(lambda k: algo.policy_params(algo.init(k, None)).actor, jax.random.key(0))
    return int(sum(math.prod(x.shape) * x.dtype.itemsize for x in jax.tree.leaves(shapes)))


def _stacked_policy(actors, pp: algos.PolicyParams) -> algos.PolicyParams:
    """A [K, S] stack of actor snapshots with the (frozen) COCOA parameters broadcast alongside."""
    k = jax.tree.leaves(actors)[0].shape[0]
    return algos.PolicyParams(actor=actors, cocoa=jax.tree.map(lambda x: jnp.broadcast_to(x, (k,) + x.shape),
                                                               pp.cocoa))


def _eval_backend(cfg: TrainConfig) -> str:
    if cfg.eval_backend == "auto":
        return "cpu" if jax.default_backend() == "cpu" else "mjx"
    return cfg.eval_backend


def _evaluator(cfg: TrainConfig, task: data_lib.Task, policy_apply):
    """``run_eval(policy_params, key, batch_ndim) -> (returns, scores)`` as numpy ``[*lead, E]``."""
    if _eval_backend(cfg) == "cpu":
        from cocoa_jax.evaluation.cpu import evaluate_cpu

        def run_cpu(pp, key, batch_ndim):
            out = evaluate_cpu(task.env_name, policy_apply, pp, key, cfg.eval_episodes,
                               version=task.env_version, batch_ndim=batch_ndim)
            return np.asarray(out["returns"]), np.asarray(out["scores"])

        return run_cpu

    from cocoa_jax import envs
    from cocoa_jax.evaluation import evaluate

    env = envs.make(task.env_name, task.env_version, solver_iterations=cfg.solver_iterations,
                    ls_iterations=cfg.ls_iterations)

    def run_mjx(pp, key, batch_ndim):
        res = evaluate(env, policy_apply, pp, key, cfg.eval_episodes, batch_ndim=batch_ndim)
        return np.asarray(res.returns), np.asarray(res.scores)

    return run_mjx


@functools.lru_cache(maxsize=16)
def _policy_apply(algo: algos.Algorithm):
    def policy_apply(pp, obs, key):
        return algo.act(pp, obs, key, key is None)

    return policy_apply


def _headline(metrics: dict) -> float:
    for name in ("critic_loss", "q1_loss", "actor_loss", "bc_loss", "loss"):
        if name in metrics:
            return float(np.mean(metrics[name]))
    return float(np.mean(next(iter(metrics.values())))) if metrics else math.nan


def _progress(enabled: bool, total: int, initial: int, desc: str, unit: str = "epoch"):
    if not enabled:
        return None
    from tqdm.auto import tqdm

    return tqdm(total=total, initial=initial, desc=desc, unit=unit, dynamic_ncols=True)


def _dataset_anchors(anchor_fn, cocoa_state, data, progress: bool) -> DatasetAnchors:
    """Every seed's anchors of the dataset, with a bar: minutes on a small CPU for 1M rows."""
    n_calls = 2 * seeds_dataset_anchors_calls(data.observations.shape[0])
    bar = _progress(progress, n_calls, 0, "anchors", unit="chunk")
    anchors = seeds_dataset_anchors(anchor_fn, cocoa_state, data.observations, data.next_observations,
                                    on_chunk=None if bar is None else lambda: bar.update(1))
    if bar is not None:
        bar.close()
    return anchors
