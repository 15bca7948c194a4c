"""experiments.bench_eval_overlap trains one program with curve evaluation in line and in the background."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from tests.helpers import write_tiny_hopper

ROOT = Path(__file__).resolve().parent.parent


@pytest.mark.slow  # a benchmark script's smoke run (~20 s); the background evaluation itself: tests/test_train.py
def test_both_modes_train_the_same_run_and_report_their_waiting(tmp_path):
    data = write_tiny_hopper(tmp_path / "hopper_medium-v2.hdf5")
    out = tmp_path / "overlap.json"
    cmd = [sys.executable, "-m", "experiments.bench_eval_overlap", "--tasks=hopper-medium-v2", f"--dataset={data}"]
    cmd += ["--num_seeds=2", "--epochs=6", "--steps_per_epoch=5", "--batch_size=16", "--eval_every=2"]
    cmd += ["--eval_group=2", "--eval_episodes=1", "--last_k=1", f"--workdir={tmp_path / 'runs'}", f"--out={out}"]
    proc = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, env={**os.environ, "JAX_PLATFORMS": "cpu"})
    assert proc.returncode == 0, proc.stderr[-3000:]
    doc = json.loads(out.read_text())
    background, waiting = doc["rows"]
    assert (background["mode"], waiting["mode"]) == ("background", "waiting")
    assert background["lanes"] == waiting["lanes"] == 2
    # on a CPU both modes' policies run on the same device: the same scores
    assert background["last_k_score_per_cell"] == waiting["last_k_score_per_cell"]
    assert waiting["eval_wait_s"] == pytest.approx(waiting["eval_s"], rel=0.05, abs=0.05)  # it waited for all
    assert 0 < background["eval_wait_s"] <= background["eval_s"] + 0.05
    assert str(tmp_path) not in doc["command"] and "--workdir=<workdir>" in doc["command"]
    assert doc["card"] == "CPU" and "| background |" in proc.stdout and "| waiting |" in proc.stdout
