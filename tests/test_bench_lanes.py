"""experiments.bench_lanes times the trainer's lane program, with the one-cell program as its baseline."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent


@pytest.mark.slow  # a benchmark script's smoke run (~15 s); the lane program itself: tests/test_lanes.py
def test_rows_per_cell_count_with_the_one_cell_baseline(tmp_path):
    out = tmp_path / "lanes.json"
    cmd = [sys.executable, "-m", "experiments.bench_lanes", "--tiny", "--algos=iql", "--variants=alone"]
    cmd += ["--cells=1,3", "--seeds=2", "--updates=10", "--repeats=1", "--dataset_size=500", f"--out={out}"]
    subprocess.run(cmd, check=True, capture_output=True, cwd=ROOT, env={**os.environ, "JAX_PLATFORMS": "cpu"})
    one, three = json.loads(out.read_text())["rows"]
    assert (one["cells"], one["lanes"], one["traced_fields"]) == (1, 2, [])
    # three cells: six lanes, IQL's expectile traced per lane (its first lane field)
    assert (three["cells"], three["lanes"], three["traced_fields"]) == (3, 6, ["expectile"])
    assert three["updates_per_s_aggregate"] == pytest.approx(three["updates_per_s_per_lane"] * 6, rel=1e-3)
    assert one["aggregate_gain_over_one_cell"] == 1.0 and three["aggregate_gain_over_one_cell"] > 0
