"""A dataset's statistics beside D4RL v2's published ones, as a markdown table.

    python -m experiments.dataset_report --task=hopper-medium-v2 [--dataset=FILE | --size=N] [--out=report.json]

``--dataset`` reads that D4RL-layout file; otherwise the library's dataset for the task is used
(``cocoa_jax.datagen.registry.get_dataset``: a real D4RL file if one is found, else ours, generated on first
use; ``--generator_version`` picks an earlier recipe). ``--task=all`` reports all 15 tasks of
``cocoa_jax.data.d4rl_targets.TARGETS``. The exit status is 1 if any checked row fails. D4RL's numbers:
Fu et al. 2020, Farama-Foundation/D4RL.

The JSON (``--out``) carries the command, commit and machine. Its one-table summary goes into a document
between ``<!-- dataset-report:begin -->`` and ``<!-- dataset-report:end -->``:

    python -m experiments.dataset_report --render=benchmarks/datasets/d4rl_match.json --doc=DATASETS.md [--check]
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import pathlib

from absl import app, flags

FLAGS = flags.FLAGS
flags.DEFINE_string(
    "task", None, "Task name such as hopper-medium-v2, a comma-separated list, or 'all' for the 15 D4RL v2 tasks."
)
flags.DEFINE_string("dataset", None, "D4RL-layout HDF5 file to report on (default: the library's dataset).")
flags.DEFINE_integer("size", None, "Transitions of the library's generated dataset (default: its full size).")
flags.DEFINE_string("out", None, "Write the report as JSON here (optional).")
flags.DEFINE_string("generator_version", None, "An earlier recipe of the library's datasets (default: current).")
flags.DEFINE_string(
    "render",
    None,
    "Instead of measuring: the summary table of this --out JSON; of several (comma-separated), a later "
    "file's tasks replace the earlier ones' rows, and the table says which rows came from which",
)
flags.DEFINE_string("doc", None, "With --render: write the table into this document's dataset-report block.")
flags.DEFINE_bool("check", False, "With --render and --doc: exit 1 if the document's block differs.")

BEGIN, END = "<!-- dataset-report:begin -->", "<!-- dataset-report:end -->"
SUMMARY_STATS = {  # column -> the comparison row it shows
    "normalised return": "normalised return mean",
    "complete episodes": "complete episodes",
    "mean length": "mean episode length",
    "transitions": "transitions",
    "normalised return std": "normalised return std",  # shown, not checked
    "best episode": "normalised best episode",  # shown, not checked (reports before it existed: —)
}


def _fmt(x: float) -> str:
    if math.isnan(x):
        return "n/a"
    return f"{x:,.0f}" if float(x).is_integer() else f"{x:,.2f}"


def markdown_table(rows) -> str:
    lines = ["| statistic | ours | D4RL v2 | tolerance | pass/fail |", "|---|---|---|---|---|"]
    for r in rows:
        verdict = "—" if r.passed is None else ("pass" if r.passed else "FAIL")
        lines.append(f"| {r.statistic} | {_fmt(r.ours)} | {_fmt(r.d4rl)} | {r.tolerance or '—'} | {verdict} |")
    return "\n".join(lines)


def _dataset_path(task: str) -> tuple[pathlib.Path, str]:
    if FLAGS.dataset is not None:
        path = pathlib.Path(FLAGS.dataset).expanduser()
        if not path.is_file():
            raise app.UsageError(f"--dataset={FLAGS.dataset}: no such file (expected a D4RL-layout HDF5 file)")
        return path, f"file {path}"
    from cocoa_jax.datagen.registry import default_workers, get_dataset

    return get_dataset(
        task, size=FLAGS.size, workers=default_workers(FLAGS.size), generator_version=FLAGS.generator_version
    )


def report_task(task: str) -> dict:
    """Statistics, comparison rows and a printed table for one task."""
    from cocoa_jax.data import load_task
    from cocoa_jax.data.d4rl_targets import compare, dataset_statistics, get_target

    target = get_target(task)
    path, source = _dataset_path(task)
    source = source.replace(str(path), path.name)  # the report travels; the machine's folders do not
    raw = load_task(task, path=path)
    stats = dataset_statistics(raw, env=target.env)
    rows = compare(stats, target)
    approx = f" (D4RL values partly derived: {', '.join(target.approximate_fields)})" if target.approximate else ""
    print(f"\n## {task}: {source}{approx}\n")
    print(markdown_table(rows))
    print(f"\nepisode length std (no D4RL value published): {_fmt(stats['episode_length_std'])}")
    return {
        "task": task,
        "source": source,
        "statistics": stats,
        "target": dataclasses.asdict(target),
        "approximate": target.approximate,
        "rows": [dataclasses.asdict(r) for r in rows],
        "passed": all(r.passed is not False for r in rows),
    }


def _tasks() -> list[str]:
    from cocoa_jax.data.d4rl_targets import TARGETS, get_target

    tasks = list(TARGETS) if FLAGS.task == "all" else FLAGS.task.split(",")
    for task in tasks:
        get_target(task)  # an unknown task fails here, before any generation
    if FLAGS.dataset is not None and len(tasks) > 1:
        raise app.UsageError(f"--dataset names one file: use it with a single --task, not --task={FLAGS.task}")
    return tasks


def _report_or_skip(task: str) -> dict:
    from cocoa_jax.behavior.policy_io import PolicyNotShippedError

    try:
        return report_task(task)
    except PolicyNotShippedError as e:
        # with --task=all one missing behaviour policy should not hide the other tasks' reports
        print(f"\n## {task}: skipped ({e})")
        return {"task": task, "skipped": str(e), "passed": None}


def _cell(row: dict | None) -> str:
    if row is None:
        return "—"
    mark = {True: "", False: " ✗", None: ""}[row["passed"]]
    return f"{_fmt(row['ours'])} / {_fmt(row['d4rl'])}{mark}"


def _provenance(meta: dict) -> str:
    return (
        f"`{meta['command']}` at commit `{meta['commit']}` ({meta['machine']}, generator version "
        f"`{meta['generator_version']}`)"
    )


def summary_table(docs: list[dict]) -> str:
    """One row per task: ours / D4RL's for each statistic (✗: outside its tolerance), and the verdict. Of
    several report documents, a later one's tasks replace the earlier ones' rows; rows in D4RL's task order."""
    from cocoa_jax.data.d4rl_targets import TARGETS

    reports, source = {}, {}
    for i, doc in enumerate(docs):
        for r in doc["reports"]:
            reports[r["task"]], source[r["task"]] = r, i
    order = {t: j for j, t in enumerate(TARGETS)}  # D4RL's tasks in their usual order, whichever file holds them
    reports = dict(sorted(reports.items(), key=lambda kv: order.get(kv[0], len(order))))
    origin = _provenance(docs[0]["meta"])
    for i, doc in enumerate(docs[1:], start=1):
        tasks = ", ".join(t for t, s in source.items() if s == i)
        origin += f"; the rows of {tasks} from {_provenance(doc['meta'])}"
    lines = [
        f"{origin}. Each cell: ours / D4RL v2's; ✗ marks a statistic outside its "
        "tolerance (return ±3 points, ±5 for medium-replay and medium-expert; episodes, mean length and "
        "medium-replay size ±20 %); the return std and the best episode (normalised points) are shown, not checked.",
        "",
        "| task | " + " | ".join(SUMMARY_STATS) + " | verdict |",
        "|---" * (len(SUMMARY_STATS) + 2) + "|",
    ]
    for r in reports.values():
        if "skipped" in r:
            lines.append(f"| {r['task']} |" + " |" * len(SUMMARY_STATS) + " skipped |")
            continue
        by_name = {row["statistic"]: row for row in r["rows"]}
        cells = [_cell(by_name.get(name)) for name in SUMMARY_STATS.values()]
        lines.append(f"| {r['task']} | " + " | ".join(cells) + f" | {'pass' if r['passed'] else 'FAIL'} |")
    return "\n".join(lines)


def render_into(doc_path: pathlib.Path, table: str, check: bool) -> int:
    text = doc_path.read_text()
    if BEGIN not in text or END not in text:
        raise app.UsageError(f"--doc={doc_path}: no {BEGIN} ... {END} block to write the table into")
    head, rest = text.split(BEGIN, 1)
    new = f"{head}{BEGIN}\n{table}\n{END}{rest.split(END, 1)[1]}"
    if check:
        if new != text:
            print(f"{doc_path}: its dataset-report block is not the table of --render={FLAGS.render}")
            return 1
        return 0
    doc_path.write_text(new)
    return 0


def _meta() -> dict:
    import os
    import platform
    import subprocess

    from cocoa_jax.behavior.policy_io import GENERATOR_VERSION

    parts = [f"--task={FLAGS.task}"]
    parts += [f"--size={FLAGS.size}"] if FLAGS.size is not None else []
    parts += [f"--dataset={pathlib.Path(FLAGS.dataset).name}"] if FLAGS.dataset is not None else []
    parts += [f"--generator_version={FLAGS.generator_version}"] if FLAGS.generator_version else []
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True).stdout.strip()
    return {
        "command": "python -m experiments.dataset_report " + " ".join(parts),
        "commit": commit or "unknown",
        "machine": f"{platform.machine()} CPU, {os.cpu_count()} cores",
        "generator_version": FLAGS.generator_version or GENERATOR_VERSION,
    }


def main(argv):
    del argv
    logging.getLogger("absl").setLevel(logging.WARNING)
    if FLAGS.render is not None:
        table = summary_table([json.loads(pathlib.Path(f).read_text()) for f in FLAGS.render.split(",")])
        if FLAGS.doc is None:
            print(table)
            return 0
        return render_into(pathlib.Path(FLAGS.doc), table, FLAGS.check)
    if FLAGS.dataset is not None and FLAGS.size is not None:
        raise app.UsageError("--dataset and --size exclude each other: --size picks the library's generated dataset")
    try:
        tasks = _tasks()
    except ValueError as e:
        raise app.UsageError(f"--task={FLAGS.task}: {e}") from None
    reports = [_report_or_skip(t) for t in tasks]
    if FLAGS.out:
        doc = {"meta": _meta(), "reports": reports}
        pathlib.Path(FLAGS.out).write_text(json.dumps(doc, indent=2, allow_nan=True) + "\n")
        print(f"\nwrote {FLAGS.out}")
    return 1 if any(r["passed"] is False for r in reports) else 0


def cli():
    app.run(main)


if __name__ == "__main__":
    cli()
