"""Train a study of cells (algorithm × variant × task) one after another; rerun the command to resume.

    python -m experiments.sweep --algos=iql,mopo --variants=alone,cocoa --tasks=d4rl12 --num_seeds=4 \
        --workdir=studies/table1 [--lanes] [--grid=penalty_coef=0.5:2.5] [--time_budget_s=3000]

Every training flag of ``experiments.train`` applies to each cell (epochs, evaluation, precision, ...);
``--algo``, ``--cocoa``, ``--task`` and the algorithm-specific overrides do not. Finished cells are written
to ``<workdir>/results/<algo>-<variant>-<task>/`` and skipped on a restart; an interrupted cell resumes from
its checkpoint in ``<workdir>/runs/``. ``python -m experiments.paper_table --results=<workdir>/results``
makes the tables.
"""

from __future__ import annotations

import sys

from absl import app, flags

from experiments import train as train_cli

FLAGS = flags.FLAGS
flags.DEFINE_list("algos", ["iql"], "Algorithms of the study.")
flags.DEFINE_list(
    "variants",
    ["alone", "cocoa"],
    "'alone', 'cocoa' and/or 'cocoa_heuristic' (+COCOA without anchor seeking, the paper's ablation).",
)
flags.DEFINE_list("tasks", ["hopper-medium-v2"], "Task names, or 'd4rl12' for COCOA's 12 Gym-MuJoCo tasks.")
flags.DEFINE_bool(
    "lanes",
    False,
    "Train the cells one program can hold (same algorithm, variant and env; tasks and the algorithm's lane "
    "fields may differ) side by side as lanes of one program; each cell's result equals its run alone.",
)
flags.DEFINE_list(
    "grid",
    [],
    "Hyperparameter grid, FIELD=V1:V2:... per algorithm config field (e.g. penalty_coef=0.5:1.0:2.5): one "
    "cell per combination, named ...-FIELD=V.",
)


def _tasks() -> list[str]:
    from cocoa_jax.train import sweep

    out: list[str] = []
    for t in FLAGS.tasks:
        out += list(sweep.D4RL12) if t == "d4rl12" else [t]
    return out


def _grid() -> dict[str, list]:
    import ast

    grid: dict[str, list] = {}
    for item in FLAGS.grid:
        field, sep, values = item.partition("=")
        if not sep or not field or not values:
            raise app.UsageError(f"--grid={item!r}: expected FIELD=V1:V2:..., e.g. penalty_coef=0.5:1.0")
        try:
            grid[field] = [ast.literal_eval(v) for v in values.split(":")]
        except (ValueError, SyntaxError):
            raise app.UsageError(f"--grid={item!r}: the values must be numbers (or Python literals)") from None
    return grid


def main(argv):
    del argv
    if FLAGS.workdir is None:
        raise app.UsageError("--workdir is required (the study's directory)")
    tasks = _tasks()
    if FLAGS.dataset is not None and len(tasks) > 1:
        raise app.UsageError(f"--dataset names one file, but --tasks has {len(tasks)} tasks; give one task")
    train_cli.set_up_process()
    from cocoa_jax.data import DatasetError
    from cocoa_jax.train import sweep

    try:
        todo = sweep.cells(FLAGS.algos, FLAGS.variants, tasks, grid=_grid())
        base = train_cli.run_fields()
        if FLAGS.dataset is None:
            for task in tasks:
                train_cli.generate_dataset(task)
        out = sweep.run_sweep(
            base,
            todo,
            FLAGS.workdir,
            time_budget_s=FLAGS.time_budget_s,
            lanes=FLAGS.lanes,
            command=train_cli.command_line("experiments.sweep", sys.argv),
        )
    except DatasetError as e:  # a bad or mismatched dataset: the message names file, key and expectation
        raise SystemExit(f"error: {e}") from None
    except ValueError as e:
        raise app.UsageError(str(e)) from None
    print(f"done now: {len(out.done)}, done before: {len(out.skipped)}, left: {len(out.left)}")
    if out.stopped:
        print(f"stopped in {out.stopped}; rerun the same command to resume")
    for name in out.left:
        print(f"  left: {name}")


if __name__ == "__main__":
    app.run(main)
