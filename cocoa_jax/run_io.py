"""What a training run writes: orbax checkpoints, per-seed logs (JSONL, CSV, TensorBoard), the plot.

Everything is written so that a run killed at any point resumes cleanly: checkpoints are orbax's
(atomic: a step directory appears only when complete), JSON files go through a temporary file and a
rename, and on resume the per-epoch logs are cut back to the checkpoint's epoch, so a resumed run's
logs equal those of an uninterrupted run.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import os
import pathlib
import tempfile
from collections.abc import Callable
from typing import Any

import numpy as np
import orbax.checkpoint as ocp


def atomic_write_text(path: str | os.PathLike, text: str) -> None:
    """Write ``text`` through a temporary file and a rename: readers see the old file or the new one."""
    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "w") as f:
            f.write(text)
        os.replace(tmp, path)
    except BaseException:
        pathlib.Path(tmp).unlink(missing_ok=True)
        raise


def atomic_write_json(path: str | os.PathLike, obj: Any) -> None:
    atomic_write_text(path, json.dumps(obj, indent=1))


def config_diff(previous: dict, current: dict, ignore: tuple[str, ...] = ()) -> list[str]:
    """Sorted keys whose values differ between a run's saved config and the one it is resumed with."""
    return sorted(k for k in set(previous) | set(current) if k not in ignore and previous.get(k) != current.get(k))


class CheckpointStore:
    """Numbered training checkpoints (pytree + JSON metadata) and named one-off ones (e.g. models)."""

    def __init__(self, directory: str | os.PathLike, max_to_keep: int = 2, asynchronous: bool = False):
        """``asynchronous``: ``save`` returns once the tree is copied to host memory and writes it in the
        background (one save at a time); ``wait`` until it is on disk. A step appears on disk only when
        complete either way, so a run killed mid-write resumes from the step before."""
        self.directory = pathlib.Path(directory).expanduser().absolute()
        self.asynchronous = asynchronous
        options = ocp.CheckpointManagerOptions(
            max_to_keep=max_to_keep, create=True, enable_async_checkpointing=asynchronous
        )
        self._manager = ocp.CheckpointManager(self.directory / "steps", options=options)

    def save(self, step: int, tree: Any, meta: dict) -> None:
        tree = _drop_empty(tree)
        if self.asynchronous:
            import jax

            self._manager.wait_until_finished()  # the save before this one
            # copies: the next epoch donates the device buffers the background write would read, and the
            # caller goes on changing the lists and dicts of its meta
            tree, meta = jax.device_get(tree), json.loads(json.dumps(meta))
        self._manager.save(
            step, args=ocp.args.Composite(tree=ocp.args.StandardSave(tree), meta=ocp.args.JsonSave(meta)), force=True
        )
        if not self.asynchronous:
            self._manager.wait_until_finished()

    def wait(self) -> None:
        """Until the last save is on disk (a no-op for synchronous saves)."""
        self._manager.wait_until_finished()

    def latest_step(self) -> int | None:
        return self._manager.latest_step()

    def latest_meta(self) -> dict | None:
        """The JSON meta of the newest checkpoint (its tree not read); None if there is none."""
        step = self.latest_step()
        if step is None:
            return None
        return self._manager.restore(step, args=ocp.args.Composite(meta=ocp.args.JsonRestore()))["meta"]

    def restore_latest(self, template: Any | Callable[[dict], Any]) -> tuple[Any, dict] | None:
        """(tree, meta) of the newest checkpoint, shaped like ``template``; None if there is none.

        ``template`` may be a function of the checkpoint's meta, for trees whose shapes the meta
        records (e.g. buffers saved only as far as they are filled)."""
        step = self.latest_step()
        if step is None:
            return None
        if callable(template):
            meta = self.latest_meta()
            assert meta is not None  # latest_step() found a checkpoint
            template = template(meta)
        abstract = _abstract(_drop_empty(template))
        out = self._manager.restore(
            step, args=ocp.args.Composite(tree=ocp.args.StandardRestore(abstract), meta=ocp.args.JsonRestore())
        )
        return _refill_empty(template, out["tree"]), out["meta"]

    def save_named(self, name: str, tree: Any, meta: dict) -> None:
        path = self.directory / name
        with ocp.Checkpointer(ocp.CompositeCheckpointHandler()) as ckptr:
            ckptr.save(
                path,
                args=ocp.args.Composite(
                    tree=ocp.args.StandardSave(_drop_empty(tree)), meta=ocp.args.JsonSave(jsonable(meta))
                ),
                force=True,
            )

    def restore_named(self, name: str, template: Any) -> tuple[Any, dict] | None:
        path = self.directory / name
        if not path.exists():
            return None
        with ocp.Checkpointer(ocp.CompositeCheckpointHandler()) as ckptr:
            out = ckptr.restore(
                path,
                args=ocp.args.Composite(
                    tree=ocp.args.StandardRestore(_abstract(_drop_empty(template))), meta=ocp.args.JsonRestore()
                ),
            )
        return _refill_empty(template, out["tree"]), out["meta"]


def _drop_empty(tree: Any) -> Any:
    """Zero-size leaves (e.g. MJX's ``data.act`` in models without actuator state) as None: orbax
    refuses to write them, and they carry nothing but a shape, which the restore template has."""
    import jax

    return jax.tree.map(lambda x: None if np.size(x) == 0 else x, tree)


def _refill_empty(template: Any, restored: Any) -> Any:
    import jax

    it = iter(jax.tree.leaves(restored))  # the non-empty leaves, in the template's order
    flat, treedef = jax.tree.flatten(template)
    out = [np.zeros(np.shape(x), x.dtype) if np.size(x) == 0 else next(it) for x in flat]  # x may be abstract
    return jax.tree.unflatten(treedef, out)


def _abstract(template: Any) -> Any:
    """The restore target: the template's shapes and dtypes, placed where the template is, or else on
    this process's first device. Without a placement, orbax puts each array on the devices recorded
    at save time, which fails on any other machine (a GPU run's checkpoint on a CPU, a run saved
    across 4 devices on one); the trainer moves the restored state to its own placement."""
    import jax

    here = jax.sharding.SingleDeviceSharding(jax.local_devices()[0])

    def leaf(x):
        sharding = getattr(x, "sharding", None)
        return jax.ShapeDtypeStruct(np.shape(x), x.dtype, sharding=here if sharding is None else sharding)

    return jax.tree.map(leaf, template)


def jsonable(x: Any) -> Any:
    """``x`` as plain JSON types: dataclasses and mappings to dicts, arrays to lists, numpy scalars to
    Python ones; anything else JSON cannot hold (a callable, a custom object) becomes its repr."""
    if dataclasses.is_dataclass(x) and not isinstance(x, type):
        return jsonable(dataclasses.asdict(x))
    if isinstance(x, dict):
        return {str(k): jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, np.generic):
        return x.item()
    return x if isinstance(x, (int, float, str, bool, type(None))) else repr(x)


class RunLogger:
    """Per-epoch rows to ``metrics.jsonl`` (one line per epoch, per-seed lists), ``metrics.csv``
    (one line per epoch and seed) and TensorBoard (``tb/``, scalars ``seed_<i>/<name>``)."""

    def __init__(self, workdir: pathlib.Path, num_seeds: int, resume_epoch: int = 0):
        self.workdir = pathlib.Path(workdir)
        self.num_seeds = num_seeds
        self._jsonl_path = self.workdir / "metrics.jsonl"
        self._csv_path = self.workdir / "metrics.csv"
        rows = []
        if resume_epoch > 0 and self._jsonl_path.exists():
            rows = [json.loads(line) for line in self._jsonl_path.read_text().splitlines() if line.strip()]
            rows = [r for r in rows if r["epoch"] <= resume_epoch]
        # Rewrite both files from the kept rows: a resumed run's logs equal an uninterrupted run's.
        self._jsonl = open(self._jsonl_path, "w")
        self._csv = open(self._csv_path, "w", newline="")
        self._csv_writer = None
        self._tb = None
        try:
            from tensorboardX import SummaryWriter

            self._tb = SummaryWriter(str(self.workdir / "tb"), purge_step=resume_epoch + 1 if resume_epoch else None)
        except ImportError:  # TensorBoard output is optional; JSONL and CSV are always written
            self._tb = None
        for r in rows:
            self._write_files(r)

    def _flat(self, row: dict, seed: int) -> dict[str, Any]:
        out = {"epoch": row["epoch"], "seed": seed}
        out.update({k: v[seed] for k, v in row["metrics"].items()})
        for key in ("score", "return", "length"):
            out[key] = row[key][seed] if key in row else ""
        return out

    def _write_files(self, row: dict) -> None:
        self._jsonl.write(json.dumps(row) + "\n")
        self._jsonl.flush()
        flats = [self._flat(row, s) for s in range(self.num_seeds)]
        if self._csv_writer is None:
            self._csv_writer = csv.DictWriter(self._csv, fieldnames=list(flats[0]))
            self._csv_writer.writeheader()
        self._csv_writer.writerows(flats)
        self._csv.flush()

    def write(self, row: dict) -> None:
        self._write_files(row)
        if self._tb is not None:
            for s, flat in enumerate(self._flat(row, s) for s in range(self.num_seeds)):
                for k, v in flat.items():
                    if k not in ("epoch", "seed") and v != "":
                        self._tb.add_scalar(f"seed_{s}/{k}", float(v), row["epoch"])

    def close(self) -> None:
        self._jsonl.close()
        self._csv.close()
        if self._tb is not None:
            self._tb.close()


def plot_learning_curves(history: list[dict], summary: dict, path: pathlib.Path) -> pathlib.Path | None:
    """Normalised score per seed over epochs, with the final last-k window; PNG."""
    try:  # a Figure of its own on the Agg canvas: the process's backend (e.g. a notebook's inline) stays
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure
    except ImportError:
        return None
    fig = Figure(figsize=(6, 4))
    FigureCanvasAgg(fig)
    ax = fig.subplots()
    scored = [h for h in history if "score" in h]
    k = summary["last_k"]
    window = np.asarray(summary["last_k_score_per_epoch"])  # [K, S]
    window_epochs = np.arange(summary["epochs"] - k + 1, summary["epochs"] + 1)
    for s in range(summary["num_seeds"]):
        xs = [h["epoch"] for h in scored] + window_epochs.tolist()
        ys = [h["score"][s] for h in scored] + window[:, s].tolist()
        ax.plot(xs, ys, marker=".", lw=1, label=f"seed {s}")
    ax.axvspan(
        window_epochs[0] - 0.5,
        window_epochs[-1] + 0.5,
        color="grey",
        alpha=0.15,
        label=f"last {k}: {summary['last_k_score_mean']:.1f} ± {summary['last_k_score_std']:.1f}",
    )
    ax.set_xlabel("epoch")
    ax.set_ylabel("D4RL-normalised score")
    name = f"{summary['algo']}{'+COCOA' if summary['cocoa'] else ''} on {summary['task']}"
    ax.set_title(name)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    return path
