"""A run directory's checkpoint layout and the checks that a resumed run is the run that was started.

Step checkpoints hold ``{"states": agent [S] (without the frozen COCOA models, saved once apart as
"cocoa_models"), "buffer": model rows [S] (algorithms with rollouts, unless the record replaces them),
"rollouts": the record of the last rollouts [S] (``model_buffer_checkpoint="replay"``), "snapshots": the
last-k actors taken so far [k', S], "curve": the pending learning-curve group [g, S]}`` and a JSON meta
(epoch, log rows, pending curve epochs, the run's cost so far, ``model_buffer``: "rows" or "replay" and
for replay, the rows' fingerprint). The two actor buffers are saved only as far as they are filled, so a run stopped
between curve groups is at its smallest.
"""

from __future__ import annotations

import json
import pathlib
from typing import Any

import jax

from cocoa_jax.run_io import CheckpointStore, atomic_write_json, config_diff
from cocoa_jax.train.config import TrainConfig
from cocoa_jax.train.models import NAMED_CHECKPOINTS

# TrainConfig fields a resumed run may change: they do not touch the results.
RESUME_FREE_FIELDS = ("checkpoint_every", "shard_seeds", "cocoa_models_from")  # models: saved at the start


def check_resume_config(cfg: TrainConfig, workdir: pathlib.Path, store: CheckpointStore, data_sha256: str) -> None:
    """Refuse to resume ``workdir`` under another config or other data (before orbax meets mismatched shapes).

    A fresh run writes its TrainConfig and its data's sha256 to config.json at once, so even the COCOA
    models and ensembles saved before the first epoch are guarded."""
    config_path = workdir / "config.json"
    current = cfg.record()
    named = NAMED_CHECKPOINTS + ("tasks",)  # several cells: each task's models under checkpoints/tasks/
    started = store.latest_step() is not None or any((store.directory / name).exists() for name in named)
    if not started:
        atomic_write_json(config_path, {"train": current, "data": {"sha256": data_sha256}})
        return
    if not config_path.exists():
        raise ValueError(
            f"{config_path}: missing, but {store.directory} holds checkpoints; cannot tell "
            f"which config they belong to (train into a new directory)"
        )
    saved = json.loads(config_path.read_text())
    diff = config_diff(saved.get("train", {}), current, ignore=RESUME_FREE_FIELDS)
    if diff:
        raise ValueError(
            f"{config_path}: the run in {workdir} was started with another TrainConfig "
            f"(differs in {diff}); resume with the same settings or train into a new directory"
        )
    started_on = saved.get("data", {}).get("sha256")
    if started_on != data_sha256:
        raise ValueError(
            f"{cfg.dataset or cfg.task}: its transitions (sha256 {data_sha256[:12]}…) are not the "
            f"ones the run in {workdir} started on ({str(started_on)[:12]}…, {config_path}); resume "
            f"with the same data or train into a new directory"
        )


def filled_snapshots(cfg: TrainConfig, epoch: int) -> int:
    """How many of the last-k snapshots are taken after ``epoch``."""
    last_k = min(cfg.last_k, cfg.epochs)
    return min(last_k, max(0, epoch - (cfg.epochs - last_k)))


def checkpoint_tree(carry, snapshots, curve, n_snapshots: int, n_curve: int, rows: bool = True) -> dict[str, Any]:
    """What a step checkpoint holds (see the module docstring); ``rows``: the model buffer's rows, not only
    the record of its rollouts."""
    tree = {
        "states": carry.agent.replace(cocoa=None),
        "snapshots": jax.tree.map(lambda b: b[:n_snapshots], snapshots),
        "curve": jax.tree.map(lambda b: b[:n_curve], curve),
    }
    if carry.buffer is not None and (rows or carry.rollouts is None):
        tree["buffer"] = carry.buffer
    if carry.rollouts is not None:
        tree["rollouts"] = carry.rollouts
    return tree


def restore_template(cfg: TrainConfig, carry, snapshots, curve):
    """``meta -> shapes`` of the checkpoint that ``meta`` describes (its buffers' filled lengths)."""

    def template(meta):
        n_snapshots, n_curve = filled_snapshots(cfg, meta["epoch"]), len(meta["pending_evals"])
        rows = meta.get("model_buffer", {}).get("format", "rows") == "rows"
        return jax.eval_shape(
            lambda c, s, g: checkpoint_tree(c, s, g, n_snapshots, n_curve, rows), carry, snapshots, curve
        )

    return template
