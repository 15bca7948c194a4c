"""experiments/run_leg.sh with a run larger than one call ships: the leg packs it and ships the first pieces,
`--ship` the rest over later calls, and a fresh machine that receives them over several `--stage` calls and
a last slot resumes it to the uninterrupted run's result. The limits are scaled down (SHIP_LIMIT, PIECE)."""

import json
import os
import pathlib
import re
import shutil
import subprocess
import sys

import pytest

from tests.helpers import write_tiny_hopper

REPO = pathlib.Path(__file__).resolve().parents[1]
FLAGS = (
    "--algo=bc --num_seeds=2 --epochs=4 --steps_per_epoch=5 --batch_size=16 --eval_episodes=1 --eval_every=2 "
    "--last_k=1 --checkpoint_every=1 --eval_backend=cpu --compilation_cache="
).split()


def _call(machine: pathlib.Path, out: pathlib.Path, args: list[str], carry: list[pathlib.Path] = (), **env) -> str:
    """One call on 'machine' (its root folder: runs_carry/ holds ``carry``; LEG_TMP its /tmp)."""
    (machine / "tmp").mkdir(parents=True, exist_ok=True)
    shutil.rmtree(machine / "runs_carry", ignore_errors=True)
    (machine / "runs_carry").mkdir()
    for piece in carry:
        shutil.copy(piece, machine / "runs_carry")
    shutil.rmtree(out, ignore_errors=True)
    out.mkdir(parents=True)
    path = f"{pathlib.Path(sys.executable).parent}{os.pathsep}{os.environ['PATH']}"  # python3: this interpreter
    full_env = {**os.environ, "PATH": path, "PYTHONPATH": str(REPO), "OUT": str(out), "LEG_TMP": str(machine / "tmp")}
    proc = subprocess.run(
        ["bash", str(REPO / "experiments" / "run_leg.sh"), *args],
        cwd=machine,
        env={**full_env, "SHIP_LIMIT": "20000", "PIECE": "64k", "MARGIN": "5", **env},
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr
    return proc.stdout


@pytest.mark.slow
def test_a_run_too_large_for_one_call_leaves_over_several_and_resumes_elsewhere(tmp_path):
    data = write_tiny_hopper(tmp_path / "hopper_medium-v2.hdf5")
    leg = ["leg", "300", *FLAGS]
    a, b = tmp_path / "a", tmp_path / "b"
    out = _call(a, tmp_path / "out0", [*leg, "--stop_after=2"], DS=str(data))
    assert "more than one call ships: packed" in out
    pieces = sorted((tmp_path / "out0").glob("leg.tgz.part*"))
    assert len(pieces) == 4  # the first four with the slot's own call
    calls = 1
    while re.search(r", (\d+) left", out).group(1) != "0":  # the rest, four a call
        out = _call(a, tmp_path / f"out{calls}", ["--ship", "leg"])
        pieces += sorted((tmp_path / f"out{calls}").glob("leg.tgz.part*"))
        calls += 1
    names = [p.name for p in pieces]
    assert calls > 2 and len(set(names)) == len(names) and names == sorted(names)  # each piece once, in order

    half = len(pieces) // 2  # a fresh machine: half the pieces staged, the rest with the slot
    _call(b, tmp_path / "stage", ["--stage"], carry=pieces[:half])
    out = _call(b, tmp_path / "slot", leg, carry=pieces[half:], DS=str(data))
    assert f"restored leg from {len(pieces)} pieces" in out
    _call(tmp_path / "c", tmp_path / "straight", leg, DS=str(data))  # never interrupted

    def result(machine):
        run = machine / "tmp" / "runs" / "leg"
        return json.loads((run / "summary.json").read_text()), (run / "metrics.jsonl").read_text()

    (resumed, resumed_rows), (straight, straight_rows) = result(b), result(tmp_path / "c")
    assert resumed_rows == straight_rows
    assert resumed["last_k_score_per_seed"] == straight["last_k_score_per_seed"]
    assert resumed["calls"] == 2 and straight["calls"] == 1
