"""experiments.paper_table: the published numbers against their own summary rows, the bootstrap on known
cases, cells read from run directories, and the tables rendered from them."""

import json
import pathlib
import statistics

import numpy as np
import pytest

from experiments import paper_table as pt
from experiments import published_scores as pub


def test_published_table1_reproduces_the_papers_average_row_and_improved_counts():
    for col, avg in pub.PAPER_AVERAGE.items():
        values = [pub.PAPER[t][col] for t in pub.TASKS if col in pub.PAPER[t]]
        assert len(values) == (9 if col[0] == "iql" else 12), col
        assert round(statistics.fmean(values), 1) == pytest.approx(avg), col
    for algo, (improved, of) in pub.PAPER_IMPROVED.items():
        both = [t for t in pub.TASKS if (algo, "cocoa") in pub.PAPER[t]]
        assert len(both) == of
        assert sum(pub.PAPER[t][(algo, "cocoa")] > pub.PAPER[t][(algo, "alone")] for t in both) == improved, algo


def test_bootstrap_known_cases():
    # constant arms: the difference is exact and the interval has no width
    assert pt.bootstrap_diff([3.0, 3.0, 3.0], [1.0, 1.0]) == (2.0, 2.0, 2.0)
    d, lo, hi = pt.bootstrap_diff([1.0, 2.0, 3.0, 4.0], [0.0, 0.0, 0.0, 0.0], n_boot=4000)
    assert d == 2.5 and 1.0 <= lo < d < hi <= 4.0
    # swapping the arms negates the point
    d2, lo2, hi2 = pt.bootstrap_diff([0.0, 0.0, 0.0, 0.0], [1.0, 2.0, 3.0, 4.0], n_boot=4000)
    assert d2 == -2.5 and lo2 < d2 < hi2
    # the average over tasks of one task is that task's difference
    assert pt.bootstrap_mean_diff([([1.0, 2.0, 3.0, 4.0], [0.0] * 4)], n_boot=4000) == (d, lo, hi)
    # two tasks: the point is the mean of the task differences
    assert pt.bootstrap_mean_diff([([2.0, 2.0], [0.0, 0.0]), ([5.0, 5.0], [5.0, 5.0])])[0] == 1.0
    # the interval's coverage on a normal sample: it holds the true difference (1.0) for most draws
    rng = np.random.default_rng(0)
    hits = 0
    for _ in range(40):
        a, b = rng.normal(1.0, 1.0, 30), rng.normal(0.0, 1.0, 30)
        _, lo, hi = pt.bootstrap_diff(a.tolist(), b.tolist(), n_boot=2000, seed=int(rng.integers(1 << 30)))
        hits += lo <= 1.0 <= hi
    assert hits >= 33


def _cell(root, name, algo, cocoa, task, scores, curve=None, **extra):
    d = root / name
    d.mkdir(parents=True)
    summary = {"algo": algo, "cocoa": cocoa, "task": task, "last_k_score_per_seed": scores, "last_k": 10}
    (d / "summary.json").write_text(json.dumps({**summary, **extra}))
    if curve is not None:
        lines = [json.dumps({"epoch": e, "metrics": {}, "score": s}) for e, s in curve]
        (d / "metrics.jsonl").write_text("\n".join(lines + [json.dumps({"epoch": 99, "metrics": {}})]))
    return d


def test_cells_from_run_directories_and_their_errors(tmp_path):
    _cell(tmp_path, "a", "iql", False, "hopper-medium-v2", [60.0, 62.0], curve=[(10, [1.0, 2.0]), (20, [3.0, 5.0])])
    _cell(tmp_path / "deeper", "b", "iql", True, "hopper-medium-v2", [70.0, 72.0], complete=False, epochs=1000)
    cells = pt.load_cells(tmp_path)
    alone, cocoa = cells[("iql", "alone", "hopper-medium")], cells[("iql", "cocoa", "hopper-medium")]
    assert (alone.mean, alone.std, alone.complete) == (61.0, 1.0, True)
    assert alone.curve == ((10, 20), ((1.0, 2.0), (3.0, 5.0)))  # rows without a score are not curve points
    assert (cocoa.complete, cocoa.epochs, cocoa.curve, cocoa.source) == (False, 1000, None, "deeper/b/summary.json")

    _cell(tmp_path, "c", "iql", False, "hopper-medium-v2", [1.0])
    with pytest.raises(pt.CellError, match=r"a/summary.json and c/summary.json|c/summary.json and a/summary.json"):
        pt.load_cells(tmp_path)
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "summary.json").write_text(json.dumps({"algo": "iql", "task": "hopper-medium-v2"}))
    with pytest.raises(pt.CellError, match="bad/summary.json: key 'last_k_score_per_seed' not found"):
        pt.read_cell(bad / "summary.json", tmp_path)
    with pytest.raises(pt.CellError, match="not a directory"):
        pt.load_cells(tmp_path / "nothing")


def test_cells_list_names_each_cells_command_commit_and_card(tmp_path):
    root = tmp_path / "results"
    # a sweep cell carries them in its summary; a run of experiments.train in a provenance.json beside it
    _cell(
        root,
        "swept",
        "bc",
        False,
        "hopper-medium-v2",
        [50.0],
        command="python -m experiments.sweep --algos=bc",
        commit="abc1234",
        card="gpu NVIDIA H200",
    )
    linked = _cell(root, "linked", "iql", False, "hopper-medium-v2", [60.0], commit="fromsummary")
    (linked / "provenance.json").write_text(
        json.dumps({"command": "python -m experiments.train --algo=iql", "commit": "ignored", "card": "H100"})
    )
    bare = _cell(root, "bare", "cql", False, "hopper-medium-v2", [55.0])
    (bare / "config.json").write_text(json.dumps({"train": {"eval_episodes": 10}}))  # the trainer's, beside it
    _cell(root, "cfg", "mopo", False, "hopper-medium-v2", [1.0], config={"eval_episodes": 20})  # a sweep's
    cells = {c.algo: c for c in pt.read_cells(root)}
    assert cells["bc"].provenance == ("python -m experiments.sweep --algos=bc", "abc1234", "gpu NVIDIA H200")
    assert cells["iql"].provenance == ("python -m experiments.train --algo=iql", "fromsummary", "H100")
    assert cells["cql"].provenance == (None, None, None)
    assert (cells["cql"].eval_episodes, cells["mopo"].eval_episodes, cells["bc"].eval_episodes) == (10, 20, None)
    listed = "\n".join(pt.cells_list(list(cells.values())))
    assert listed.splitlines()[0].endswith(
        "| last k | episodes | curve | data sha256 | summary | commit | card | command |"
    )
    assert "| CQL | hopper-medium | 1 | yes |  | 10 | 10 |  |  | `bare/summary.json` |  |  |  |" in listed
    assert "| `linked/summary.json` | `fromsummary` | H100 | `python -m experiments.train --algo=iql` |" in listed
    (bare / "provenance.json").write_text("[1, 2]")
    with pytest.raises(pt.CellError, match="bare/summary.json: provenance.json beside it must be an object"):
        pt.read_cells(root)
    (bare / "provenance.json").write_text("{")
    with pytest.raises(pt.CellError, match="bare/summary.json: provenance.json beside it is not JSON"):
        pt.read_cells(root)


def test_a_compressed_curve_reads_as_the_plain_one(tmp_path):
    """A committed run keeps ``metrics.jsonl.gz``: its curve is the one the plain file gives."""
    import gzip

    curve = [(10, [1.0, 2.0]), (20, [3.0, 5.0])]
    _cell(tmp_path / "p", "a", "iql", False, "hopper-medium-v2", [60.0, 62.0], curve=curve)
    packed = _cell(tmp_path / "z", "a", "iql", False, "hopper-medium-v2", [60.0, 62.0], curve=curve)
    text = (packed / "metrics.jsonl").read_bytes()
    (packed / "metrics.jsonl.gz").write_bytes(gzip.compress(text))
    (packed / "metrics.jsonl").unlink()
    read = [pt.load_cells(tmp_path / d)[("iql", "alone", "hopper-medium")].curve for d in ("p", "z")]
    assert read[0] == read[1] == ((10, 20), ((1.0, 2.0), (3.0, 5.0)))


def test_tables_from_cells(tmp_path):
    root = tmp_path / "results"
    _cell(root, "iql", "iql", False, "hopper-medium-v2", [64.0, 66.0], curve=[(10, [50.0, 52.0]), (20, [64.0, 66.0])])
    _cell(root, "iqlc", "iql", True, "hopper-medium-v2", [69.0, 71.0], curve=[(10, [55.0, 57.0]), (20, [69.0, 71.0])])
    _cell(root, "cql", "cql", False, "walker2d-medium-expert-v2", [100.0, 102.0])
    _cell(root, "bc", "bc", False, "hopper-medium-v2", [50.0, 52.0], curve=[(10, [50.0, 52.0])])
    out = tmp_path / "table.md"
    assert pt.main([f"--results={root}", f"--out={out}", f"--plots_dir={tmp_path / 'plots'}", "--n_boot=2000"]) == 0
    text = out.read_text()
    # Table 1's layout: ours, the paper's value in brackets; average and improved counts over the same tasks
    assert "| hopper-medium | 51.0 ± 1.0 (54.1) | — (61.9) | — (66.0) | 65.0 ± 1.0 (66.3) | 70.0 ± 1.0 (65.5) |" in text
    assert "101.0 ± 1.0 (109.1)" in text
    assert "65.0 (66.3), 1 task" in text
    assert "1 / 0 of 1" in text  # ours improves hopper-medium, the paper's IQL+COCOA does not
    # +COCOA − alone: 5.0, inside a bootstrap interval; the paper's −0.8 beside it
    row = next(line for line in text.splitlines() if line.startswith("| IQL | hopper-medium | 2 / 2 |"))
    lo, hi = (float(x) for x in row.split("[")[1].split("]")[0].split(","))
    assert "+5.0 [" in row and lo <= 5.0 <= hi and row.endswith("| -0.8 |")
    assert "| IQL | hopper-medium | 65.0 ± 1.0 | 66.3 | 65.7 ± 8.1 | 67.53 ± 3.78 |" in text
    assert "| walker2d-medium-expert | 101.0 ± 1.0 (109.1) | — (86.8) | — (109.4) |" in text  # ablation
    assert (tmp_path / "plots" / "iql_hopper-medium.png").stat().st_size > 0
    assert "- [IQL, hopper-medium](plots/iql_hopper-medium.png): alone, +COCOA" in text  # relative to the page
    assert not (tmp_path / "plots" / "cql_walker2d-medium-expert.png").exists()  # no curve, no plot
    assert not (tmp_path / "plots" / "bc_hopper-medium.png").exists()  # one arm only, no plot
    assert pt.main([f"--results={tmp_path / 'nothing'}"]) == 1


def test_grid_points_each_a_cell_table1_shows_the_defaults_else_the_best_point_marked(tmp_path):
    root = tmp_path / "results"

    def point(name, task, scores, overrides):
        return _cell(root, name, "mopo", True, task, scores, cell={"overrides": overrides})

    point("m05", "hopper-medium-v2", [40.0, 42.0], [["penalty_coef", 0.5]])
    point("m25", "hopper-medium-v2", [50.0, 52.0], [["penalty_coef", 2.5]])
    point("w05", "walker2d-medium-v2", [70.0, 70.0], [["penalty_coef", 0.5]])
    _cell(root, "wdef", "mopo", True, "walker2d-medium-v2", [60.0, 62.0])  # the defaults win over a better point
    found = pt.read_cells(root)
    assert len(found) == 4
    cells = pt.table_cells(found)
    hopper, walker = cells[("mopo", "cocoa", "hopper-medium")], cells[("mopo", "cocoa", "walker2d-medium")]
    assert (hopper.mean, hopper.picked_from, hopper.point) == (51.0, 2, "penalty_coef=2.5")
    assert (walker.mean, walker.picked_from, walker.point) == (61.0, 0, "defaults")
    text = pt.render(cells, n_boot=100, found=found)
    assert "| hopper-medium | — (54.1) | — (61.9) | — (66.0) | — (66.3) | — (65.5) |" in text  # MOPO columns follow
    assert "51.0 ± 1.0 ‡ (" in text and "61.0 ± 1.0 (" in text
    grid = text.split("## Grid points")[1].split("## Cells")[0]
    assert "| MOPO +COCOA | hopper-medium | penalty_coef=2.5 | 2 | 51.0 ± 1.0 | yes |" in grid
    assert "| MOPO +COCOA | hopper-medium | penalty_coef=0.5 | 2 | 41.0 ± 1.0 |  |" in grid
    assert "| MOPO +COCOA | walker2d-medium | defaults | 2 | 61.0 ± 1.0 | yes |" in grid
    assert "| MOPO +COCOA (penalty_coef=0.5) | walker2d-medium |" in text.split("## Cells")[1]
    # the same grid point twice is still an error; malformed overrides name the file
    point("again", "hopper-medium-v2", [1.0], [["penalty_coef", 0.5]])
    with pytest.raises(pt.CellError, match=r"both are \('mopo', 'cocoa', 'hopper-medium', 'penalty_coef=0.5'\)"):
        pt.read_cells(root)
    bad = _cell(tmp_path / "other", "bad", "mopo", True, "hopper-medium-v2", [1.0], cell={"overrides": ["x"]})
    with pytest.raises(pt.CellError, match="bad/summary.json: 'cell.overrides' must be"):
        pt.read_cell(bad / "summary.json", tmp_path / "other")


def test_the_committed_table_is_the_committed_cells(tmp_path):
    """docs/table1.md is what the documented command writes from the runs linked under benchmarks/table1."""
    root = pathlib.Path(__file__).resolve().parents[1]
    assert pt.read_cells(root / "benchmarks" / "table1"), "benchmarks/table1 links no run"
    args = [f"--results={root / 'benchmarks' / 'table1'}", f"--out={tmp_path / 'table1.md'}"]
    assert pt.main([*args, f"--plots_dir={tmp_path / 'curves'}"]) == 0
    command = (
        "python -m experiments.paper_table --results=benchmarks/table1 --out=docs/table1.md --plots_dir=docs/curves"
    )
    assert (root / "docs" / "table1.md").read_text() == (tmp_path / "table1.md").read_text(), f"run `{command}`"
    figures = sorted(p.name for p in (tmp_path / "curves").glob("*.png"))
    assert figures == sorted(p.name for p in (root / "docs" / "curves").glob("*.png")), f"run `{command}`"
