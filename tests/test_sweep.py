"""cocoa_jax.train.sweep: the order of work, per-cell configs, skip / stop / resume, model reuse between
cells, and a real two-cell study whose results experiments.paper_table reads."""

import json
import subprocess
import sys

import numpy as np
import pytest

from cocoa_jax.networks import NetConfig
from cocoa_jax.train import sweep
from experiments import paper_table
from tests.helpers import TINY_RUN, write_hopper_tasks, write_tiny_hopper


def test_order_of_work_and_bad_cells():
    todo = sweep.cells(["cql", "iql", "mopo"], ["alone", "cocoa"], ["hopper-random-v2", "hopper-medium-v2"])
    names = [c.name for c in todo]
    assert names[:4] == [
        "iql-alone-hopper-medium-v2",
        "iql-cocoa-hopper-medium-v2",
        "mopo-alone-hopper-medium-v2",
        "mopo-cocoa-hopper-medium-v2",
    ]
    assert names[-2:] == ["cql-cocoa-hopper-medium-v2", "cql-cocoa-hopper-random-v2"]  # the slowest last
    assert len(set(names)) == 12
    assert len(sweep.D4RL12) == 12 and "walker2d-medium-replay-v2" in sweep.D4RL12
    with pytest.raises(ValueError, match="algo='td3'"):
        sweep.Cell("td3", "alone", "hopper-medium-v2")
    with pytest.raises(ValueError, match="variant='both'"):
        sweep.Cell("iql", "both", "hopper-medium-v2")


def test_cell_config_takes_each_algorithms_defaults():
    base = {"num_seeds": 2, "epochs": None}
    bc = sweep.cell_config(base, sweep.Cell("bc", "alone", "hopper-medium-v2"))
    iql = sweep.cell_config(base, sweep.Cell("iql", "cocoa", "walker2d-medium-v2"))
    assert (bc.algo, bc.cocoa, bc.epochs, bc.num_seeds) == ("bc", False, 200, 2)
    assert (iql.algo, iql.cocoa, iql.task, iql.epochs) == ("iql", True, "walker2d-medium-v2", 1000)
    ablation = sweep.cell_config(base, sweep.Cell("cql", "cocoa_heuristic", "hopper-medium-expert-v2"))
    assert (ablation.cocoa, ablation.anchor_mode) == (True, "heuristic")  # +COCOA w/o anchor seeking
    assert not sweep._needs_models(ablation)  # it fits nothing, so it takes no other run's models either
    with pytest.raises(ValueError, match=r"sets \['task'\]"):
        sweep.cell_config({"task": "x"}, sweep.Cell("bc", "alone", "hopper-medium-v2"))


class FakeTrain:
    """Stands in for train(): records its calls, writes what the sweep looks at, and is interrupted once in
    the cell named ``interrupt``."""

    def __init__(self, interrupt=None):
        self.calls, self.interrupt = [], interrupt

    def __call__(self, cfg, run_dir, progress, time_budget_s):
        self.calls.append((run_dir.name, cfg.cocoa_models_from))
        run_dir.mkdir(parents=True, exist_ok=True)
        (run_dir / "config.json").write_text(json.dumps({"train": {"cocoa_models_from": cfg.cocoa_models_from}}))
        if cfg.cocoa or cfg.algo in ("mopo", "mobile"):
            (run_dir / "checkpoints" / "cocoa_models").mkdir(parents=True, exist_ok=True)
        (run_dir / "metrics.jsonl").write_text(json.dumps({"epoch": 1, "score": [1.0, 2.0]}) + "\n")
        if run_dir.name == self.interrupt:
            self.interrupt = None
            return {"complete": False, "epoch": 3, "workdir": str(run_dir)}
        return {
            "complete": True,
            "algo": cfg.algo,
            "cocoa": cfg.cocoa,
            "task": cfg.task,
            "last_k_score_per_seed": [1.0, 2.0],
            "workdir": str(run_dir),
        }


def test_stop_resume_skip_and_model_reuse(tmp_path):
    todo = sweep.cells(["cql", "mopo"], ["alone", "cocoa"], ["hopper-medium-v2"])
    assert [c.name for c in todo] == [
        "mopo-alone-hopper-medium-v2",
        "mopo-cocoa-hopper-medium-v2",
        "cql-alone-hopper-medium-v2",
        "cql-cocoa-hopper-medium-v2",
    ]
    fake = FakeTrain(interrupt="cql-alone-hopper-medium-v2")
    out = sweep.run_sweep({"num_seeds": 2}, todo, tmp_path, progress=False, train_fn=fake)
    assert out.done == ["mopo-alone-hopper-medium-v2", "mopo-cocoa-hopper-medium-v2"]
    assert out.stopped == "cql-alone-hopper-medium-v2"
    assert out.left == ["cql-alone-hopper-medium-v2", "cql-cocoa-hopper-medium-v2"]
    # MOPO+COCOA fits its own models: MOPO alone's forward ensemble is not enough for +COCOA
    assert fake.calls[1] == ("mopo-cocoa-hopper-medium-v2", None)

    again = sweep.run_sweep({"num_seeds": 2}, todo, tmp_path, progress=False, train_fn=fake, command="python -m x")
    assert again.skipped == ["mopo-alone-hopper-medium-v2", "mopo-cocoa-hopper-medium-v2"]
    assert again.done == ["cql-alone-hopper-medium-v2", "cql-cocoa-hopper-medium-v2"] and not again.left
    # the interrupted cell resumed (called again, same directory); CQL+COCOA reads its transitions as
    # MOPO does not (another data convention), so it fits its own models too
    assert [c[0] for c in fake.calls[2:]] == ["cql-alone-hopper-medium-v2"] * 2 + ["cql-cocoa-hopper-medium-v2"]
    assert fake.calls[-1][1] is None

    result = json.loads((tmp_path / "results" / "mopo-cocoa-hopper-medium-v2" / "summary.json").read_text())
    assert result["cell"] == {"algo": "mopo", "variant": "cocoa", "task": "hopper-medium-v2"}
    assert result["config"]["num_seeds"] == 2 and result["run"] == "runs/mopo-cocoa-hopper-medium-v2"
    assert {"commit", "card", "jax"} <= set(result) and "workdir" not in result
    assert (tmp_path / "results" / "mopo-cocoa-hopper-medium-v2" / "metrics.jsonl").exists()
    assert "command" not in result  # none given; a cell finished by the second call records its command
    cql = json.loads((tmp_path / "results" / "cql-alone-hopper-medium-v2" / "summary.json").read_text())
    assert cql["command"] == "python -m x"


def test_models_reused_by_a_later_cell_of_the_same_data(tmp_path):
    # MOPO and MOBILE read the data alike: MOBILE+COCOA takes MOPO+COCOA's models, MOBILE alone its
    # forward ensemble; a run directory started earlier keeps the source it began with
    todo = sweep.cells(["mopo", "mobile"], ["cocoa", "alone"], ["hopper-medium-v2"])
    fake = FakeTrain()
    sweep.run_sweep({"num_seeds": 2}, todo, tmp_path, progress=False, train_fn=fake)
    src = str(tmp_path / "runs" / "mopo-alone-hopper-medium-v2")
    cocoa_src = str(tmp_path / "runs" / "mopo-cocoa-hopper-medium-v2")
    assert dict(fake.calls) == {
        "mopo-alone-hopper-medium-v2": None,
        "mopo-cocoa-hopper-medium-v2": None,
        "mobile-alone-hopper-medium-v2": src,
        "mobile-cocoa-hopper-medium-v2": cocoa_src,
    }


def test_a_real_two_cell_study_feeds_the_table(tmp_path):
    data = write_tiny_hopper(tmp_path / "hopper_medium-v2.hdf5")
    base = dict(
        TINY_RUN, checkpoint_every=1, dataset=str(data), algo_overrides=(("net", NetConfig(hidden_dims=(16, 16))),)
    )
    todo = sweep.cells(["bc", "iql"], ["alone"], ["hopper-medium-v2"])
    out = sweep.run_sweep(base, todo, tmp_path / "study", progress=False)
    assert out.done == ["iql-alone-hopper-medium-v2", "bc-alone-hopper-medium-v2"] and not out.left
    cells = paper_table.load_cells(tmp_path / "study" / "results")
    assert set(cells) == {("bc", "alone", "hopper-medium"), ("iql", "alone", "hopper-medium")}
    assert all(len(c.scores) == 2 and c.complete and c.curve is not None for c in cells.values())
    assert "| hopper-medium |" in paper_table.render(cells, n_boot=100)


def test_a_lane_study_packs_cells_into_one_program_and_cuts_each_cells_result(tmp_path, monkeypatch):
    (tmp_path / "d4rl").mkdir()
    monkeypatch.setenv("D4RL_DATASET_DIR", str(write_hopper_tasks(tmp_path / "d4rl")))
    base = dict(TINY_RUN, algo_overrides=(("net", NetConfig(hidden_dims=(16, 16))),))
    tasks = ["hopper-medium-v2", "hopper-medium-replay-v2"]
    todo = sweep.cells(["iql"], ["alone"], tasks, grid={"expectile": [0.7, 0.9]})
    names = [c.name for c in todo]
    assert "iql-alone-hopper-medium-replay-v2-expectile=0.9" in names and len(names) == 4
    assert [len(g) for g in sweep.lane_groups(base, todo)] == [4]  # two tasks × two expectiles: one program
    out = sweep.run_sweep(base, todo, tmp_path / "lanes", progress=False, lanes=True)
    assert sorted(out.done) == sorted(names) and not out.left
    (group_dir,) = (tmp_path / "lanes" / "runs").iterdir()
    assert group_dir.name.startswith("iql-alone-hopper-4lanes-")
    again = sweep.run_sweep(base, todo, tmp_path / "lanes", progress=False, lanes=True)
    assert sorted(again.skipped) == sorted(names) and not again.done
    found = paper_table.read_cells(tmp_path / "lanes" / "results")  # grid points are cells of the table too
    assert sorted((c.task, c.point) for c in found) == [
        (t, f"expectile={e}") for t in ("hopper-medium", "hopper-medium-replay") for e in (0.7, 0.9)
    ]
    assert all(c.picked_from == 2 for c in paper_table.table_cells(found).values())

    # one of those cells the usual way, alone: the same scores and the same curve
    cell = next(c for c in todo if c.name == "iql-alone-hopper-medium-replay-v2-expectile=0.9")
    sweep.run_sweep(base, [cell], tmp_path / "alone", progress=False)
    read = lambda root, f: (root / "results" / cell.name / f).read_text()  # noqa: E731
    lane, alone = (json.loads(read(tmp_path / r, "summary.json")) for r in ("lanes", "alone"))
    np.testing.assert_allclose(lane["last_k_score_per_seed"], alone["last_k_score_per_seed"], rtol=1e-4)
    assert lane["lane_group"]["run"] == group_dir.name and lane["lane_group"]["lanes"] == [6, 8]
    assert lane["config"] == alone["config"] and lane["data"]["sha256"] == alone["data"]["sha256"]
    for r_lane, r_alone in zip(
        *(map(json.loads, read(tmp_path / r, "metrics.jsonl").splitlines()) for r in ("lanes", "alone")), strict=True
    ):
        for k, v in r_alone["metrics"].items():
            np.testing.assert_allclose(r_lane["metrics"][k], v, rtol=2e-5, atol=1e-6)
        for key in ("score", "return", "length"):  # the curve's rows, cut to the cell's two lanes
            assert (key in r_lane) == (key in r_alone)
            if key in r_alone:
                np.testing.assert_allclose(r_lane[key], r_alone[key], rtol=1e-4)


def test_the_sweep_records_its_command_without_machine_paths():
    code = (
        "from experiments import train; argv = ['sweep.py', '--algos=bc', '--workdir=/abs/study', "
        "'--dataset=rel/x.hdf5', '--lanes']; print(train.command_line('experiments.sweep', argv))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == ("python -m experiments.sweep --algos=bc --workdir=<workdir> --dataset=rel/x.hdf5 --lanes")


def test_a_sweep_reads_its_provenance_once_when_it_starts(tmp_path, monkeypatch):
    # the commit checked out while a long sweep runs is not the code that ran: every cell of one call
    # carries what was there at its start
    reads = iter(range(1, 100))
    monkeypatch.setattr(sweep, "provenance", lambda: {"commit": f"c{next(reads)}", "card": "CPU", "jax": "x"})
    todo = sweep.cells(["bc", "iql"], ["alone"], ["hopper-medium-v2"])
    sweep.run_sweep({"num_seeds": 2}, todo, tmp_path, progress=False, train_fn=FakeTrain())
    commits = {json.loads((tmp_path / "results" / c.name / "summary.json").read_text())["commit"] for c in todo}
    assert commits == {"c1"}
    # the real one names this checkout's commit, marked +dirty where tracked files differ from it
    here = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True).stdout.strip()
    monkeypatch.undo()
    real = sweep.provenance()
    assert real["card"] == "CPU"  # the tests run on the CPU backend
    if here:
        assert real["commit"].split("+")[0] == here
