"""Cells as lanes: a lane of a multi-cell program trains and scores as its cell run alone (CPU)."""

import dataclasses

import jax
import numpy as np
import pytest

from cocoa_jax.cocoa.anchor_seeker import SeekerConfig
from cocoa_jax.cocoa.pipeline import CocoaPipelineConfig
from cocoa_jax.networks import NetConfig
from cocoa_jax.train import TrainConfig, train
from cocoa_jax.train.config import LaneCell
from cocoa_jax.train.lanes import LaneLayout, group_key
from tests.helpers import TINY_RUN, final_states, log_rows, write_hopper_tasks

TINY_IQL = ("net", NetConfig(hidden_dims=(16, 16), init="orthogonal"))
PIPELINE = CocoaPipelineConfig(
    dynamics_hidden=(8, 8),
    dynamics_members=3,
    dynamics_elites=2,
    dynamics_max_epochs=2,
    seeker=SeekerConfig(hidden_dims=(8,), max_epochs=2),
)
# float noise of differently batched matmuls (as for vmapped seeds against seeds alone, test_train.py)
TOL = dict(rtol=2e-5, atol=1e-6)


@pytest.fixture()
def d4rl_dir(tmp_path, monkeypatch):
    """Two hopper datasets of different sizes and rewards, found by task name."""
    monkeypatch.setenv("D4RL_DATASET_DIR", str(write_hopper_tasks(tmp_path)))
    return tmp_path


def _base(**kw):
    return {**TINY_RUN, "algo": "iql", **kw}


def _grouped(cells: list[LaneCell], **kw) -> TrainConfig:
    return TrainConfig(**_base(**kw), task=cells[0].task, algo_overrides=cells[0].algo_overrides, cells=tuple(cells))


def _assert_lanes_equal_cells_alone(group: TrainConfig, tmp_path, compare_states=True):
    """Every cell of ``group`` run alone: its seeds' final states (``compare_states``; model-free runs),
    logged metrics and scores are the group's lanes c·S .. c·S + S − 1."""
    summary = train(group, tmp_path / "group", progress=False)
    if compare_states:
        lanes_cfg = dataclasses.replace(group.cell_config(0), num_seeds=group.num_lanes)
        states, _ = final_states(lanes_cfg, tmp_path / "group")
    rows = log_rows(tmp_path / "group")
    s = group.num_seeds
    for c in range(len(group.cells)):
        alone_cfg = group.cell_config(c)
        alone = train(alone_cfg, tmp_path / f"cell{c}", progress=False)
        lanes = slice(c * s, (c + 1) * s)
        if compare_states:
            one, _ = final_states(alone_cfg, tmp_path / f"cell{c}")
            jax.tree.map(lambda x, y: np.testing.assert_allclose(x[lanes], y, **TOL), states, one)  # noqa: B023
        for r_group, r_alone in zip(rows, log_rows(tmp_path / f"cell{c}"), strict=True):
            for k, v in r_group["metrics"].items():
                np.testing.assert_allclose(v[lanes], r_alone["metrics"][k], **TOL)
            assert ("score" in r_group) == ("score" in r_alone)
            if "score" in r_alone:  # the learning curve's epochs (the last k are scored in the summary)
                np.testing.assert_allclose(r_group["score"][lanes], r_alone["score"], rtol=1e-4)
                np.testing.assert_allclose(r_group["length"][lanes], r_alone["length"], rtol=1e-4)
        cell = summary["cells"][c]
        assert cell["task"] == alone_cfg.task and cell["lanes"] == [c * s, (c + 1) * s]
        np.testing.assert_allclose(cell["last_k_score_per_seed"], alone["last_k_score_per_seed"], rtol=1e-4)
    return summary


def test_iql_lanes_over_tasks_and_expectiles_equal_the_cells_alone(d4rl_dir, tmp_path):
    cells = [
        LaneCell("hopper-medium-v2", (TINY_IQL,)),
        LaneCell("hopper-medium-replay-v2", (TINY_IQL,)),
        LaneCell("hopper-medium-v2", (TINY_IQL, ("expectile", 0.9))),
    ]
    group = _grouped(cells)
    layout = LaneLayout.of(group)
    # two tasks (one data copy each); the expectile is traced per lane, the temperature stays static
    assert layout.tasks == ("hopper-medium-v2", "hopper-medium-replay-v2") and layout.fields == ("expectile",)
    assert layout.values == ((0.7,), (0.7,), (0.9,))
    assert layout.lane_slot().tolist() == [0, 1, 2, 3, 0, 1]
    summary = _assert_lanes_equal_cells_alone(group, tmp_path)
    assert summary["num_lanes"] == 6 and len(summary["last_k_score_per_seed"]) == 6
    # the data record names each task's rows
    assert summary["data"]["tasks"]["hopper-medium-replay-v2"]["transitions"] < summary["data"]["transitions"]


@pytest.mark.slow  # ~40 s on one core: two tasks' COCOA pipelines, twice
def test_bc_cocoa_lanes_fit_models_per_task_and_equal_the_cells_alone(d4rl_dir, tmp_path):
    net = NetConfig(cocoa=True, hidden_dims=(8,), tr_hidden_dims=(8,), embedding_dim=2)
    cells = [LaneCell(t, (("net", net),)) for t in ("hopper-medium-v2", "hopper-medium-replay-v2")]
    group = _grouped(cells, algo="bc", cocoa=True, cocoa_pipeline=PIPELINE)
    _assert_lanes_equal_cells_alone(group, tmp_path)
    tasks = tmp_path / "group" / "checkpoints" / "tasks"
    assert sorted(p.name for p in tasks.iterdir()) == ["hopper-medium-replay-v2", "hopper-medium-v2"]


@pytest.mark.slow  # ~35 s on one core: a forward ensemble and rollouts, for the group and each cell
def test_mopo_lanes_trace_the_penalty_through_the_rollouts(d4rl_dir, tmp_path):
    over = (
        ("net", NetConfig(hidden_dims=(8,))),
        ("rollout_batch_size", 24),
        ("rollout_every", 5),
        ("rollout_length", 2),
    )
    cells = [LaneCell("hopper-medium-v2", over), LaneCell("hopper-medium-v2", (*over, ("penalty_coef", 0.5)))]
    group = _grouped(cells, algo="mopo", cocoa_pipeline=PIPELINE)
    assert LaneLayout.of(group).fields == ("penalty_coef",)
    summary = _assert_lanes_equal_cells_alone(group, tmp_path, compare_states=False)  # (its losses are logged)
    # one task: one fit, in the run's own checkpoint directory; the penalty changed the rollouts' rewards
    assert (tmp_path / "group" / "checkpoints" / "cocoa_models").exists()
    reward = np.asarray(log_rows(tmp_path / "group")[0]["metrics"]["rollout_reward_mean"])
    assert not np.allclose(reward[:2], reward[2:])
    assert summary["cells"][1]["algo_overrides"][-1] == ["penalty_coef", 0.5]


def test_cells_that_one_program_cannot_hold_are_refused(d4rl_dir):
    tiny = (TINY_IQL,)
    with pytest.raises(ValueError, match=r"cells\[1\].*differs from cells\[0\] in \['tau'\]"):
        other_tau = LaneCell("hopper-medium-v2", (*tiny, ("tau", 0.01)))
        LaneLayout.of(_grouped([LaneCell("hopper-medium-v2", tiny), other_tau]))
    with pytest.raises(ValueError, match="share an env"):
        _grouped([LaneCell("hopper-medium-v2", tiny), LaneCell("walker2d-medium-v2", tiny)])
    with pytest.raises(ValueError, match="must be cells\\[0\\]'s"):
        TrainConfig(**_base(), task="hopper-medium-replay-v2", cells=(LaneCell("hopper-medium-v2"),))
    with pytest.raises(ValueError, match="normalize_states applies to one cell"):
        _grouped([LaneCell("hopper-medium-v2"), LaneCell("hopper-medium-replay-v2")], normalize_states=True)
    # MOPO's h_r differs between these tasks (5 on medium, 1 on walker2d medium-replay): not one group
    mopo = [TrainConfig(algo="mopo", task=t) for t in ("walker2d-medium-v2", "walker2d-medium-replay-v2")]
    assert group_key(mopo[0]) != group_key(mopo[1])
    iql = [TrainConfig(algo="iql", task=t) for t in ("hopper-medium-v2", "hopper-medium-replay-v2")]
    assert group_key(iql[0]) == group_key(iql[1])
    # +COCOA and its ablation without anchor seeking are other runs, not lanes of one
    cocoa = [TrainConfig(algo="cql", cocoa=True, anchor_mode=m) for m in ("rollout", "heuristic")]
    assert group_key(cocoa[0]) != group_key(cocoa[1])


def test_a_killed_lane_group_resumes_to_the_uninterrupted_run(d4rl_dir, tmp_path):
    cells = [LaneCell("hopper-medium-v2", (TINY_IQL,)), LaneCell("hopper-medium-replay-v2", (TINY_IQL,))]
    group = _grouped(cells, epochs=3, checkpoint_every=1)
    straight = train(group, tmp_path / "straight", progress=False)
    assert train(group, tmp_path / "resumed", progress=False, stop_after=2)["epoch"] == 2
    with pytest.raises(ValueError, match=r"differs in \['cells'\]"):  # another set of cells is another run
        train(_grouped(cells[:1] + cells, epochs=3, checkpoint_every=1), tmp_path / "resumed", progress=False)
    resumed = train(group, tmp_path / "resumed", progress=False)
    assert log_rows(tmp_path / "resumed") == log_rows(tmp_path / "straight")
    assert resumed["cells"] == straight["cells"]
