"""COCOA's Table 1 from our runs: scores per task, +COCOA − alone with bootstrap confidence intervals,
published numbers beside ours, the anchor-seeking ablation and learning curves.

    python -m experiments.paper_table --results=results/ [--out=table.md] [--plots_dir=plots/]

A cell is one (algorithm, variant, task), or one grid point of it (a sweep's ``--grid``): a run directory
under ``--results`` holding the trainer's ``summary.json`` (and its ``metrics.jsonl`` or ``metrics.jsonl.gz``
for the curve). Where a task has grid points, Table 1 shows the cell run with the defaults if there is one,
else the grid point with the best score, marked, and a grid table lists every point. The score is the
trainer's: per seed, the mean of the last ``last_k`` epochs' evaluations; a cell is mean ± std over its
seeds. The confidence interval of +COCOA − alone resamples the seeds of each arm with replacement
(percentile bootstrap); the paper gives none. Published numbers come from
:mod:`experiments.published_scores`, marked by source. ``--plots_dir`` writes a learning-curve figure per
task with alone and +COCOA curves, linked from the page.
"""

from __future__ import annotations

import argparse
import dataclasses
import glob
import json
import os
import statistics
import sys
from pathlib import Path
from typing import Any

import numpy as np

from experiments import published_scores as pub
from experiments.results_tables import read_jsonl_text, table_lines

NAMES = {"bc": "BC", "cql": "CQL", "iql": "IQL", "mopo": "MOPO", "mobile": "MOBILE"}
VARIANTS = ("alone", "cocoa", "cocoa_heuristic")  # cocoa_heuristic: +COCOA with heuristic anchors (Table 2)
ARM_LABELS = {"alone": "alone", "cocoa": "+COCOA", "cocoa_heuristic": "w/o A.S."}
REQUIRED = ("algo", "task", "last_k_score_per_seed")


class CellError(ValueError):
    """A results file that is not a cell: names the file and the key."""


@dataclasses.dataclass(frozen=True)
class Cell:
    algo: str
    variant: str
    task: str  # without "-v2"
    scores: tuple[float, ...]  # per seed: mean of the last last_k evaluations
    source: str  # the summary's path, relative to --results
    complete: bool = True
    last_k: int | None = None
    epochs: int | None = None
    curve: tuple[tuple[int, ...], tuple[tuple[float, ...], ...]] | None = None  # epochs, per-epoch seed scores
    data_sha256: str | None = None  # of the transitions trained on (cells on different data do not compare)
    overrides: tuple[tuple[str, Any], ...] = ()  # the grid point's algorithm config fields; () = the defaults
    picked_from: int = 0  # > 0: the best of this many grid points, shown in Table 1 for the task
    provenance: tuple[str | None, str | None, str | None] = (None, None, None)  # command, commit, card
    eval_episodes: int | None = None  # per seed and evaluation

    @property
    def key(self) -> tuple[str, str, str]:
        return (self.algo, self.variant, self.task)

    @property
    def point(self) -> str:
        return ", ".join(f"{k}={v}" for k, v in self.overrides) or "defaults"

    @property
    def mean(self) -> float:
        return statistics.fmean(self.scores)

    @property
    def std(self) -> float:
        return statistics.pstdev(self.scores) if len(self.scores) > 1 else 0.0


def read_cell(path: Path, root: Path) -> Cell:
    """One cell from a run's ``summary.json`` (and ``metrics.jsonl`` beside it, if there)."""
    rel = str(path.relative_to(root))
    try:
        s = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise CellError(f"{rel}: not JSON ({e})") from e
    for key in REQUIRED:
        if key not in s:
            raise CellError(f"{rel}: key '{key}' not found (a cell needs {', '.join(REQUIRED)})")
    variant = s.get("variant", "cocoa" if s.get("cocoa") else "alone")
    if variant not in VARIANTS:
        raise CellError(f"{rel}: variant '{variant}' is not one of {VARIANTS}")
    scores = tuple(float(x) for x in s["last_k_score_per_seed"])
    if not scores:
        raise CellError(f"{rel}: 'last_k_score_per_seed' is empty")
    return Cell(
        algo=s["algo"],
        variant=variant,
        task=pub.task_key(s["task"]),
        scores=scores,
        source=rel,
        complete=bool(s.get("complete", True)),
        last_k=s.get("last_k"),
        epochs=s.get("epochs"),
        curve=_curve(path.parent / "metrics.jsonl"),
        data_sha256=(s.get("data") or {}).get("sha256"),
        overrides=_overrides(s.get("cell") or {}, rel),
        provenance=_provenance(s, path.parent / "provenance.json", rel),
        eval_episodes=_eval_episodes(s, path.parent / "config.json"),
    )


def _eval_episodes(summary: dict, config: Path) -> int | None:
    """Episodes per seed and evaluation: from a sweep's summary, else the trainer's config.json beside it."""
    train = summary.get("config")
    if train is None and config.is_file():
        train = json.loads(config.read_text()).get("train")
    n = (train or {}).get("eval_episodes")
    return None if n is None else int(n)


def _provenance(summary: dict, beside: Path, rel: str) -> tuple[str | None, str | None, str | None]:
    """What made the cell: the sweep records command, commit and card in its summary; a run trained with
    ``experiments.train`` carries them in a ``provenance.json`` beside it. The summary's keys win."""
    extra: dict = {}
    if beside.is_file():
        try:
            extra = json.loads(beside.read_text())
        except json.JSONDecodeError as e:
            raise CellError(f"{rel}: provenance.json beside it is not JSON ({e})") from e
        if not isinstance(extra, dict):
            raise CellError(f"{rel}: provenance.json beside it must be an object with command, commit, card")
    pick = {k: summary.get(k, extra.get(k)) for k in ("command", "commit", "card")}
    return pick["command"], pick["commit"], pick["card"]


def _overrides(cell: dict, rel: str) -> tuple[tuple[str, Any], ...]:
    pairs = cell.get("overrides") or ()
    if not all(isinstance(p, (list, tuple)) and len(p) == 2 and isinstance(p[0], str) for p in pairs):
        raise CellError(f"{rel}: 'cell.overrides' must be [field, value] pairs, got {pairs!r}")
    return tuple((k, v) for k, v in pairs)


def _curve(path: Path):
    """The learning curve of ``metrics.jsonl`` or, if only that is there, ``metrics.jsonl.gz``; None if neither."""
    path = path if path.is_file() else path.with_name(path.name + ".gz")
    if not path.is_file():
        return None
    rows = [json.loads(line) for line in read_jsonl_text(path).splitlines() if line.strip()]
    rows = [r for r in rows if r.get("score") is not None]
    if not rows:
        return None
    return tuple(int(r["epoch"]) for r in rows), tuple(tuple(float(x) for x in r["score"]) for r in rows)


def read_cells(root: Path) -> list[Cell]:
    """Every cell and grid point under ``root``; two files for one of them is an error."""
    root = Path(root)
    if not root.is_dir():
        raise CellError(f"--results={root}: not a directory")
    seen: dict[tuple, Cell] = {}
    # glob follows links to run directories (Path.rglob does not)
    for path in sorted(Path(p) for p in glob.glob(str(root / "**" / "summary.json"), recursive=True)):
        c = read_cell(path, root)
        key = (*c.key, c.overrides)
        if key in seen:
            what = c.key if not c.overrides else (*c.key, c.point)
            raise CellError(f"{c.source} and {seen[key].source}: both are {what}; keep one")
        seen[key] = c
    return list(seen.values())


def table_cells(found: list[Cell]) -> dict[tuple[str, str, str], Cell]:
    """Table 1's cell per (algorithm, variant, task): the one run with the defaults, else the grid point with
    the best mean score (``picked_from`` says of how many; picked on the score it reports, so biased up)."""
    by_key: dict[tuple[str, str, str], list[Cell]] = {}
    for c in found:
        by_key.setdefault(c.key, []).append(c)
    cells = {}
    for key, group in by_key.items():
        default = [c for c in group if not c.overrides]
        if default:
            cells[key] = default[0]
        else:
            best = max(group, key=lambda c: c.mean)
            cells[key] = dataclasses.replace(best, picked_from=len(group))
    return cells


def load_cells(root: Path) -> dict[tuple[str, str, str], Cell]:
    """Table 1's cells under ``root``, keyed by (algorithm, variant, task) (see :func:`table_cells`)."""
    return table_cells(read_cells(root))


def bootstrap_diff(
    treated: tuple[float, ...] | list, control: tuple[float, ...] | list, n_boot: int = 10_000, seed: int = 0
) -> tuple[float, float, float]:
    """mean(treated) − mean(control) and its 95 % percentile-bootstrap interval, resampling each arm's seeds
    with replacement independently."""
    return bootstrap_mean_diff([(treated, control)], n_boot, seed)


def bootstrap_mean_diff(pairs: list, n_boot: int = 10_000, seed: int = 0) -> tuple[float, float, float]:
    """The same for the average over tasks of (treated − control): each replicate resamples every task's two
    arms and averages the task differences."""
    rng = np.random.default_rng(seed)
    point = statistics.fmean(statistics.fmean(t) - statistics.fmean(c) for t, c in pairs)
    reps = np.zeros(n_boot)
    for t, c in pairs:
        t, c = np.asarray(t, float), np.asarray(c, float)
        reps += rng.choice(t, (n_boot, t.size)).mean(1) - rng.choice(c, (n_boot, c.size)).mean(1)
    reps /= len(pairs)
    lo, hi = np.percentile(reps, [2.5, 97.5])
    return point, float(lo), float(hi)


def _fmt(c: Cell | None) -> str:
    if c is None:
        return "—"
    mark = ("" if c.complete else " *") + (" ‡" if c.picked_from else "")
    return f"{c.mean:.1f} ± {c.std:.1f}{mark}"


def _pub(v: float | None) -> str:
    """A published value as printed there: one decimal, two where the source has two (86.75)."""
    if v is None:
        return "—"
    text = f"{v:.2f}"
    return text[:-1] if text.endswith("0") else text


def _tasks(n: int) -> str:
    return f"{n} task" if n == 1 else f"{n} tasks"


def main_table(cells: dict) -> list[str]:
    """Table 1's layout: ours per cell (mean ± std over seeds), the paper's value in brackets; the average
    over the tasks we have and the paper's over the same tasks; tasks improved by +COCOA."""
    header = ["task"] + [NAMES[a] + (" +COCOA" if v == "cocoa" else "") for a, v in pub.COLUMNS]
    rows, ours_by_col = [], {col: {} for col in pub.COLUMNS}
    for task in pub.TASKS:
        row = [task]
        for a, v in pub.COLUMNS:
            c = cells.get((a, v, task))
            if c is not None:
                ours_by_col[(a, v)][task] = c.mean
            paper = pub.PAPER[task].get((a, v))
            row.append(f"{_fmt(c)} ({_pub(paper)})" if c is not None else f"— ({_pub(paper)})")
        rows.append(row)
    avg = ["average (ours over the tasks run; paper over the same)"]
    for col in pub.COLUMNS:
        got = ours_by_col[col]
        paper = [pub.PAPER[t][col] for t in got if col in pub.PAPER[t]]
        avg.append(
            f"{statistics.fmean(got.values()):.1f} ({statistics.fmean(paper):.1f}), {_tasks(len(got))}" if got else "—"
        )
    rows.append(avg)
    improved = ["tasks improved by +COCOA (ours / paper, same tasks)"]
    for a, v in pub.COLUMNS:
        if v != "cocoa":
            improved.append("")
            continue
        both = [t for t in pub.TASKS if (a, "alone", t) in cells and (a, "cocoa", t) in cells]
        ours = sum(cells[(a, "cocoa", t)].mean > cells[(a, "alone", t)].mean for t in both)
        paper = sum(
            pub.PAPER[t][(a, "cocoa")] > pub.PAPER[t][(a, "alone")] for t in both if (a, "cocoa") in pub.PAPER[t]
        )
        improved.append(f"{ours} / {paper} of {len(both)}" if both else "—")
    rows.append(improved)
    return table_lines(header, rows)


def diff_table(cells: dict, n_boot: int) -> list[str]:
    """+COCOA − alone per task with its bootstrap 95 % interval, and over the tasks of each algorithm."""
    rows = []
    for algo in ("cql", "iql", "mopo", "mobile"):
        pairs, tasks = [], []
        for task in pub.TASKS:
            alone, cocoa = cells.get((algo, "alone", task)), cells.get((algo, "cocoa", task))
            if alone is None or cocoa is None:
                continue
            d, lo, hi = bootstrap_diff(cocoa.scores, alone.scores, n_boot)
            p = pub.PAPER[task]
            paper = p[(algo, "cocoa")] - p[(algo, "alone")] if (algo, "cocoa") in p else None
            seeds = f"{len(alone.scores)} / {len(cocoa.scores)}"
            rows.append([NAMES[algo], task, seeds, f"{d:+.1f} [{lo:+.1f}, {hi:+.1f}]", _pub(paper)])
            pairs.append((cocoa.scores, alone.scores))
            tasks.append(task)
        if len(pairs) > 1:
            d, lo, hi = bootstrap_mean_diff(pairs, n_boot)
            paper = [pub.PAPER[t][(algo, "cocoa")] - pub.PAPER[t][(algo, "alone")] for t in tasks]
            rows.append(
                [
                    NAMES[algo],
                    f"average of {len(tasks)}",
                    "",
                    f"{d:+.1f} [{lo:+.1f}, {hi:+.1f}]",
                    f"{statistics.fmean(paper):+.1f}",
                ]
            )
    if not rows:
        return ["No task has both an alone and a +COCOA cell yet."]
    return table_lines(["algorithm", "task", "seeds (alone / +COCOA)", "ours: +COCOA − alone [95 % CI]", "paper"], rows)


def reproductions_table(cells: dict) -> list[str]:
    """Our alone cells beside the paper's, OfflineRL-Kit's and CORL's numbers for the same task."""
    rows = []
    for (algo, variant, task), c in sorted(cells.items(), key=lambda kv: (kv[0][0], pub.TASKS.index(kv[0][2]))):
        if variant != "alone":
            continue
        kit, corl = pub.KIT.get(task, {}).get(algo), pub.CORL.get(task, {}).get(algo)
        rows.append(
            [
                NAMES[algo],
                task,
                _fmt(c),
                _pub(pub.PAPER[task].get((algo, "alone"))),
                "—" if kit is None else f"{kit[0]:g} ± {kit[1]:g}",
                "—" if corl is None else f"{corl[0]:g} ± {corl[1]:g}",
            ]
        )
    if not rows:
        return ["No alone cell yet."]
    return table_lines(["algorithm", "task", "ours", "paper", "OfflineRL-Kit", "CORL (last)"], rows)


def ablation_table(cells: dict) -> list[str]:
    """CQL alone, +COCOA with heuristic anchors (w/o anchor seeking) and +COCOA on the medium-expert tasks."""
    rows = []
    for task in (t for t in pub.TASKS if t.endswith("medium-expert")):
        row = [task]
        for variant in ("alone", "cocoa_heuristic", "cocoa"):
            paper = pub.PAPER_ABLATION[task] if variant == "cocoa_heuristic" else pub.PAPER[task][("cql", variant)]
            row.append(f"{_fmt(cells.get(('cql', variant, task)))} ({_pub(paper)})")
        rows.append(row)
    return table_lines(["task", "CQL", "CQL+COCOA w/o A.S.", "CQL+COCOA"], rows)


_VARIANT_NAMES = {"alone": "", "cocoa": " +COCOA", "cocoa_heuristic": " +COCOA w/o A.S."}


def _order(c: Cell) -> tuple:
    return (c.algo, c.variant, c.task, c.point)


def grid_table(found: list[Cell]) -> list[str]:
    """Every grid point of the tasks that have them, the one Table 1 shows marked."""
    keys = {c.key for c in found if c.overrides}
    shown = table_cells(found)
    rows = [
        [
            NAMES[c.algo] + _VARIANT_NAMES[c.variant],
            c.task,
            c.point,
            str(len(c.scores)),
            _fmt(dataclasses.replace(c, picked_from=0)),
            "yes" if shown[c.key].source == c.source else "",
        ]
        for c in sorted((c for c in found if c.key in keys), key=_order)
    ]
    if not rows:
        return ["No grid points."]
    return table_lines(["cell", "task", "grid point", "seeds", "score", "in Table 1"], rows)


def cells_list(found: list[Cell]) -> list[str]:
    """Which cells and grid points there are, complete or not, and what their score averages over."""
    rows = []
    for c in sorted(found, key=_order):
        curve = "" if c.curve is None else f"{len(c.curve[0])} evaluations"
        command, commit, card = ("" if v is None else v for v in c.provenance)
        rows.append(
            [
                NAMES[c.algo] + _VARIANT_NAMES[c.variant] + ("" if not c.overrides else f" ({c.point})"),
                c.task,
                str(len(c.scores)),
                "yes" if c.complete else "**no**",
                "" if c.epochs is None else str(c.epochs),
                "" if c.last_k is None else str(c.last_k),
                "" if c.eval_episodes is None else str(c.eval_episodes),
                curve,
                "" if c.data_sha256 is None else f"`{c.data_sha256[:12]}`",
                f"`{c.source}`",
                f"`{commit}`" if commit else "",
                card,
                f"`{command}`" if command else "",
            ]
        )
    header = ["cell", "task", "seeds", "complete", "epochs", "last k", "episodes", "curve", "data sha256", "summary"]
    header += ["commit", "card", "command"]
    return table_lines(header, rows)


def _curve_arms(cells: dict) -> dict[tuple[str, str], list]:
    """(algorithm, task) -> its arms with a learning curve, [(variant, cell)], where alone and another arm have one."""
    out = {}
    for algo, task in sorted({(a, t) for a, _, t in cells}):
        arms = [(v, cells.get((algo, v, task))) for v in VARIANTS]
        arms = [(v, c) for v, c in arms if c is not None and c.curve is not None]
        if len(arms) > 1 and arms[0][0] == "alone":
            out[(algo, task)] = arms
    return out


def curve_figure_name(algo: str, task: str) -> str:
    return f"{algo}_{task}.png"


def curves_list(cells: dict, plots_link: str | None) -> list[str]:
    """The learning-curve figures, one per task with alone and +COCOA curves; linked under ``plots_link``."""
    pairs = _curve_arms(cells)
    if not pairs:
        return ["No task has curves of both alone and +COCOA yet."]
    lines = []
    for algo, task in pairs:
        name = f"{NAMES[algo]}, {task}"
        link = f"[{name}]({plots_link}/{curve_figure_name(algo, task)})" if plots_link else name
        lines.append(f"- {link}: " + ", ".join(ARM_LABELS[v] for v, _ in pairs[(algo, task)]))
    return lines


def plot_curves(cells: dict, out_dir: Path) -> list[Path]:
    """One figure per task with alone and +COCOA curves: mean ± std over seeds per evaluation, an arm each."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out_dir.mkdir(parents=True, exist_ok=True)
    written = []
    for (algo, task), arms in _curve_arms(cells).items():
        fig, ax = plt.subplots(figsize=(5, 3.2))
        for v, c in arms:
            assert c.curve is not None  # filtered above
            epochs, scores = np.asarray(c.curve[0]), np.asarray(c.curve[1])
            mean, std = scores.mean(1), scores.std(1)
            ax.plot(epochs, mean, label=ARM_LABELS[v])
            ax.fill_between(epochs, mean - std, mean + std, alpha=0.25)
        ax.set(title=f"{NAMES[algo]}, {task}", xlabel="epoch", ylabel="normalised score")
        ax.legend()
        fig.tight_layout()
        path = out_dir / curve_figure_name(algo, task)
        fig.savefig(path, dpi=100, metadata={"Software": None})  # no version stamp: the same bytes on a rerun
        plt.close(fig)
        written.append(path)
    return written


def render(cells: dict, n_boot: int = 10_000, found: list[Cell] | None = None, plots_link: str | None = None) -> str:
    """The markdown page: Table 1's ``cells`` and, from ``found`` (default: those cells), the grid points;
    the learning-curve figures linked under ``plots_link`` (relative to the page), if given."""
    found = list(cells.values()) if found is None else found
    lines = [
        "# COCOA's Table 1, reproduced",
        "",
        "D4RL v2 normalised score: per seed, the mean of the last k epochs' evaluations (each over the episodes "
        "per seed the cells table gives); each cell mean ± std "
        "over seeds (population std), the paper's Table 1 value in brackets. `*`: the run is not complete. "
        "`‡`: the best of the task's grid points (see the grid table), picked on the score it reports.",
        "",
        *main_table(cells),
        "",
        "## +COCOA − alone",
        "",
        "Percentile bootstrap over seeds (each arm resampled with replacement, 10,000 replicates); the paper "
        "gives no interval.",
        "",
        *diff_table(cells, n_boot),
        "",
        "## Beside other reproductions (alone)",
        "",
        *reproductions_table(cells),
        "",
        "## Ablation: anchor seeking against heuristic anchors (CQL, medium-expert; paper's Table 2 in brackets)",
        "",
        *ablation_table(cells),
        "",
        "## Learning curves",
        "",
        "Mean ± std over seeds of each learning-curve evaluation, per task where alone and +COCOA both have one.",
        "",
        *curves_list(cells, plots_link),
        "",
        "## Grid points",
        "",
        *grid_table(found),
        "",
        "## Cells",
        "",
        *cells_list(found),
        "",
        "Sources: Song, Lee and Kim, ICLR 2024, Tables 1 and 2; yihaosun1124/OfflineRL-Kit README.md; "
        "tinkoff-ai/CORL README.md.",
        "",
    ]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description="COCOA's Table 1 from a directory of runs.")
    p.add_argument("--results", required=True, help="directory of cells (run directories with summary.json)")
    p.add_argument("--out", default=None, help="write the markdown here (default: print it)")
    p.add_argument(
        "--plots_dir",
        default=None,
        help="also write a learning-curve PNG per task with alone and +COCOA curves, linked from the page",
    )
    p.add_argument("--n_boot", type=int, default=10_000, help="bootstrap replicates")
    args = p.parse_args(argv)
    try:
        found = read_cells(Path(args.results))
    except CellError as e:
        print(f"paper_table: {e}", file=sys.stderr)
        return 1
    cells = table_cells(found)
    plots_link = None
    if args.plots_dir and args.out:  # the figures linked relative to the page
        plots_link = Path(os.path.relpath(Path(args.plots_dir).resolve(), Path(args.out).resolve().parent)).as_posix()
    text = render(cells, args.n_boot, found, plots_link)
    if args.out:
        Path(args.out).write_text(text)
        print(f"wrote {args.out} ({len(found)} cells)")
    else:
        print(text)
    if args.plots_dir:
        for path in plot_curves(cells, Path(args.plots_dir)):
            print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
