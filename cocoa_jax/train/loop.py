"""``train()``: set up → restore → epochs → finish, for S seeds of one algorithm in one program per epoch.

Data flow::

    task / file ──► RawDataset ──► Transitions (the algorithm's convention) ──► device Batch
                                 └► Transitions (stored_next) ──► models.cocoa_models ──► CocoaState [S]  (+COCOA)
    init [S] ──► epoch.make_epoch_fn: jit(vmap_S(scan(collect ► scan(sample ► update)))) ──► curve / last-k
    snapshots ──► curve.Evaluator ──► logs, resume.checkpoint_tree ──► orbax

Orbax checkpoints every ``checkpoint_every`` epochs and at the end (atomic); logs are per-seed
JSONL/CSV and TensorBoard, with the resolved config saved next to them.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import hashlib
import logging
import pathlib
import time
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from cocoa_jax import algos
from cocoa_jax import data as data_lib
from cocoa_jax.cocoa.pipeline import FitInterrupted
from cocoa_jax.run_io import CheckpointStore, RunLogger, atomic_write_json, jsonable, plot_learning_curves
from cocoa_jax.sharding import SeedSharding, seed_sharding
from cocoa_jax.train import curve, lanes, model_buffer, models, resume
from cocoa_jax.train.config import TrainConfig
from cocoa_jax.train.dataset import load_raw, normalized_act, prepare_transitions
from cocoa_jax.train.epoch import Carry, epoch_keys, init_buffer, init_rollout_record, make_epoch_fn, seed_copies
from cocoa_jax.train.progress import RunClock, headline, progress_bar

log = logging.getLogger(__name__)


@dataclasses.dataclass(frozen=True)
class RunKeys:
    """Seed i's init and training keys depend only on (cfg.seed, first_seed + i), so any seed can be rerun
    alone (num_seeds=1, first_seed=i) with the same results. Snapshot (epoch e, seed g) is evaluated with
    ``fold_in(fold_in(eval, e), g)``; seed g's COCOA models come from ``fold_in(seed_root_g, 2)``."""

    init: jax.Array  # [S]
    train: jax.Array  # [S]
    cocoa: jax.Array  # [S]
    eval: jax.Array  # one key
    global_seeds: jax.Array  # [S] int32

    @classmethod
    def of(cls, cfg: TrainConfig) -> RunKeys:
        """The keys of ``cfg``'s lanes: each cell's lanes take the seeds' keys (``cocoa`` stays per seed:
        the frozen models are fitted per task and seed)."""
        root = jax.random.key(cfg.seed)
        global_seeds = jnp.arange(cfg.num_seeds) + cfg.first_seed
        seed_roots = jax.vmap(lambda i: jax.random.fold_in(root, i))(global_seeds)
        child = lambda j: jax.vmap(lambda k: jax.random.fold_in(k, j))(seed_roots)
        c = len(cfg.cell_list())
        return cls(
            init=lanes.tile_lanes(child(0), c),
            train=lanes.tile_lanes(child(1), c),
            cocoa=child(2),
            eval=jax.random.fold_in(root, 2**31 - 1),
            global_seeds=lanes.tile_lanes(global_seeds, c),
        )


@dataclasses.dataclass(frozen=True)
class Setup:
    """What stays fixed through a call: the resolved config, the data, the compiled pieces."""

    cfg: TrainConfig
    workdir: pathlib.Path
    algo: algos.Algorithm
    store: CheckpointStore
    placement: SeedSharding
    keys: RunKeys
    data: data_lib.Batch  # on the device, shared by the seeds (several cells: their tasks' rows concatenated)
    anchors: Any  # DatasetAnchors [S] (+COCOA, precomputed; several cells: [slots]) or None
    layout: lanes.LaneLayout
    lane_index: lanes.LaneIndex | None  # several cells: what sets their lanes apart; None: one cell
    epoch_fn: Callable
    run_eval: curve.Evaluator
    record: dict  # config.json: the config, the data's and the models' provenance, the devices

    @property
    def last_k(self) -> int:
        return min(self.cfg.last_k, self.cfg.epochs)

    @functools.cached_property
    def eval_epochs(self) -> frozenset[int]:
        """The epochs whose actors join the learning curve."""
        return frozenset(self.cfg.eval_epochs())


@dataclasses.dataclass
class RunState:
    """What the epochs change: the seeds' carry, the last-k actors, the curve group, the log rows."""

    carry: Carry  # [S]
    snapshots: Any  # [last_k, S] actors
    group: curve.CurveGroup
    history: list[dict]  # every epoch's row so far
    held: list[dict]  # rows not yet written: those waiting for their curve group's scores and the rows after them
    inflight: curve.InFlight | None = None  # the curve group under evaluation in the background
    logger: RunLogger | None = None
    inexact_resumes: list[int] = dataclasses.field(default_factory=list)  # epochs (see train.model_buffer)


def training_precision(cfg: TrainConfig) -> contextlib.AbstractContextManager:
    """The float32 matmul precision of the compiled epochs (``TrainConfig.matmul_precision``); jit keys its
    cache on it, so the fit and the evaluation, compiled outside, keep the default."""
    if cfg.matmul_precision == "default":
        return contextlib.nullcontext()
    return jax.default_matmul_precision(cfg.matmul_precision)


@functools.lru_cache(maxsize=16)
def _init_fn(algo: algos.Algorithm):
    """``init(keys[L], cocoa_state[L], values[L])``: each lane's state under its own hyperparameter values."""
    return jax.jit(jax.vmap(lambda k, cs, values: lanes.with_values(algo, values).init(k, cs)))


def train(
    cfg: TrainConfig,
    workdir: str | pathlib.Path,
    *,
    progress: bool = True,
    stop_after: int | None = None,
    time_budget_s: float | None = None,
) -> dict[str, Any]:
    """Train (or resume) a run in ``workdir``; returns the summary (also written to summary.json).

    ``stop_after``: return after this many epochs of this call (the run stays resumable) — to fit a
    long run into limited time slots, and for the kill/resume test.

    ``time_budget_s``: return, resumable, at the first epoch boundary where another epoch as slow as
    the slowest so far (its evaluation included, and the rest of a curve group's evaluation in flight)
    would end past this many seconds of the call (data loading and COCOA fitting count). The pending
    learning-curve group is scored first (a snapshot's score does not depend on when or with whom it is
    evaluated), so the last checkpoint holds no curve snapshots: the smallest a run gets, to carry
    between machines. Its evaluation and the save come on top of the budget.
    """
    clock = RunClock(budget_s=time_budget_s)
    workdir = pathlib.Path(workdir).expanduser()
    workdir.mkdir(parents=True, exist_ok=True)
    t_setup = time.perf_counter()
    try:
        setup, carry = _set_up(cfg, workdir, clock, progress)
    except FitInterrupted as e:
        log.info(
            "time budget of %.0f s: stopping before the %s ensemble (the finished ones are saved)",
            time_budget_s,
            e.stage,
        )
        return {"complete": False, "epoch": 0, "workdir": str(workdir), "stopped_before": f"{e.stage} ensemble"}
    try:
        run = _restore(setup, carry, clock)
        atomic_write_json(workdir / "config.json", setup.record)
        inside = clock.this_call["cocoa_fit_s"] + clock.this_call["anchors_s"]  # counted on their own
        clock.add("setup_s", time.perf_counter() - t_setup - inside)
        end_epoch = cfg.epochs if stop_after is None else min(cfg.epochs, clock.start_epoch + stop_after)
        end_epoch = _epochs(setup, run, clock, end_epoch, progress)
        if end_epoch < setup.cfg.epochs:  # stopped early; the last epoch is saved
            return {"complete": False, "epoch": end_epoch, "workdir": str(workdir)}
        return _finish(setup, run, clock)
    finally:
        setup.store.wait()  # the last step checkpoint is on disk when train returns
        setup.run_eval.close()


def _set_up(cfg: TrainConfig, workdir: pathlib.Path, clock: RunClock, progress: bool) -> tuple[Setup, Carry]:
    """Data, keys, the guarded run directory, the frozen models, the algorithm, its initial carry."""
    layout = lanes.LaneLayout.of(cfg)
    raws, transitions, starts, sizes, data_info = _load_data(cfg, layout)
    obs_dim, act_dim = transitions.observations.shape[1], transitions.actions.shape[1]
    placement = seed_sharding(cfg.num_lanes, enabled=cfg.shard_seeds)
    device_data = placement.replicated(data_lib.to_device(transitions))
    keys = RunKeys.of(cfg)
    algo_cfg = cfg.algo_config()
    store = CheckpointStore(workdir / "checkpoints", asynchronous=True)  # writes overlap the next epochs
    cfg = curve.resolve_eval_group(
        cfg, workdir, lambda: curve.actor_bytes(models.run_algorithm(cfg.algo, obs_dim, act_dim, algo_cfg))
    )
    resume.check_resume_config(cfg, workdir, store, data_info["sha256"])

    if cfg.heuristic_anchors:  # the ablation w/o anchor seeking: no models, a pool of dataset states
        slots = models.heuristic_pools(transitions.observations, starts, sizes, keys.cocoa)
        cocoa_info = {"anchor_mode": "heuristic", "pool_per_seed": int(slots.pool.shape[1])}
    else:
        slots, cocoa_info = _frozen_models(cfg, layout, raws, keys, store, clock, progress)
    seeker = cfg.cocoa_pipeline.seeker if cfg.cocoa else None
    algo = models.run_algorithm(cfg.algo, obs_dim, act_dim, algo_cfg, seeker, cfg.anchor_mode)
    if cfg.normalize_states:  # evaluation feeds raw observations
        algo = normalized_act(algo, data_info["state_mean"], data_info["state_std"])
    several = layout.num_cells > 1
    index = placement.seeds(layout.index(starts, sizes)) if several else None
    cocoa_state = slots if slots is None or not several else jax.tree.map(lambda x: x[layout.lane_slot()], slots)
    cocoa_state = None if cocoa_state is None else placement.seeds(cocoa_state)
    carry = _initial_carry(cfg, algo, keys, cocoa_state, device_data, placement, index)
    anchors = None
    if cfg.cocoa and cfg.precompute_anchors and not cfg.heuristic_anchors:  # heuristic ones are random
        log.info("precomputing the anchors of %d rows for %d seeds", device_data.observations.shape[0], cfg.num_seeds)
        t0 = time.perf_counter()
        anchors = _anchors(
            algo, cocoa_state if index is None else slots, device_data, layout, starts, sizes, placement, progress
        )
        clock.add("anchors_s", time.perf_counter() - t0)
    record = {
        "train": cfg.record(),
        "algo": jsonable(algo_cfg),
        "data": data_info,
        "cocoa": cocoa_info,
        "backend": jax.default_backend(),
        "devices": [str(d) for d in jax.devices()],
        "seed_devices": placement.num_devices,
    }
    setup = Setup(
        cfg=cfg,
        workdir=workdir,
        algo=algo,
        store=store,
        placement=placement,
        keys=keys,
        data=device_data,
        anchors=anchors,
        layout=layout,
        lane_index=index,
        epoch_fn=make_epoch_fn(algo, cfg.steps_per_epoch, cfg.batch_size, anchors is not None, several),
        run_eval=curve.Evaluator(cfg, data_lib.parse_task(cfg.task), algo),
        record=record,
    )
    return setup, carry


def _load_data(cfg: TrainConfig, layout: lanes.LaneLayout):
    """Each task's raw data and transitions, the transitions concatenated, each task's first row and row
    count in them, and the data's record (several tasks: per task, with a fingerprint of their fingerprints)."""
    raws, parts, infos = [], [], []
    for t in range(len(layout.tasks)):
        task_cfg = cfg.cell_config(layout.cell_task.index(t))
        raw, source = load_raw(task_cfg)
        log.info("data: %s", source)
        transitions, info = prepare_transitions(task_cfg, raw)
        raws.append(raw)
        parts.append(transitions)
        infos.append({**info, "source": source})
    transitions, starts, sizes = lanes.concat_rows(parts)
    if len(infos) == 1:
        return raws, transitions, starts, sizes, infos[0]
    info = {
        "convention": infos[0]["convention"],
        "transitions": int(sizes.sum()),
        "sha256": hashlib.sha256("".join(i["sha256"] for i in infos).encode()).hexdigest(),
        "tasks": dict(zip(layout.tasks, infos, strict=True)),
    }
    return raws, transitions, starts, sizes, info


def _anchors(algo, slots, data, layout: lanes.LaneLayout, starts, sizes, placement: SeedSharding, progress: bool):
    """The dataset anchors: ``[S]`` for one cell; for several, ``[slots, N_max]`` (each task's rows under
    its seeds' models), shared by the lanes."""
    if layout.num_cells == 1:  # ``slots``: the seeds' models, already placed
        return placement.seeds(models.dataset_anchors(algo.anchor_fn, slots, data, progress))
    s = layout.num_seeds
    per_task = []
    for t, (a, n) in enumerate(zip(starts, sizes, strict=True)):
        rows = jax.tree.map(functools.partial(lambda x, lo, hi: x[lo:hi], lo=int(a), hi=int(a + n)), data)
        task_models = jax.tree.map(functools.partial(lambda x, lo: x[lo : lo + s], lo=t * s), slots)
        per_task.append(models.dataset_anchors(algo.anchor_fn, task_models, rows, progress))
    return placement.replicated(lanes.slot_anchors(per_task))


def _frozen_models(
    cfg: TrainConfig,
    layout: lanes.LaneLayout,
    raws: list,
    keys: RunKeys,
    store: CheckpointStore,
    clock: RunClock,
    progress: bool,
):
    """+COCOA or model-based: the frozen models of every (task, seed) slot (fitted, restored or reused; ``[S]``
    for one task, task-major ``[T·S]`` for several, each task's under ``checkpoints/tasks/<task>``) and their
    record; otherwise (None, {})."""
    if not cfg.needs_frozen_models:
        return None, {}
    t0 = time.perf_counter()
    states, infos = [], {}
    for t, (task, raw) in enumerate(zip(layout.tasks, raws, strict=True)):
        task_store = store if len(layout.tasks) == 1 else CheckpointStore(store.directory / "tasks" / task)
        # Within a time budget, an ensemble is not started unless one as long as the longest so far still fits.
        state, infos[task] = models.cocoa_models(
            cfg.cell_config(layout.cell_task.index(t)),
            raw,
            keys.cocoa,
            task_store,
            progress,
            lambda stage, longest_s: clock.past_budget(longest_s),
        )
        states.append(state)
    clock.add("cocoa_fit_s", time.perf_counter() - t0)
    if len(states) == 1:
        return states[0], infos[layout.tasks[0]]
    return jax.tree.map(lambda *xs: jnp.concatenate(xs), *states), {"tasks": infos}


def _initial_carry(
    cfg: TrainConfig,
    algo: algos.Algorithm,
    keys: RunKeys,
    cocoa_state,
    data,
    placement: SeedSharding,
    index: lanes.LaneIndex | None,
) -> Carry:
    values = {} if index is None else index.values
    agent = placement.seeds(_init_fn(algo)(keys.init, cocoa_state, values))
    one = jax.tree.map(lambda x: x[0], agent)
    buffer = init_buffer(algo, one, data)
    if buffer is None:
        return Carry(agent=agent)
    n = keys.init.shape[0]
    per_seed = lambda tree: placement.seeds(seed_copies(tree, n))
    record = None
    if cfg.model_buffer_checkpoint == "replay":
        record = per_seed(init_rollout_record(algo, one, data, cfg.replay_rollouts))
    return Carry(agent=agent, buffer=per_seed(buffer), rollouts=record)


def _restore(setup: Setup, carry: Carry, clock: RunClock) -> RunState:
    """The run as the last checkpoint left it (or as it starts); the logs are cut back to the last row
    written (rows waiting for their group's scores are rewritten)."""
    cfg = setup.cfg
    actor0 = setup.algo.policy_params(carry.agent).actor
    snapshots = jax.tree.map(lambda x: jnp.zeros((setup.last_k,) + x.shape, x.dtype), actor0)
    assert cfg.eval_group is not None  # fixed by curve.resolve_eval_group
    group = curve.CurveGroup(cfg.eval_group, actor0, last_epoch=max(setup.eval_epochs, default=0))
    run = RunState(carry=carry, snapshots=snapshots, group=group, history=[], held=[])
    # a checkpoint's pending curve epochs: a group in flight (up to G) and the one filling (under G)
    pending_like = jax.tree.map(lambda b: jax.ShapeDtypeStruct((2 * b.shape[0],) + b.shape[1:], b.dtype), group.buffer)
    restored = setup.store.restore_latest(resume.restore_template(cfg, carry, snapshots, pending_like))
    if restored is not None:
        tree, meta = restored
        refill = lambda full, part: full.at[: part.shape[0]].set(part)
        agent = tree["states"].replace(cocoa=carry.agent.cocoa)
        buffer, run.inexact_resumes = tree.get("buffer"), list(meta.get("inexact_resumes", []))
        if carry.buffer is not None and buffer is None:  # saved as the record of its rollouts
            with training_precision(cfg):  # the rollouts as the epochs made them
                buffer, exact = model_buffer.regenerate(
                    setup.algo, agent, tree["rollouts"], setup.data, carry.buffer, meta["model_buffer"]
                )
            run.inexact_resumes += [] if exact else [meta["epoch"]]
        run.carry = setup.placement.seeds(Carry(agent=agent, buffer=buffer, rollouts=tree.get("rollouts")))
        run.snapshots = jax.tree.map(refill, snapshots, tree["snapshots"])
        pending, k = list(meta["pending_evals"]), meta.get("inflight_evals", 0)
        group.buffer = jax.tree.map(lambda full, part: refill(full, part[k:]), group.buffer, tree["curve"])
        group.epochs = pending[k:]
        run.history = meta["history"]
        clock.start_epoch, clock.earlier = meta["epoch"], meta["cost"]
        log.info("resumed from epoch %d", clock.start_epoch)
    else:
        pending, k, tree = [], 0, None
    written_epoch = pending[0] - 1 if pending else clock.start_epoch
    run.held = [row for row in run.history if row["epoch"] > written_epoch]
    run.logger = RunLogger(setup.workdir, cfg.num_lanes, resume_epoch=written_epoch)
    if k:  # the group that was under evaluation when the checkpoint was taken
        assert tree is not None
        _submit(setup, run, clock, pending[:k], jax.tree.map(lambda x: x[:k], tree["curve"]))
    return run


def _epochs(setup: Setup, run: RunState, clock: RunClock, end_epoch: int, progress: bool) -> int:
    """Train epochs ``start + 1 .. end_epoch`` (fewer if the time budget runs out); the last epoch trained."""
    cfg = setup.cfg
    bar = progress_bar(progress, cfg.epochs, clock.start_epoch, f"{cfg.algo}{'+cocoa' if cfg.cocoa else ''} {cfg.task}")
    try:
        for epoch in range(clock.start_epoch + 1, end_epoch + 1):
            t0 = time.perf_counter()
            metrics = _one_epoch(setup, run, clock, epoch)
            if bar is not None:
                _show(bar, metrics, run.history)
            if epoch > clock.start_epoch + 1:
                clock.slowest_epoch_s = max(clock.slowest_epoch_s, time.perf_counter() - t0)
            # the evaluation still in flight, if any, ends before a stop as well
            stopping = epoch < end_epoch and clock.past_budget(clock.slowest_epoch_s + _inflight_left(run, clock))
            if stopping:
                log.info("time budget of %.0f s: stopping after epoch %d", clock.budget_s, epoch)
                end_epoch = epoch
                if run.group.epochs:
                    _score_group(setup, run, clock)
            if epoch == end_epoch:  # this call's results reach the logs, not only the checkpoint
                _collect(setup, run, clock, wait=True)
                _write_ready(run)
            if epoch % cfg.checkpoint_every == 0 or epoch == end_epoch:
                _save(setup, run, clock, epoch)
            if stopping:
                break
    finally:
        if bar is not None:
            bar.close()
        if run.logger is not None:  # set by _restore
            run.logger.close()
    return end_epoch


def _one_epoch(setup: Setup, run: RunState, clock: RunClock, epoch: int) -> dict:
    """One compiled epoch for every seed, then its snapshots, its log row and any curve group it fills."""
    cfg = setup.cfg
    t0 = time.perf_counter()
    lane_args = () if setup.lane_index is None else (setup.lane_index,)
    with training_precision(cfg):
        run.carry, metrics = setup.epoch_fn(
            run.carry, setup.data, setup.anchors, epoch_keys(setup.keys.train, epoch), *lane_args
        )
    metrics = jax.device_get(metrics)
    clock.add("compile_s" if epoch == clock.start_epoch + 1 else "train_s", time.perf_counter() - t0)

    actor = setup.algo.policy_params(run.carry.agent).actor
    slot = epoch - (cfg.epochs - setup.last_k) - 1  # position in the last-k window, if inside it
    if slot >= 0:
        run.snapshots = jax.tree.map(lambda buf, x: buf.at[slot].set(x), run.snapshots, actor)
    row = {"epoch": epoch, "metrics": {k: np.asarray(v).tolist() for k, v in metrics.items()}}
    run.history.append(row)
    run.held.append(row)
    _collect(setup, run, clock, wait=False)
    if epoch in setup.eval_epochs:
        run.group.add(epoch, actor)
    if run.group.full_at(epoch):
        _score_group(setup, run, clock)
    _write_ready(run)
    return metrics


def _score_group(setup: Setup, run: RunState, clock: RunClock) -> None:
    """Evaluate the pending curve group (in the background if the evaluator is asynchronous)."""
    group = run.group
    actors = jax.tree.map(lambda b: b[: len(group.epochs)], group.buffer)
    epochs, group.epochs = group.epochs, []
    _submit(setup, run, clock, epochs, actors)


def _submit(setup: Setup, run: RunState, clock: RunClock, epochs: list[int], actors) -> None:
    """Start the evaluation of the curve snapshots ``actors`` [n, S] of ``epochs``, after the one in flight
    (one at a time); a synchronous evaluator's is done, its rows scored, on return."""
    _collect(setup, run, clock, wait=True)
    # MJX: the group's whole size (one compiled shape; spare slots are free at this batch). CPU: cost grows
    # with episodes, so only the pending slots.
    n = run.group.size if setup.run_eval.backend == "mjx" else len(epochs)
    padded = jax.tree.map(lambda x: jnp.concatenate([x, jnp.zeros((n - x.shape[0],) + x.shape[1:], x.dtype)]), actors)
    stacked = curve.stacked_policy(padded, setup.algo.policy_params(run.carry.agent))
    keys = curve.eval_keys(setup.keys.eval, epochs, n, setup.keys.global_seeds)
    t0 = time.perf_counter()
    run.inflight = curve.InFlight(epochs, actors, setup.run_eval.submit(stacked, keys))
    clock.add("eval_wait_s", time.perf_counter() - t0)
    if not setup.run_eval.asynchronous:
        _collect(setup, run, clock, wait=True)


def _collect(setup: Setup, run: RunState, clock: RunClock, wait: bool) -> None:
    """Fill in the scores of the group in flight, once its evaluation is done (``wait``: waiting for it)."""
    f = run.inflight
    if f is None or not (wait or f.future.done()):
        return
    t0 = time.perf_counter()
    returns, scores, lengths, seconds = f.future.result()  # [n, S, E]; re-raises the evaluation's error
    clock.add("eval_wait_s", time.perf_counter() - t0)
    clock.add("eval_s", seconds)
    clock.longest_eval_s = max(clock.longest_eval_s, seconds)
    slot = {e: j for j, e in enumerate(f.epochs)}
    for row in run.held:
        if row["epoch"] in slot:
            row["score"] = scores[slot[row["epoch"]]].mean(-1).tolist()
            row["return"] = returns[slot[row["epoch"]]].mean(-1).tolist()
            # a score alone cannot tell a hopper that stands to the time limit from one that runs and falls
            row["length"] = lengths[slot[row["epoch"]]].mean(-1).tolist()
    run.inflight = None


def _inflight_left(run: RunState, clock: RunClock) -> float:
    """At most how long the evaluation in flight may still take: the longest of this call's so far."""
    return 0.0 if run.inflight is None else clock.longest_eval_s


def _write_ready(run: RunState) -> None:
    """The held rows go to the logs, in order, up to the first that waits for its curve group's scores."""
    assert run.logger is not None  # set by _restore
    waiting = set(run.group.epochs) | set(run.inflight.epochs if run.inflight is not None else ())
    while run.held and run.held[0]["epoch"] not in waiting:
        run.logger.write(run.held.pop(0))


def _save(setup: Setup, run: RunState, clock: RunClock, epoch: int) -> None:
    """A step checkpoint; the curve snapshots still to be scored (a group in flight first) go in as pending."""
    buffer = model_buffer.save_format(run.carry.rollouts, run.carry.buffer)
    filling = jax.tree.map(lambda b: b[: len(run.group.epochs)], run.group.buffer)
    inflight = run.inflight
    pending = (
        filling if inflight is None else jax.tree.map(lambda a, b: jnp.concatenate([a, b]), inflight.actors, filling)
    )
    in_flight_epochs = [] if inflight is None else inflight.epochs
    tree = resume.checkpoint_tree(
        run.carry,
        run.snapshots,
        pending,
        resume.filled_snapshots(setup.cfg, epoch),
        len(in_flight_epochs) + len(run.group.epochs),
        rows=buffer.get("format", "rows") == "rows",
    )
    meta = {
        "epoch": epoch,
        "history": run.history,
        "pending_evals": in_flight_epochs + run.group.epochs,
        "inflight_evals": len(in_flight_epochs),
        "cost": clock.run_cost(epoch),
    }
    if buffer:
        meta |= {"model_buffer": buffer, "inexact_resumes": run.inexact_resumes}
    t0 = time.perf_counter()
    setup.store.save(epoch, tree, meta)
    clock.add("save_s", time.perf_counter() - t0)


def _show(bar, metrics: dict, history: list[dict]) -> None:
    bar.update(1)
    post = {"loss": f"{headline(metrics):.3g}"}
    scored = [h for h in history if "score" in h]
    if scored:
        post["score"] = f"{np.mean(scored[-1]['score']):.1f}"
    bar.set_postfix(post)


def _finish(setup: Setup, run: RunState, clock: RunClock) -> dict[str, Any]:
    """The paper's metric (the last k epochs' policies, evaluated together in one call), CORL's "best",
    summary.json and the plot."""
    cfg, last_k = setup.cfg, setup.last_k
    _collect(setup, run, clock, wait=True)  # a resumed run's last curve group may be in flight
    _write_ready(run)
    t0 = time.perf_counter()
    # MJX: in the curve groups' compiled shape when the window fits (spare slots are free at this batch,
    # and a second shape would compile the evaluator again); a snapshot's score does not depend on it.
    n = last_k
    if setup.run_eval.backend == "mjx" and run.group.size > last_k:
        n = run.group.size
    actors = jax.tree.map(
        lambda b: jnp.concatenate([b, jnp.zeros((n - last_k,) + b.shape[1:], b.dtype)]), run.snapshots
    )
    stacked = curve.stacked_policy(actors, setup.algo.policy_params(run.carry.agent))
    window = list(range(cfg.epochs - last_k + 1, cfg.epochs + 1))
    _, scores, _ = setup.run_eval(stacked, curve.eval_keys(setup.keys.eval, window, n, setup.keys.global_seeds))
    last_scores = scores[:last_k]  # [K, S, E]
    clock.add("eval_s", time.perf_counter() - t0)
    clock.add("eval_wait_s", time.perf_counter() - t0)
    per_seed = last_scores.mean(axis=(0, 2))
    # CORL's "best": each seed's maximum over every evaluation (curve and last k), then the seed mean.
    every_eval = [h["score"] for h in run.history if h.get("score") is not None] + list(last_scores.mean(axis=2))
    best_per_seed = np.max(np.asarray(every_eval, np.float64), axis=0)
    summary = {
        "complete": True,
        "algo": cfg.algo,
        "cocoa": cfg.cocoa,
        "task": cfg.task,
        "num_seeds": cfg.num_seeds,
        "epochs": cfg.epochs,
        "steps_per_epoch": cfg.steps_per_epoch,
        "last_k": last_k,
        "last_k_score_per_seed": per_seed.tolist(),
        "last_k_score_mean": float(per_seed.mean()),
        "last_k_score_std": float(per_seed.std()),
        "last_k_score_per_epoch": last_scores.mean(axis=2).tolist(),  # [K, S]
        "best_score_per_seed": best_per_seed.tolist(),
        "best_score_mean": float(best_per_seed.mean()),
        "best_score_std": float(best_per_seed.std()),
        "data": setup.record["data"],
        **({"inexact_resumes": run.inexact_resumes} if run.inexact_resumes else {}),
        **clock.summary(cfg.epochs, cfg.steps_per_epoch),
        "workdir": str(setup.workdir),
    }
    if setup.lane_index is not None:
        summary |= {"num_lanes": cfg.num_lanes, "cells": lanes.cell_summaries(summary, setup.layout, cfg)}
    atomic_write_json(setup.workdir / "summary.json", summary)
    plot_learning_curves(run.history, summary, setup.workdir / "learning_curve.png")
    return summary
