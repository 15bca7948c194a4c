"""experiments.bench_train reports metrics that do not depend on how often it times the program."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent


def _bench(tmp_path, repeats: int) -> dict:
    out = tmp_path / f"r{repeats}.json"
    cmd = [
        sys.executable,
        "-m",
        "experiments.bench_train",
        "--tiny",
        "--algos=bc",
        "--variants=alone",
        "--seeds=1",
        "--updates=20",
        f"--repeats={repeats}",
        f"--out={out}",
    ]
    env = {**os.environ, "JAX_PLATFORMS": "cpu"}
    subprocess.run(cmd, check=True, capture_output=True, cwd=ROOT, env=env)
    return json.loads(out.read_text())["rows"][0]


# slow: a benchmark script's smoke run; the updates themselves are tested in tests/test_algos_*.py
@pytest.mark.slow
def test_metrics_are_the_first_updates_whatever_the_repeats(tmp_path):
    # The timed runs continue from the warm-up's state; the reported metrics are the warm-up's own, so a
    # row timed once and one timed three times on the same data and keys report the same numbers.
    one, three = _bench(tmp_path, 1), _bench(tmp_path, 3)
    assert one["metrics_of_updates"] == three["metrics_of_updates"] == [1, 20]
    assert len(three["run_s_all"]) == 3
    assert one["mean_metrics"] == three["mean_metrics"]
    assert one["metrics_finite"] and three["metrics_finite"]
