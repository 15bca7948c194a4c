"""Learning-curve evaluation beside training or in line: one lane group trained twice on the same card.

The group is the cells of ``--algo`` alone on ``--tasks`` (one env's tasks as lanes, ``--num_seeds`` each),
evaluated in C MuJoCo. Mode "waiting" scores every curve group before training goes on (``async_eval=False``);
mode "background" scores it in a thread while the next epochs train (``async_eval=True``). Reported per mode:
training, evaluation and waiting seconds, the wall-clock, its ratio to training, and each cell's last-10
score (on a GPU the two modes' policies run on different devices, so scores agree statistically, not
bitwise; on a CPU they are equal). The program's first epoch runs once before both, so that neither mode
pays the epoch's compile. Within the background run, ``eval_s`` against ``eval_wait_s`` is the same-run
comparison: what waiting would have cost against what the run waited.

CPU check:  python -m experiments.bench_eval_overlap --tasks=hopper-medium-v2 --num_seeds=1 --epochs=4
            --steps_per_epoch=5 --batch_size=16 --eval_every=2 --eval_episodes=1 --last_k=1 --dataset_size=3000
            --workdir=/tmp/overlap
GPU:        python -m experiments.bench_eval_overlap --epochs=200 --workdir=runs/overlap --out=overlap.json
"""

from __future__ import annotations

import pathlib
import shutil
import sys

from absl import app, flags

from experiments import train as train_cli  # the run flags (--num_seeds, --epochs, --eval_every, ...)

FLAGS = flags.FLAGS
flags.DEFINE_list(
    "tasks",
    ["hopper-medium-v2", "hopper-medium-replay-v2", "hopper-medium-expert-v2"],
    "Tasks of one env, trained as the lanes of one program.",
)
flags.DEFINE_list(
    "modes",
    ["background", "waiting"],
    "Evaluation modes to run, in this order (the first also pays the one-off costs the warm-up leaves: "
    "imports, the first save).",
)
flags.DEFINE_string("out", None, "Write the rows as JSON here (optional).")

MODES = {"waiting": False, "background": True}


def warm_up(base: dict, group: list, workdir: pathlib.Path) -> None:
    """The program's first epoch, so that neither mode pays the process's largest one-off costs (the
    backend's start, the epoch's compile, which the process keeps); the evaluator's are small beside them."""
    from cocoa_jax.train import sweep
    from cocoa_jax.train.loop import train

    run_dir = workdir / "warm_up"
    shutil.rmtree(run_dir, ignore_errors=True)
    train(sweep.group_config({**base, "eval_backend": "cpu"}, group), run_dir, progress=False, stop_after=1)
    shutil.rmtree(run_dir, ignore_errors=True)


def run_mode(mode: str, base: dict, group: list, workdir: pathlib.Path) -> dict:
    """Train the group from scratch with ``mode``'s evaluation; its row."""
    from cocoa_jax.train import sweep
    from cocoa_jax.train.loop import train

    cfg = sweep.group_config({**base, "async_eval": MODES[mode], "eval_backend": "cpu"}, group)
    run_dir = workdir / mode
    shutil.rmtree(run_dir, ignore_errors=True)  # a fresh run each time: the row times the whole of it
    s = train(cfg, run_dir, progress=False)
    t = s["timings"]
    scores = [c["last_k_score_mean"] for c in s["cells"]] if "cells" in s else [s["last_k_score_mean"]]
    return {
        "mode": mode,
        "lanes": cfg.num_lanes,
        "epochs": cfg.epochs,
        "train_s": t["train_s"],
        "compile_s": t["compile_s"],
        "eval_s": t["eval_s"],
        "eval_wait_s": t["eval_wait_s"],
        "wall_s": s["wall_s"],
        "wall_over_train": s["wall_s"] / t["train_s"] if t["train_s"] else None,
        "updates_per_s_per_lane": s["updates_per_s_per_seed"],
        "last_k_score_per_cell": scores,
    }


def table(rows: list[dict], tasks: list[str]) -> str:
    lines = [
        "| mode | lanes | epochs | train s | eval s | waited s | wall s | wall / train | updates/s per lane | "
        + " | ".join(f"last-10, {t}" for t in tasks)
        + " |",
        "|---" * (9 + len(tasks)) + "|",
    ]
    for r in rows:
        ratio = "-" if r["wall_over_train"] is None else f"{r['wall_over_train']:.2f}"
        lines.append(
            f"| {r['mode']} | {r['lanes']} | {r['epochs']} | {r['train_s']:.1f} | {r['eval_s']:.1f} | "
            f"{r['eval_wait_s']:.1f} | {r['wall_s']:.1f} | {ratio} | {r['updates_per_s_per_lane'] or 0:.0f} | "
            + " | ".join(f"{x:.1f}" for x in r["last_k_score_per_cell"])
            + " |"
        )
    return "\n".join(lines)


def main(argv):
    del argv
    if FLAGS.workdir is None:
        raise app.UsageError("--workdir is required (the two runs go under it)")
    bad = [m for m in FLAGS.modes if m not in MODES]
    if bad:
        raise app.UsageError(f"--modes={','.join(FLAGS.modes)}: expected some of {sorted(MODES)}")
    train_cli.set_up_process()
    from cocoa_jax.run_io import atomic_write_json
    from cocoa_jax.train import sweep

    todo = sweep.cells([FLAGS.algo], ["alone"], FLAGS.tasks)
    base = train_cli.run_fields()
    groups = sweep.lane_groups(base, todo)
    if len(groups) != 1:
        raise app.UsageError(f"--tasks={','.join(FLAGS.tasks)}: not one lane group (one env's tasks, please)")
    if FLAGS.dataset is not None and len(FLAGS.tasks) > 1:
        raise app.UsageError(f"--dataset names one file, but --tasks has {len(FLAGS.tasks)} tasks; give one task")
    if FLAGS.dataset is None:
        for task in FLAGS.tasks:
            train_cli.generate_dataset(task)
    made_by = sweep.provenance() | {
        "command": train_cli.command_line("experiments.bench_eval_overlap", sys.argv)
    }  # the code as it starts
    workdir = pathlib.Path(FLAGS.workdir)
    warm_up(base, groups[0], workdir)
    rows = [run_mode(m, base, groups[0], workdir) for m in FLAGS.modes]
    print(table(rows, [c.task for c in groups[0]]))
    if FLAGS.out:
        atomic_write_json(pathlib.Path(FLAGS.out), {**made_by, "tasks": [c.task for c in groups[0]], "rows": rows})
        print(f"wrote {FLAGS.out}")
    return 0


if __name__ == "__main__":
    app.run(main)
