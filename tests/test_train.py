"""The vmapped trainer: kill/resume equals an uninterrupted run; vmapped seeds equal seeds run alone."""

import dataclasses
import json
import pathlib
import subprocess
import sys
import threading
import time

import jax
import jax.numpy as jnp
import numpy as np
import orbax.checkpoint as ocp
import pytest

from cocoa_jax import data
from cocoa_jax.cocoa.pipeline import cocoa_state_template
from cocoa_jax.networks import NetConfig
from cocoa_jax.run_io import CheckpointStore, jsonable
from cocoa_jax.train import TrainConfig, scan_mean_metrics, train
from tests.helpers import final_states, log_rows, write_tiny_hopper

REPO = pathlib.Path(__file__).resolve().parents[1]
TINY_IQL = (("net", NetConfig(hidden_dims=(16, 16), init="orthogonal")),)
TINY_BC = (("net", NetConfig(hidden_dims=(16, 16))),)


@pytest.fixture(scope="module")
def hopper_file(tmp_path_factory):
    return write_tiny_hopper(tmp_path_factory.mktemp("data") / "hopper_medium-v2.hdf5")


def _cfg(path, **kw):
    base = dict(
        algo="iql",
        task="hopper-medium-v2",
        num_seeds=2,
        epochs=4,
        steps_per_epoch=5,
        batch_size=16,
        eval_episodes=2,
        eval_every=2,
        last_k=1,
        checkpoint_every=2,
        eval_backend="cpu",
        dataset=str(path),
        algo_overrides=TINY_IQL,
    )
    base.update(kw)
    return TrainConfig(**base)


def test_kill_and_resume_equals_straight_run(hopper_file, tmp_path):
    cfg = _cfg(hopper_file)
    straight = train(cfg, tmp_path / "straight", progress=False)
    assert straight["complete"]

    part = train(cfg, tmp_path / "resumed", progress=False, stop_after=3)  # "killed" after epoch 3
    assert part == {"complete": False, "epoch": 3, "workdir": str(tmp_path / "resumed")}
    assert [r["epoch"] for r in log_rows(tmp_path / "resumed")] == [1, 2, 3]
    # Resuming under other settings is refused before any state is restored; the files stay intact.
    with pytest.raises(ValueError, match=r"config.json: .*differs in \['batch_size', 'num_seeds'\]"):
        train(_cfg(hopper_file, batch_size=8, num_seeds=3), tmp_path / "resumed", progress=False)
    train(_cfg(hopper_file, checkpoint_every=1), tmp_path / "resumed", progress=False, stop_after=0)
    resumed = train(cfg, tmp_path / "resumed", progress=False)

    assert log_rows(tmp_path / "resumed") == log_rows(tmp_path / "straight")  # metrics, scores, every epoch
    assert resumed["last_k_score_per_seed"] == straight["last_k_score_per_seed"]
    assert resumed["best_score_per_seed"] == straight["best_score_per_seed"]
    # "best" (CORL's protocol): per seed, the maximum over the curve's and the last k evaluations.
    evals = [r["score"] for r in log_rows(tmp_path / "straight") if "score" in r] + straight["last_k_score_per_epoch"]
    np.testing.assert_allclose(straight["best_score_per_seed"], np.max(evals, axis=0))
    assert len(evals) == 2  # epoch 2 (curve) and epoch 4 (last k = 1)
    a, _ = final_states(cfg, tmp_path / "straight")
    b, meta = final_states(cfg, tmp_path / "resumed")
    assert meta["epoch"] == 4
    # The summary's seconds are the run's totals over the calls that saved (stop_after=0 saved nothing):
    # epochs 1-3, then 4; each call's first epoch compiles, so epochs 2 and 3 alone are timed as training.
    assert straight["calls"] == 1 and straight["timings"] == straight["timings_this_call"]
    assert resumed["calls"] == meta["cost"]["calls"] == 2 and meta["cost"]["train_epochs"] == 2
    total, this_call = resumed["timings"], resumed["timings_this_call"]
    assert total["compile_s"] > this_call["compile_s"] > 0 and this_call["train_s"] == 0 < total["train_s"]
    # The last checkpoint precedes only the final last-k evaluation and its own save's seconds.
    evals = ("eval_s", "eval_wait_s", "save_s")
    assert {k: v for k, v in total.items() if k not in evals} == {
        k: v for k, v in meta["cost"]["timings"].items() if k not in evals
    }
    assert resumed["updates_per_s_per_seed"] == pytest.approx(cfg.steps_per_epoch * 2 / total["train_s"])
    jax.tree.map(np.testing.assert_array_equal, a, b)
    # The run wrote its artefacts.
    for name in ("config.json", "summary.json", "metrics.csv", "learning_curve.png"):
        assert (tmp_path / "straight" / name).is_file(), name
    assert any((tmp_path / "straight" / "tb").iterdir())
    rows = log_rows(tmp_path / "straight")
    assert "score" in rows[1] and "score" not in rows[0]  # eval_every=2; epoch 4 is the last-k window
    assert len(rows[1]["score"]) == 2 and np.all(np.isfinite(rows[1]["metrics"]["value_loss"]))
    # each seed's mean episode length over its 2 episodes: whole steps / 2, within the env's time limit
    assert len(rows[1]["length"]) == 2 and all(1 <= n <= 1000 and (2 * n).is_integer() for n in rows[1]["length"])


def test_grouped_curve_evaluation_resumes_mid_group(hopper_file, tmp_path):
    # eval epochs 2, 4, 6 (8 is the last-k window); groups of 2: {2, 4} scored at epoch 4, {6} at 6.
    cfg = _cfg(hopper_file, epochs=8, eval_group=2, checkpoint_every=3)
    straight = train(cfg, tmp_path / "straight", progress=False)
    rows = log_rows(tmp_path / "straight")
    assert [r["epoch"] for r in rows if "score" in r] == [2, 4, 6]

    part = train(cfg, tmp_path / "resumed", progress=False, stop_after=3)  # epoch 2's group is pending
    assert [r["epoch"] for r in log_rows(tmp_path / "resumed")] == [1]  # rows 2-3 wait for the group's scores
    _, meta = final_states(cfg, tmp_path / "resumed")
    assert part["epoch"] == meta["epoch"] == 3 and meta["pending_evals"] == [2]
    resumed = train(cfg, tmp_path / "resumed", progress=False)
    assert log_rows(tmp_path / "resumed") == rows
    assert resumed["last_k_score_per_seed"] == straight["last_k_score_per_seed"]

    # A time-budget stop (a budget of 0 s: after the first epoch of the call) scores the pending group
    # early, so its checkpoint holds no curve snapshots; the run still ends as the straight one.
    train(cfg, tmp_path / "budget", progress=False, stop_after=2)
    part = train(cfg, tmp_path / "budget", progress=False, time_budget_s=0.0)
    _, meta = final_states(cfg, tmp_path / "budget")
    assert part["epoch"] == meta["epoch"] == 3 and meta["pending_evals"] == []
    assert log_rows(tmp_path / "budget") == rows[:3]  # epoch 2 scored alone, as in its group of the straight run
    budget = train(cfg, tmp_path / "budget", progress=False)
    assert log_rows(tmp_path / "budget") == rows
    assert budget["last_k_score_per_seed"] == straight["last_k_score_per_seed"]

    # Grouping changes when scores are computed, never the training itself.
    ungrouped = _cfg(hopper_file, epochs=8, eval_group=1, checkpoint_every=3)
    train(ungrouped, tmp_path / "ungrouped", progress=False)
    a, _ = final_states(cfg, tmp_path / "straight")
    b, _ = final_states(ungrouped, tmp_path / "ungrouped")
    jax.tree.map(np.testing.assert_array_equal, a, b)
    assert [r["metrics"] for r in log_rows(tmp_path / "ungrouped")] == [r["metrics"] for r in rows]


class _Killed(Exception):
    pass


def test_background_evaluation_equals_waiting_for_it_and_resumes_a_group_in_flight(hopper_file, tmp_path, monkeypatch):
    # eval epochs 2, 4, 6 (8 is the last-k window); groups of 2: {2, 4} submitted at 4, {6} at 6.
    cfg = _cfg(hopper_file, epochs=8, eval_group=2, checkpoint_every=1, async_eval=True)  # auto: off on a CPU
    waited = train(dataclasses.replace(cfg, async_eval=False), tmp_path / "waited", progress=False)
    rows = log_rows(tmp_path / "waited")
    assert waited["timings"]["eval_wait_s"] == pytest.approx(waited["timings"]["eval_s"], rel=0.05, abs=0.05)
    # the parts of the wall-clock that the run waits for, each counted once (eval_s may overlap training)
    parts = ("compile_s", "train_s", "eval_wait_s", "cocoa_fit_s", "anchors_s", "save_s", "setup_s")
    assert waited["timings"]["setup_s"] > 0 and sum(waited["timings"][k] for k in parts) <= waited["wall_s"]

    from cocoa_jax.train import curve, loop

    call, one_epoch = curve.Evaluator.__call__, loop._one_epoch

    def slow_eval(self, pp, keys):  # a curve group's evaluation as long as 1.5 epochs
        if threading.current_thread() is not threading.main_thread():
            time.sleep(0.6)
        return call(self, pp, keys)

    def slow_epoch(*args):
        time.sleep(0.4)
        return one_epoch(*args)

    monkeypatch.setattr(curve.Evaluator, "__call__", slow_eval)
    monkeypatch.setattr(loop, "_one_epoch", slow_epoch)
    background = train(cfg, tmp_path / "background", progress=False)
    monkeypatch.setattr(loop, "_one_epoch", one_epoch)
    assert log_rows(tmp_path / "background") == rows  # every score, length and metric, in order
    assert background["last_k_score_per_seed"] == waited["last_k_score_per_seed"]
    # both curve groups ({2, 4}, {6}) were evaluated while the next two epochs trained
    t = background["timings"]
    assert t["eval_s"] >= 1.2 and t["eval_wait_s"] < 0.5 * t["eval_s"]

    # Killed after the checkpoint of an epoch while the group {2, 4} is under evaluation: it is saved as
    # pending, and the resumed run evaluates it again with the same keys.
    save = CheckpointStore.save
    seen = []

    def save_then_kill(self, step, tree, meta):
        save(self, step, tree, meta)
        seen.append((step, meta["pending_evals"], meta["inflight_evals"]))
        if meta["inflight_evals"]:
            raise _Killed

    monkeypatch.setattr(CheckpointStore, "save", save_then_kill)
    with pytest.raises(_Killed):
        train(cfg, tmp_path / "killed", progress=False)
    step, pending, k = seen[-1]
    assert step >= 4 and pending[:k] == [2, 4]
    assert [r["epoch"] for r in log_rows(tmp_path / "killed")] == [1]  # rows 2.. wait for the group's scores
    monkeypatch.setattr(CheckpointStore, "save", save)
    resumed = train(cfg, tmp_path / "killed", progress=False)
    assert log_rows(tmp_path / "killed") == rows
    assert resumed["last_k_score_per_seed"] == waited["last_k_score_per_seed"]
    a, _ = final_states(cfg, tmp_path / "waited")
    b, _ = final_states(cfg, tmp_path / "killed")
    jax.tree.map(np.testing.assert_array_equal, a, b)


def test_automatic_eval_group():
    run = dict(task="hopper-medium-v2", epochs=1000, eval_every=10, last_k=10, eval_episodes=10)
    assert len(TrainConfig(**run).eval_epochs()) == 99  # epochs 10..990; 991-1000 are the last-k window
    assert TrainConfig(num_seeds=4, **run).curve_group_size() == 26  # ceil(1024 / 40)
    assert TrainConfig(num_seeds=16, **run).curve_group_size() == 10  # 640 episodes already; floor 10
    assert TrainConfig(num_seeds=1, **run).curve_group_size() == 99  # capped at the curve's evaluations
    assert TrainConfig(num_seeds=4, eval_backend="cpu", **run).curve_group_size() == 26  # either evaluator
    assert TrainConfig(num_seeds=4, eval_group=3, **run).curve_group_size() == 3
    assert TrainConfig(num_seeds=1, epochs=5, eval_every=10, last_k=1).curve_group_size() == 1
    # The group's actors stay under MAX_CURVE_BUFFER_BYTES (256 MiB): 4 seeds x 20 MiB -> 3 snapshots.
    assert TrainConfig(num_seeds=4, **run).curve_group_size(actor_bytes=20 * 2**20) == 3
    assert TrainConfig(num_seeds=4, **run).curve_group_size(actor_bytes=250_000) == 26  # IQL's actor
    assert TrainConfig(num_seeds=4, eval_group=7, **run).curve_group_size(actor_bytes=2**30) == 7
    with pytest.raises(ValueError, match="eval_group"):
        TrainConfig(eval_group=0)


def test_run_defaults_follow_the_kit_scripts():
    """OfflineRL-Kit run_example/: run_bc.py trains 200 epochs with 20 evaluation episodes, CQL and IQL 1000 with 10;
    explicit values win, and the resolved numbers are what the run records."""
    assert (TrainConfig(algo="bc").epochs, TrainConfig(algo="bc").eval_episodes) == (200, 20)
    for algo in ("cql", "iql"):
        assert (TrainConfig(algo=algo).epochs, TrainConfig(algo=algo).eval_episodes) == (1000, 10)
    given = TrainConfig(algo="bc", epochs=7, eval_episodes=3)
    assert (given.epochs, given.eval_episodes) == (7, 3)
    assert dataclasses.replace(TrainConfig(algo="bc"), num_seeds=2).eval_episodes == 20
    assert {k: jsonable(TrainConfig(algo="bc"))[k] for k in ("epochs", "eval_episodes")} == {
        "epochs": 200,
        "eval_episodes": 20,
    }
    assert TrainConfig(algo="iql").algo_config().num_epochs == 1000  # the cosine schedule spans the run
    # ... stepped once per epoch of this run: lr0·½(1 + cos(π·e/E)) for update counts in epoch e (from 0)
    sched = TrainConfig(algo="iql", epochs=4, steps_per_epoch=3).algo_config().actor_schedule()
    want = [3e-4 * 0.5 * (1 + np.cos(np.pi * (c // 3) / 4)) for c in range(12)]
    np.testing.assert_allclose([float(sched(c)) for c in range(12)], want, rtol=1e-6)
    with pytest.raises(ValueError, match="eval_episodes must be >= 1"):
        TrainConfig(algo="bc", eval_episodes=0)
    # the CLI leaves them to the config unless given
    runs = "c.epochs, c.eval_episodes"
    # --layernorm switches LN on in the algorithm's own networks and changes nothing else
    nets = "n.layernorm, n.init, *n.hidden_dims"
    cases = (
        (["--algo=bc"], runs, "200 20"),
        (["--algo=cql"], runs, "1000 10"),
        (["--algo=bc", "--eval_episodes=4"], runs, "200 4"),
        (["--algo=iql"], nets, "False orthogonal 256 256"),
        (["--algo=iql", "--layernorm"], nets, "True orthogonal 256 256"),
        (["--algo=cql", "--layernorm"], nets, "True torch 256 256 256"),
        # the dynamics' revert rule: COCOA's per-epoch revert unless the flag says upstream's
        (["--algo=mopo"], "c.cocoa_pipeline.dynamics_revert_each_epoch", "True"),
        (["--algo=mopo", "--nodynamics_revert_each_epoch"], "c.cocoa_pipeline.dynamics_revert_each_epoch", "False"),
    )
    got = _cli_configs([(args, fields) for args, fields, _ in cases])
    assert got == [want.split() for _, _, want in cases]


def _cli_configs(cases: list[tuple[list[str], str]]) -> list[list[str]]:
    """Per case ``(args, fields)``: ``print(fields)`` with ``c = experiments.train.build_config()`` under
    ``args`` (the flags reset to their defaults first) and ``n`` its networks' config; in one fresh process,
    since experiments.train and experiments.train_behavior define clashing absl flags."""
    lines = ["from absl import flags", "from experiments import train as t"]
    for args, fields in cases:
        lines += [
            "flags.FLAGS.unparse_flags()",
            f"flags.FLAGS(['x', '--workdir=w', *{args!r}])",
            f"c = t.build_config(); n = c.algo_config().net_config(); print({fields})",
        ]
    out = subprocess.run([sys.executable, "-c", "\n".join(lines)], capture_output=True, text=True, cwd=REPO)
    assert out.returncode == 0, out.stderr
    return [line.split() for line in out.stdout.splitlines()]


def test_only_iql_scales_the_rewards(hopper_file):
    """OfflineRL-Kit run_iql.py (normalize_rewards): IQL trains on r·1000/(R_max − R_min); BC and CQL on the
    dataset's rewards."""
    from cocoa_jax.train import load_raw, prepare_transitions

    raw, _ = load_raw(_cfg(hopper_file))
    out = {
        algo: prepare_transitions(_cfg(hopper_file, algo=algo, algo_overrides=()), raw) for algo in ("bc", "cql", "iql")
    }
    _, factor = data.scale_rewards_by_return_range(out["cql"][0])
    assert "reward_scale" not in out["bc"][1] and "reward_scale" not in out["cql"][1]
    assert out["iql"][1]["reward_scale"] == pytest.approx(factor) and abs(factor - 1.0) > 1e-3
    np.testing.assert_array_equal(out["bc"][0].rewards, out["cql"][0].rewards)
    np.testing.assert_allclose(out["iql"][0].rewards, out["cql"][0].rewards * factor, rtol=1e-6)


def test_resume_keeps_the_started_eval_group(hopper_file, tmp_path):
    # A run started with groups of 2 resumes with the default (None) in groups of 2, whatever the
    # backend would pick now, and records the size it used.
    cfg = _cfg(hopper_file, epochs=8, eval_group=2, checkpoint_every=3)
    train(cfg, tmp_path / "straight", progress=False)
    train(cfg, tmp_path / "resumed", progress=False, stop_after=3)
    train(_cfg(hopper_file, epochs=8, checkpoint_every=3), tmp_path / "resumed", progress=False)
    assert log_rows(tmp_path / "resumed") == log_rows(tmp_path / "straight")
    saved = json.loads((tmp_path / "resumed" / "config.json").read_text())["train"]
    assert saved["eval_group"] == 2
    train(_cfg(hopper_file, epochs=4, eval_every=1, last_k=1), tmp_path / "fresh", progress=False)
    assert json.loads((tmp_path / "fresh" / "config.json").read_text())["train"]["eval_group"] == 3  # all of 1-3


def test_vmapped_seeds_equal_seeds_run_alone(hopper_file, tmp_path):
    # BC: the trainer's seed handling is algorithm-independent and BC compiles fastest (the updates'
    # own vmap-vs-single equality is tested per algorithm in test_algos_learning.py).
    bc = dict(algo="bc", algo_overrides=TINY_BC)
    cfg = _cfg(hopper_file, epochs=2, eval_every=100, **bc)
    train(cfg, tmp_path / "both", progress=False)
    both, _ = final_states(cfg, tmp_path / "both")
    rows = log_rows(tmp_path / "both")
    for i in range(2):
        alone_cfg = _cfg(hopper_file, epochs=2, eval_every=100, num_seeds=1, first_seed=i, **bc)
        train(alone_cfg, tmp_path / f"seed{i}", progress=False)
        alone, _ = final_states(alone_cfg, tmp_path / f"seed{i}")
        jax.tree.map(lambda x, y: np.testing.assert_allclose(x[i], y[0], rtol=2e-5, atol=1e-6), both, alone)  # noqa: B023
        for r_both, r_alone in zip(rows, log_rows(tmp_path / f"seed{i}")):
            for k, v in r_both["metrics"].items():
                np.testing.assert_allclose(v[i], r_alone["metrics"][k][0], rtol=2e-5, atol=1e-6)


def test_bad_config_and_mismatched_dataset(hopper_file, tmp_path):
    with pytest.raises(ValueError, match="unknown algorithm 'sac'"):
        TrainConfig(algo="sac")
    with pytest.raises(ValueError, match="unknown task name"):
        TrainConfig(task="hopper-mediumm-v2")
    with pytest.raises(ValueError, match="eval_backend"):
        TrainConfig(eval_backend="gpu")
    # A hopper file given for a walker2d task: the loader names the key and the expected width.
    with pytest.raises(data.DatasetError, match=r"'observations' has shape \(600, 11\), expected \(N, 17\)"):
        train(_cfg(hopper_file, task="walker2d-medium-v2"), tmp_path / "bad", progress=False)
    # Resuming on a file whose content changed at the same path is refused; the original data resume.
    changed = write_tiny_hopper(tmp_path / "hopper_medium-v2.hdf5")
    train(_cfg(changed, epochs=2), tmp_path / "run", progress=False, stop_after=1)
    write_tiny_hopper(changed, reward_shift=1.0)
    with pytest.raises(
        ValueError,
        match=r"hopper_medium-v2.hdf5: its transitions \(sha256 .*\) are not the ones "
        r"the run in .* started on",
    ):
        train(_cfg(changed, epochs=2), tmp_path / "run", progress=False)
    write_tiny_hopper(changed)
    assert train(_cfg(changed, epochs=2), tmp_path / "run", progress=False)["complete"]


def test_scan_mean_metrics_equals_the_mean_of_the_stacked_metrics():
    # A toy step with a known trajectory: x <- 0.5 x + k; metrics x (float) and the step parity (int).
    def step(x, k):
        x = 0.5 * x + k
        return x, {"x": x, "odd": (k.astype(jnp.int32) % 2), "pair": jnp.stack([x, -x])}

    ks = jnp.arange(1.0, 8.0)
    state, mean = jax.jit(lambda x0, k: scan_mean_metrics(step, x0, k))(3.0, ks)
    ref_state, stacked = jax.lax.scan(step, 3.0, ks)
    xs, x = [], 3.0
    for k in range(1, 8):
        x = 0.5 * x + k
        xs.append(x)
    np.testing.assert_allclose(state, ref_state)
    np.testing.assert_allclose(state, xs[-1])
    np.testing.assert_allclose(mean["x"], np.mean(xs), rtol=1e-6)
    np.testing.assert_allclose(mean["odd"], 4 / 7, rtol=1e-6)  # ints are averaged as floats
    np.testing.assert_allclose(mean["pair"], [np.mean(xs), -np.mean(xs)], rtol=1e-6)
    assert mean["pair"].shape == (2,) and mean["odd"].dtype == np.float32


def test_cocoa_run_seed_alone_equals_the_vmapped_run(hopper_file, tmp_path, monkeypatch):
    # +COCOA end to end through train(): seed 1 rerun alone (num_seeds=1, first_seed=1) fits the same frozen
    # models, trains to the same state and scores the same evaluation episodes as beside seed 0.
    from cocoa_jax.cocoa.anchor_seeker import SeekerConfig
    from cocoa_jax.cocoa.pipeline import CocoaPipelineConfig

    pipeline = CocoaPipelineConfig(
        dynamics_hidden=(8, 8),
        dynamics_members=3,
        dynamics_elites=2,
        dynamics_max_epochs=2,
        seeker=SeekerConfig(hidden_dims=(8,), max_epochs=2),
    )
    net = NetConfig(cocoa=True, hidden_dims=(8,), tr_hidden_dims=(8,), embedding_dim=2)
    kw = dict(
        algo="bc", cocoa=True, epochs=2, eval_every=1, last_k=1, algo_overrides=(("net", net),), cocoa_pipeline=pipeline
    )
    # Out of time before the first ensemble: the run stops, resumable, and says where.
    part = train(_cfg(hopper_file, **kw), tmp_path / "budget", progress=False, time_budget_s=0.0)
    assert part == {
        "complete": False,
        "epoch": 0,
        "workdir": str(tmp_path / "budget"),
        "stopped_before": "forward ensemble",
    }
    # The 2-seed run is killed while it fits the reverse ensemble, and resumes from its saved forward one.
    (tmp_path / "data").mkdir()
    local = write_tiny_hopper(tmp_path / "data" / "hopper_medium-v2.hdf5")  # a copy this test may change
    from cocoa_jax import dynamics

    real, trained = dynamics.train_ensemble, []

    def killed_in_reverse(config, *a, **k):
        trained.append("forward" if config.with_reward else "reverse")
        if trained == ["forward", "reverse"]:
            raise KeyboardInterrupt
        return real(config, *a, **k)

    monkeypatch.setattr(dynamics, "train_ensemble", killed_in_reverse)
    with pytest.raises(KeyboardInterrupt):
        train(_cfg(local, checkpoint_every=1, **kw), tmp_path / "both", progress=False)
    ckpts = tmp_path / "both" / "checkpoints"
    assert sorted(p.name for p in ckpts.iterdir()) == ["cocoa_stage_forward", "steps"]
    # The saved ensemble belongs to this config and these data: others are refused.
    with pytest.raises(ValueError, match="started with another TrainConfig"):
        train(_cfg(local, checkpoint_every=1, **{**kw, "epochs": 3}), tmp_path / "both", progress=False)
    write_tiny_hopper(local, reward_shift=1.0)
    with pytest.raises(ValueError, match="are not the ones the run in"):
        train(_cfg(local, checkpoint_every=1, **kw), tmp_path / "both", progress=False)
    write_tiny_hopper(local)
    # Then it is killed after epoch 1 and resumed: its step checkpoints hold the training state without
    # the frozen models, which are saved once apart and restored from there.
    train(_cfg(local, checkpoint_every=1, **kw), tmp_path / "both", progress=False, stop_after=1)
    assert trained == ["forward", "reverse", "reverse"]
    assert not list(ckpts.glob("cocoa_stage_*"))  # gone once the models are saved
    steps = tmp_path / "both" / "checkpoints" / "steps"
    with ocp.StandardCheckpointer() as ckptr:
        saved = ckptr.metadata(steps / "1" / "tree").item_metadata.tree["states"]
    assert saved["cocoa"] is None and {"actor", "step"} <= set(saved), saved["cocoa"]
    both = train(_cfg(local, checkpoint_every=1, **kw), tmp_path / "both", progress=False)
    # Its totals count the two calls that saved a step checkpoint; the models were fitted in the first.
    assert both["calls"] == 2 and both["timings_this_call"]["anchors_s"] > 0
    assert both["timings"]["cocoa_fit_s"] > both["timings_this_call"]["cocoa_fit_s"]
    alone = train(_cfg(hopper_file, num_seeds=1, first_seed=1, **kw), tmp_path / "alone", progress=False)
    models = {}
    for name, n in (("both", 2), ("alone", 1)):
        record = json.loads((tmp_path / name / "config.json").read_text())
        assert record["cocoa"]["seeker"]["epochs"], record["cocoa"]  # the models were fitted in this run
        template = cocoa_state_template(_cfg(hopper_file, **kw).cocoa_pipeline, 11, 3, n)
        models[name] = CheckpointStore(tmp_path / name / "checkpoints").restore_named("cocoa_models", template)[0]
    jax.tree.map(
        lambda x, y: np.testing.assert_allclose(x[1], y[0], rtol=1e-5, atol=1e-6), models["both"], models["alone"]
    )
    np.testing.assert_allclose(alone["last_k_score_per_seed"][0], both["last_k_score_per_seed"][1], rtol=1e-5)
    rows_both, rows_alone = log_rows(tmp_path / "both"), log_rows(tmp_path / "alone")
    assert rows_both[0]["score"][1] == pytest.approx(rows_alone[0]["score"][0], rel=1e-5)
    for r_both, r_alone in zip(rows_both, rows_alone):
        for k, v in r_both["metrics"].items():
            np.testing.assert_allclose(v[1], r_alone["metrics"][k][0], rtol=2e-5, atol=1e-6)
    assert both["last_k_score_per_seed"][0] != both["last_k_score_per_seed"][1]  # the seeds do differ

    # Reusing the 2-seed run's models for seed 1 (any algorithm could): the same run as fitting them.
    reuse = train(
        _cfg(hopper_file, num_seeds=1, first_seed=1, cocoa_models_from=str(tmp_path / "both"), **kw),
        tmp_path / "reuse",
        progress=False,
    )
    # (vmapped and single-seed programs agree to float rounding, hence the tolerances here and above)
    np.testing.assert_allclose(reuse["last_k_score_per_seed"], alone["last_k_score_per_seed"], rtol=1e-5)
    for r_reuse, r_alone in zip(log_rows(tmp_path / "reuse"), rows_alone):
        assert ("score" in r_reuse) == ("score" in r_alone)
        if "score" in r_alone:
            np.testing.assert_allclose(r_reuse["score"], r_alone["score"], rtol=1e-5)
        for k, v in r_reuse["metrics"].items():
            np.testing.assert_allclose(v, r_alone["metrics"][k], rtol=2e-5, atol=1e-6)
    info = json.loads((tmp_path / "reuse" / "config.json").read_text())["cocoa"]
    assert info["reused_from"] == str(tmp_path / "both") and info["global_seeds"] == [1]
    # Models that would not be this run's are refused, naming the reason.
    bad = [
        (dict(first_seed=5), r"holds the models of seeds \[0, 1\], not of \[5\]"),
        (dict(cocoa_pipeline=dataclasses.replace(pipeline, dynamics_members=2)), r"another \['cocoa_pipeline'\]"),
        (dict(dataset=str(write_tiny_hopper(tmp_path / "other.hdf5", reward_shift=1.0))), "fitted on other data"),
    ]
    for i, (change, match) in enumerate(bad):
        with pytest.raises(ValueError, match=match):
            train(
                _cfg(hopper_file, **{**kw, "num_seeds": 1, "cocoa_models_from": str(tmp_path / "both"), **change}),
                tmp_path / f"bad{i}",
                progress=False,
            )
    with pytest.raises(ValueError, match="expected the directory of a \\+COCOA training run"):
        train(_cfg(hopper_file, cocoa_models_from=str(tmp_path / "nowhere"), **kw), tmp_path / "bad", progress=False)


def test_normalize_states_standardises_data_and_policy_input(hopper_file, tmp_path):
    """CORL's `normalize`: the dataset's states standardised by their mean and std + 1e-3, the policy fed
    the same transform of raw env observations; so BC's training is blind to an offset of the states."""
    from cocoa_jax.algos import make_algorithm
    from cocoa_jax.train import load_raw, prepare_transitions
    from cocoa_jax.train.dataset import normalized_act

    raw = data.load_d4rl_hdf5(hopper_file)
    shifted = tmp_path / "shifted" / "hopper_medium-v2.hdf5"
    shifted.parent.mkdir()
    arrays = {k: getattr(raw, k) for k in ("observations", "actions", "rewards", "terminals", "timeouts")}
    arrays["observations"] = arrays["observations"] + 5.0
    arrays["next_observations"] = raw.next_observations + 5.0
    data.write_d4rl_hdf5(shifted, arrays, {"env_name": "hopper"})

    bc = dict(algo="bc", algo_overrides=TINY_BC, normalize_states=True)
    t, info = prepare_transitions(_cfg(hopper_file, **bc), load_raw(_cfg(hopper_file, **bc))[0])
    plain, _ = prepare_transitions(_cfg(hopper_file, algo="bc", algo_overrides=TINY_BC), raw)
    mean, std = plain.observations.mean(0), plain.observations.std(0) + 1e-3
    np.testing.assert_allclose(info["state_mean"], mean, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(t.observations, (plain.observations - mean) / std, rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(t.next_observations, (plain.next_observations - mean) / std, rtol=1e-4, atol=1e-5)

    algo = make_algorithm("bc", 11, 3, config=_cfg(hopper_file, **bc).algo_config())
    wrapped = normalized_act(algo, info["state_mean"], info["state_std"])
    pp = algo.policy_params(algo.init(jax.random.key(0)))
    obs = jnp.asarray(plain.observations[:5])
    np.testing.assert_allclose(wrapped.act(pp, obs), algo.act(pp, jnp.asarray(t.observations[:5])), atol=1e-5)

    losses = {}
    for name, path, norm in (("a", hopper_file, True), ("b", shifted, True), ("raw", shifted, False)):
        train(_cfg(path, algo="bc", algo_overrides=TINY_BC, normalize_states=norm), tmp_path / name, progress=False)
        losses[name] = [r["metrics"]["actor_loss"] for r in log_rows(tmp_path / name)]
    np.testing.assert_allclose(losses["a"], losses["b"], rtol=2e-3)
    assert not np.allclose(losses["raw"], losses["a"], rtol=2e-2)
    with pytest.raises(ValueError, match="normalize_states: only for a model-free algorithm alone, not iql\\+COCOA"):
        TrainConfig(algo="iql", cocoa=True, normalize_states=True)
