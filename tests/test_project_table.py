"""experiments.project_table: GPU-hours from bench rows, packing the cells as the sweep packs lane groups."""

import json

import pytest

from experiments import project_table


def _write(path, rows):
    path.write_text(json.dumps({"rows": rows}))
    return str(path)


def test_hours_follow_the_lane_groups_and_bound_unmeasured_groups_from_above(tmp_path):
    bench = _write(
        tmp_path / "bench.json",
        [
            {"algo": "iql", "variant": "alone", "seeds": 4, "updates_per_s_per_seed": 1000.0},
            {"algo": "iql", "variant": "alone", "seeds": 4, "updates_per_s_per_seed": 500.0},  # slower: not used
            {"algo": "iql", "variant": "alone", "seeds": 1, "updates_per_s_per_seed": 9000.0},  # other seed count
            # a rollout of 0.25 s per 1,000 updates: 1 / (1/1000 + 0.25/1000) = 800 per second
            {"algo": "mopo", "variant": "alone", "seeds": 4, "updates_per_s_per_seed": 1000.0,
             "rollout_s_per_1000_updates": 0.25},
        ],
    )  # fmt: skip
    lanes = _write(tmp_path / "lanes.json", [{"algo": "iql", "variant": "alone", "seeds": 4, "cells": 3,
                                              "updates_per_s_per_lane": 800.0}])  # fmt: skip
    rows = {(r["algo"], r["variant"]): r for r in project_table.project([bench], [lanes], 4, ["iql", "mopo"])}
    iql = rows[("iql", "alone")]
    # 9 tasks (no random ones for IQL), one group of 3 per env, 1M updates each at 800 per lane
    assert iql["cells"] == 9 and iql["groups"] == [3, 3, 3] and iql["updates_per_cell"] == 1_000_000
    assert iql["hours"] == pytest.approx(3 * 1e6 / 800 / 3600)
    # no lane row for MOPO: each group's cells one after another at the one-cell rate, 3M updates each
    mopo = rows[("mopo", "alone")]
    assert mopo["one_cell_rate"] == 800.0 and sum(mopo["groups"]) == 12
    assert mopo["hours"] == pytest.approx(12 * 3e6 / 800 / 3600)
    assert rows[("iql", "cocoa")]["hours"] is None  # no row: not counted


def test_a_group_never_costs_more_than_its_cells_one_after_another(tmp_path):
    """A 5-lane rate bounds a 2-cell group from above, but so do two one-cell runs: the lesser counts."""
    bench = _write(tmp_path / "bench.json", [{"algo": "mobile", "variant": "alone", "seeds": 4,
                                              "updates_per_s_per_seed": 1000.0}])  # fmt: skip
    lanes = _write(tmp_path / "lanes.json", [{"algo": "mobile", "variant": "alone", "seeds": 4, "cells": 5,
                                              "updates_per_s_per_lane": 450.0}])  # fmt: skip
    mobile = project_table.project([bench], [lanes], 4, ["mobile"])[0]
    # the 5-lane program takes 3M / 450 = 6,667 s: more than a 2-cell group's 6,000 s in a row, less than 9,000
    seconds = {1: 3000.0, 2: 6000.0, 3: 3e6 / 450}
    assert {2, 3} <= set(mobile["groups"])  # both bounds are exercised
    assert mobile["hours"] == pytest.approx(sum(seconds[k] for k in mobile["groups"]) / 3600)


def test_the_command_prints_the_table_and_writes_its_json(tmp_path, capsys):
    bench = _write(
        tmp_path / "b.json", [{"algo": "iql", "variant": "alone", "seeds": 4, "updates_per_s_per_seed": 1e3}]
    )
    assert project_table.main([f"--bench={bench}", "--algos=iql", f"--out={tmp_path / 'p.json'}"]) == 0
    out = capsys.readouterr().out
    assert "| iql | alone | 9 | 3 + 3 + 3 | 1000000 | 1000.0 | 2.5 | - | - |" in out and "not counted" in out
    assert json.loads((tmp_path / "p.json").read_text())["total_hours"] == pytest.approx(9e6 / 1e3 / 3600)


def _cell(root, name, card, wall_s, train_s, run=None, complete=True, algo="iql", cocoa=False, evals=None):
    d = root / name
    d.mkdir(parents=True)
    s = {"complete": complete, "algo": algo, "cocoa": cocoa, "card": card, "wall_s": wall_s,
         "timings": {"train_s": train_s, **(evals or {})}}  # fmt: skip
    if run:
        s["lane_group"] = {"run": run}
    (d / "summary.json").write_text(json.dumps(s))


def test_measured_runs_price_evaluation_and_the_rest_of_the_wall_clock(tmp_path, capsys):
    cells = tmp_path / "cells"
    _cell(cells, "a", "NVIDIA H200", 600.0, 300.0, run="group1")  # two cells of one lane group: one run, 2.0
    _cell(cells, "b", "NVIDIA H200", 600.0, 300.0, run="group1")
    _cell(cells, "c", "NVIDIA H100", 300.0, 100.0)  # a run alone: 3.0
    _cell(cells, "d", "CPU", 1000.0, 100.0)  # CPU: its evaluation share is not a GPU's
    _cell(cells, "e", "NVIDIA H100", 900.0, 100.0, complete=False)  # incomplete: its timings are partial
    _cell(cells, "f", "NVIDIA H100", 500.0, 100.0, cocoa=True)  # another variant
    _cell(cells, "g", None, 400.0, 100.0, algo="cql")  # a single run's card is in its provenance.json
    (cells / "g" / "provenance.json").write_text(json.dumps({"card": "H200"}))
    _cell(cells, "h", None, 400.0, 100.0, algo="bc")  # no card anywhere: not counted
    assert project_table.measured_overhead(str(cells)) == {
        ("iql", "alone"): (2.5, 2),
        ("iql", "cocoa"): (5.0, 1),
        ("cql", "alone"): (4.0, 1),
    }
    bench = _write(tmp_path / "b.json", [{"algo": "iql", "variant": "alone", "seeds": 4,
                                          "updates_per_s_per_seed": 1e3}])  # fmt: skip
    (iql, _) = project_table.project([bench], [], 4, ["iql"], measured=str(cells))
    assert iql["hours"] == pytest.approx(2.5) and iql["hours_with_overhead"] == pytest.approx(2.5 * 2.5)
    assert project_table.main([f"--bench={bench}", "--algos=iql", f"--measured={cells}"]) == 0
    out = capsys.readouterr().out
    assert "| iql | alone | 9 | 3 + 3 + 3 | 1000000 | 1000.0 | 2.5 | 2.50 (2) | 6.2 |" in out
    assert "with the measured wall-clock of iql-alone (training only elsewhere): 6.2 GPU-hours" in out


def test_runs_that_evaluated_in_the_background_replace_those_that_waited(tmp_path):
    """The current trainer evaluates beside training on a GPU: where such runs exist, the older runs that
    waited for every evaluation (no eval_wait_s, or as long as eval_s) no longer set the factor."""
    cells = tmp_path / "cells"
    _cell(cells, "old", "NVIDIA H200", 660.0, 300.0, run="g1", evals={"eval_s": 250.0})  # 2.2, waited
    _cell(cells, "wait", "NVIDIA H100", 400.0, 200.0, evals={"eval_s": 150.0, "eval_wait_s": 150.0})  # 2.0
    _cell(cells, "bg", "NVIDIA H100", 400.0, 300.0, run="g2", evals={"eval_s": 170.0, "eval_wait_s": 20.0})  # 1.33
    _cell(cells, "cql", "NVIDIA H100", 500.0, 250.0, algo="cql", evals={"eval_s": 100.0})  # none in background
    got = project_table.measured_overhead(str(cells))
    assert got[("iql", "alone")] == (pytest.approx(400.0 / 300.0), 1)
    assert got[("cql", "alone")] == (2.0, 1)
