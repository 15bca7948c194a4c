"""The frozen models a run trains against: fit, restore or reuse them, and the dataset's anchors.

+COCOA: the forward and reverse dynamics ensembles and the anchor seeker (``cocoa_jax.cocoa.pipeline``);
a model-based algorithm alone (MOPO, MOBILE): the forward ensemble only, the same one its +COCOA run
fits (it rolls out in the ensemble the anchors use). They are fitted once per run, saved as the named checkpoint
``cocoa_models``, and restored from there when the run resumes; each finished ensemble is saved on the way
(``cocoa_stage_*``), so a run killed during the fit resumes after it. The models depend on the data, the
pipeline config, the run seed and the seed index, not on the algorithm,
so another run's can be reused (``cocoa_models_from``).
"""

from __future__ import annotations

import functools
import json
import logging
import pathlib
import shutil
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np

from cocoa_jax import algos
from cocoa_jax import data as data_lib
from cocoa_jax.cocoa.anchor_seeker import SeekerConfig
from cocoa_jax.cocoa.anchors import (
    AnchorConfig,
    DatasetAnchors,
    HeuristicAnchorState,
    make_anchor_fn,
    seeds_dataset_anchors,
    seeds_dataset_anchors_calls,
)
from cocoa_jax.cocoa.pipeline import ENSEMBLE_STAGES, cocoa_state_template, fit_cocoa
from cocoa_jax.run_io import CheckpointStore, config_diff
from cocoa_jax.train.config import TrainConfig
from cocoa_jax.train.dataset import fingerprint
from cocoa_jax.train.progress import progress_bar

log = logging.getLogger(__name__)

COCOA_STAGE_PREFIX = "cocoa_stage_"
# Named checkpoints of a run besides its steps: the frozen COCOA models, and the ensembles finished on
# the way to them (kept only until the models are saved).
NAMED_CHECKPOINTS = ("cocoa_models",) + tuple(COCOA_STAGE_PREFIX + stage for stage in ENSEMBLE_STAGES)


@functools.lru_cache(maxsize=16)
def run_algorithm(
    name: str,
    obs_dim: int,
    act_dim: int,
    config: algos.AlgoConfig,
    seeker: SeekerConfig | None = None,
    anchor_mode: str = "rollout",
) -> algos.Algorithm:
    """One Algorithm (and so one set of compiled programs) per configuration and process.

    ``seeker``: for +COCOA, the anchor seeker the pipeline trains (its network must match the fitted
    parameters); None: alone. ``anchor_mode="heuristic"``: +COCOA's ablation without anchor seeking (its
    frozen state is a pool of dataset states, :func:`heuristic_pools`)."""
    if config.cocoa and anchor_mode == "heuristic":
        anchor_fn = make_anchor_fn(AnchorConfig(mode="heuristic"))
    else:
        anchor_fn = None if seeker is None else algos.default_anchor_fn(config, act_dim, seeker=seeker.network(act_dim))
    return algos.make_algorithm(name, obs_dim, act_dim, config=config, anchor_fn=anchor_fn)


HEURISTIC_POOL = 50_000  # dataset states per seed that heuristic anchors draw their candidates and deltas from


def heuristic_pools(observations: np.ndarray, starts, sizes, keys: jax.Array, pool: int = HEURISTIC_POOL):
    """``HeuristicAnchorState`` per (task, seed) slot, task-major: each seed's fixed random subset of
    ``min(pool, smallest task)`` distinct states of its task (``keys`` [S]: the seeds' COCOA keys). The paper
    draws the N = 30 candidates and delta states of each call from the whole dataset; a subset of 50,000
    keeps the snapshots' frozen state small (it travels with every evaluated actor) and, at 30 draws a
    call, is statistically the same pool."""
    n = int(min(pool, *sizes))
    per_slot = []
    for start, size in zip(starts, sizes, strict=True):
        rows = jnp.asarray(observations[int(start) : int(start + size)])
        pick = jax.vmap(lambda k, size=int(size): jax.random.choice(k, size, (n,), replace=False))(keys)
        per_slot.append(rows[pick])
    return HeuristicAnchorState(pool=jnp.concatenate(per_slot))


class StageCheckpoints:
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


def cocoa_models(
    cfg: TrainConfig,
    raw: data_lib.RawDataset,
    keys: jax.Array,
    store: CheckpointStore,
    progress: bool,
    stop_before: Callable[[str, float], bool] | None = None,
):
    """``(CocoaState [S], info)``: restored, reused from ``cfg.cocoa_models_from``, or fitted and saved.

    Once the models are saved, the stage checkpoints go: the forward ensemble is in the models, and the
    reverse ensemble is only needed to make the seeker (keeping it would double what a run carries
    between machines). ``stop_before(stage, longest_stage_s)`` may stop the fit before an ensemble
    (``FitInterrupted``)."""
    stored = data_lib.qlearning_dataset(raw, "stored_next")
    arrays = {
        "observations": stored.observations,
        "actions": stored.actions,
        "next_observations": stored.next_observations,
        "rewards": stored.rewards,
    }
    template = cocoa_state_template(
        cfg.cocoa_pipeline,
        stored.observations.shape[1],
        stored.actions.shape[1],
        cfg.num_seeds,
        forward_only=not cfg.cocoa,
    )
    cached = store.restore_named("cocoa_models", template)
    if cached is not None:
        return cached
    data_sha = fingerprint(arrays)
    stages = StageCheckpoints(store)
    if cfg.cocoa_models_from is not None:
        state, info = reuse_cocoa_models(cfg, stored, data_sha)
    else:
        state, info = fit_cocoa(
            arrays,
            keys,
            cfg.num_seeds,
            cfg.cocoa_pipeline,
            progress=progress,
            cache=stages,
            stop_before=stop_before,
            forward_only=not cfg.cocoa,
        )
        info = {**info, "data_sha256": data_sha, "global_seeds": _global_seeds(cfg)}
    store.save_named("cocoa_models", state, info)
    stages.clear()  # also those of a fit begun before the run was resumed with --cocoa_models_from
    return state, info


def _global_seeds(cfg: TrainConfig) -> list[int]:
    return list(range(cfg.first_seed, cfg.first_seed + cfg.num_seeds))


def _source_run(cfg: TrainConfig) -> tuple[str, dict, CheckpointStore]:
    """(where, its TrainConfig record, its checkpoints) of ``cocoa_models_from``, checked to hold models
    fitted under this run's seed and pipeline config: a +COCOA run's, or for a run that needs only the
    forward ensemble, also a model-based run's."""
    assert cfg.cocoa_models_from is not None
    src = pathlib.Path(cfg.cocoa_models_from).expanduser()
    where = f"cocoa_models_from={str(src)!r}"
    config_path = src / "config.json"
    if not config_path.exists():
        raise ValueError(f"{where}: no {config_path}; expected the directory of a +COCOA training run")
    src_train = json.loads(config_path.read_text()).get("train", {})
    src_store = CheckpointStore(src / "checkpoints")
    if not (src_store.directory / "cocoa_models").exists():
        raise ValueError(f"{where}: that run has no fitted models (was it a +COCOA or model-based run past its start?)")
    if cfg.cocoa and not src_train.get("cocoa"):
        raise ValueError(f"{where}: that run fitted only a forward ensemble; +COCOA needs a +COCOA run's models")
    record = cfg.record()
    diff = config_diff(
        {k: src_train.get(k) for k in ("seed", "cocoa_pipeline")},
        {k: record[k] for k in ("seed", "cocoa_pipeline")},
    )
    if diff:
        raise ValueError(f"{where}: its models were fitted with another {diff}; they would not be this run's")
    return where, src_train, src_store


def reuse_cocoa_models(cfg: TrainConfig, stored: data_lib.Transitions, data_sha: str):
    """The models another run fitted, for this run's seeds, after checking they are the ones it would fit."""
    where, src_train, src_store = _source_run(cfg)
    src_seeds = list(range(src_train["first_seed"], src_train["first_seed"] + src_train["num_seeds"]))
    wanted = _global_seeds(cfg)
    missing = sorted(set(wanted) - set(src_seeds))
    if missing:
        raise ValueError(f"{where}: holds the models of seeds {src_seeds}, not of {missing}")
    template = cocoa_state_template(
        cfg.cocoa_pipeline,
        stored.observations.shape[1],
        stored.actions.shape[1],
        len(src_seeds),
        forward_only=not src_train.get("cocoa"),
    )
    try:
        restored = src_store.restore_named("cocoa_models", template)
    except (ValueError, KeyError) as e:  # other observation/action widths: other data
        raise ValueError(f"{where}: its models do not fit this run's data ({type(e).__name__}: {e})") from None
    assert restored is not None  # _source_run checked that the checkpoint exists
    tree, info = restored
    if info.get("data_sha256") != data_sha:
        raise ValueError(
            f"{where}: its models were fitted on other data (sha256 {str(info.get('data_sha256'))[:12]}… "
            f"against this run's {data_sha[:12]}…); pass the same --dataset/--task"
        )
    idx = np.asarray([src_seeds.index(g) for g in wanted])
    tree = jax.tree.map(lambda x: x[idx], tree)
    if not cfg.cocoa:  # alone: the forward ensemble only
        tree = tree.replace(seeker_params=None)
    log.info("COCOA models of seeds %s reused from %s", wanted, cfg.cocoa_models_from)
    assert cfg.cocoa_models_from is not None
    return tree, {**info, "global_seeds": wanted, "reused_from": str(pathlib.Path(cfg.cocoa_models_from).expanduser())}


def dataset_anchors(anchor_fn, cocoa_state, data: data_lib.Batch, progress: bool) -> DatasetAnchors:
    """Every seed's anchors of the dataset's s and s', with a bar: minutes on a small CPU for 1M rows."""
    n_calls = 2 * seeds_dataset_anchors_calls(data.observations.shape[0])
    bar = progress_bar(progress, n_calls, 0, "anchors", unit="chunk")
    anchors = seeds_dataset_anchors(
        anchor_fn,
        cocoa_state,
        data.observations,
        data.next_observations,
        on_chunk=None if bar is None else lambda: bar.update(1),
    )
    if bar is not None:
        bar.close()
    return anchors
