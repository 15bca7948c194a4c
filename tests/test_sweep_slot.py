"""experiments/sweep_slot.sh, the shell of a study's time-limited slots: a group stopped by the budget ships
as pieces, resumes on a fresh machine to the result of an uninterrupted slot, and a finished cell restored
from results.tgz is skipped; a sweep that overruns the slot is killed, and what it saved ships all the same."""

import json
import os
import pathlib
import shutil
import subprocess
import sys

import pytest

REPO = pathlib.Path(__file__).resolve().parents[1]
CELL = "bc-alone-hopper-medium-v2"
# 400 tiny epochs (a checkpoint every 10): more than the 2 s the first slot's sweep gets
FLAGS = (
    "--tasks=hopper-medium-v2 --algos=bc --variants=alone --num_seeds=2 --epochs=400 --steps_per_epoch=5 "
    "--batch_size=16 --eval_episodes=1 --eval_every=100 --last_k=1 --dataset_size=3000 --eval_backend=cpu"
).split()


def _slot(
    machine: pathlib.Path,
    out: pathlib.Path,
    carry: pathlib.Path | None = None,
    seconds: int = 300,
    data_from: pathlib.Path | None = None,
    runs_from: pathlib.Path | None = None,
    **env,
) -> str:
    """One slot of ``seconds`` on a fresh 'machine' (an empty folder), with ``carry``'s files as its runs_carry
    (and ``data_from``'s generated files, so that it starts on the cells at once; ``runs_from``'s runs)."""
    machine.mkdir()
    if carry is not None:
        shutil.copytree(carry, machine / "runs_carry")
    if data_from is not None:
        shutil.copytree(data_from / "runs" / "ds", machine / "runs" / "ds")
    if runs_from is not None:  # its run directories, without the results the sweep wrote from them
        shutil.copytree(runs_from / "runs" / "study" / "runs", machine / "runs" / "study" / "runs")
    path = f"{pathlib.Path(sys.executable).parent}{os.pathsep}{os.environ['PATH']}"  # python3: this interpreter
    full_env = {**os.environ, "PATH": path, "PYTHONPATH": str(REPO), "OUT": str(out), "MARGIN": "5", **env}
    proc = subprocess.run(
        ["bash", str(REPO / "experiments" / "sweep_slot.sh"), str(seconds), *FLAGS],
        cwd=machine,
        env=full_env,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr
    return proc.stdout


def _result(machine: pathlib.Path) -> tuple[dict, list[str]]:
    d = machine / "runs" / "study" / "results" / CELL
    return json.loads((d / "summary.json").read_text()), (d / "metrics.jsonl").read_text().splitlines()


@pytest.mark.slow
def test_a_slot_stopped_by_its_budget_resumes_elsewhere_to_the_uninterrupted_result(tmp_path):
    out = _slot(tmp_path / "a", tmp_path / "out_a", SWEEP_BUDGET="2")
    assert f"stopped in {CELL}" in out
    shipped = sorted(p.name for p in (tmp_path / "out_a").iterdir())
    assert shipped == ["bc-alone-hopper-medium-v2.tgz.part00", "logs.tgz"]  # no cell finished: no results.tgz

    out = _slot(tmp_path / "b", tmp_path / "out_b", carry=tmp_path / "out_a")
    assert f"restored {CELL}" in out and "done now: 1, done before: 0, left: 0" in out
    assert (tmp_path / "out_b" / "results.tgz").is_file()
    _slot(tmp_path / "c", tmp_path / "out_c")  # the same slot, never interrupted
    resumed, resumed_rows = _result(tmp_path / "b")
    straight, straight_rows = _result(tmp_path / "c")
    assert resumed["calls"] == 2 and straight["calls"] == 1
    assert resumed_rows == straight_rows  # every epoch's metrics and scores, each once
    for key in ("last_k_score_per_seed", "best_score_per_seed", "data"):
        assert resumed[key] == straight[key], key

    # A machine given the finished cells (results.tgz) skips them.
    out = _slot(tmp_path / "d", tmp_path / "out_d", carry=tmp_path / "out_b")
    assert "done now: 0, done before: 1, left: 0" in out
    assert not (tmp_path / "d" / "runs" / "study" / "runs").exists()  # nothing trained


@pytest.mark.slow
def test_a_sweep_overrunning_the_slot_is_killed_and_what_it_saved_ships(tmp_path):
    """A slot whose sweep would run past its end (its own budget, SWEEP_BUDGET, is longer, as when a fit leaves
    no room for a first epoch) kills it PACK s before the end and still ships the group, here as restored from
    an earlier slot's pieces; a third slot resumes from them to the uninterrupted result."""
    _slot(tmp_path / "a", tmp_path / "out_a", SWEEP_BUDGET="2")  # a saved group: pieces
    # the data already there: the sweep starts at once, and ~6 s do not reach the end of its 400 epochs
    out = _slot(
        tmp_path / "b",
        tmp_path / "out_b",
        carry=tmp_path / "out_a",
        seconds=10,
        data_from=tmp_path / "a",
        SWEEP_BUDGET="1000",
        PACK="3",
    )
    assert f"restored {CELL}" in out and "sweep killed at the hard limit" in out
    shipped = sorted(p.name for p in (tmp_path / "out_b").iterdir())
    assert shipped == [f"{CELL}.tgz.part00", "logs.tgz"], shipped  # the group, no finished cell

    out = _slot(tmp_path / "c", tmp_path / "out_c", carry=tmp_path / "out_b")
    assert f"restored {CELL}" in out and "done now: 1, done before: 0, left: 0" in out
    _slot(tmp_path / "d", tmp_path / "out_d")
    (resumed, resumed_rows), (straight, straight_rows) = _result(tmp_path / "c"), _result(tmp_path / "d")
    assert resumed_rows == straight_rows
    assert resumed["last_k_score_per_seed"] == straight["last_k_score_per_seed"]

    # A run that finished but was killed before the sweep wrote its result ships too, and gives that result.
    out = _slot(tmp_path / "e", tmp_path / "out_e", seconds=1, runs_from=tmp_path / "d", data_from=tmp_path / "d")
    assert "cells, budget" not in out  # no time for the sweep: the slot only packs
    assert sorted(p.name for p in (tmp_path / "out_e").iterdir()) == [f"{CELL}.tgz.part00", "logs.tgz"]
    out = _slot(tmp_path / "f", tmp_path / "out_f", carry=tmp_path / "out_e", data_from=tmp_path / "d")
    assert f"restored {CELL}" in out and "done now: 1, done before: 0, left: 0" in out
    finished, finished_rows = _result(tmp_path / "f")
    assert finished_rows == straight_rows
    assert finished["last_k_score_per_seed"] == straight["last_k_score_per_seed"]
