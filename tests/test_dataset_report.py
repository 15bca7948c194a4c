"""D4RL v2 statistics table, per-file statistics over complete episodes, the tolerance logic and the report CLI."""

import dataclasses
import json
import pathlib

import numpy as np
import pytest
from absl import flags
from absl.testing import flagsaver

from cocoa_jax import data
from cocoa_jax.data import d4rl_targets as targets
from cocoa_jax.data.d4rl_targets import TARGETS, compare, dataset_statistics, get_target, within_absolute

# Rewards and done flags of the tiny dataset: 3 complete episodes (lengths 2, 3, 1; returns 3, 6, 9),
# ended by a terminal, a timeout and both at once, then a 2-step tail that the end of the file cuts.
REWARDS = [1.0, 2.0, 2.0, 2.0, 2.0, 9.0, 100.0, 100.0]
TERMINALS = [0, 1, 0, 0, 0, 1, 0, 0]
TIMEOUTS = [0, 0, 0, 0, 1, 1, 0, 0]


def _tiny_raw() -> data.RawDataset:
    n = len(REWARDS)
    return data.RawDataset(
        observations=np.zeros((n, 11), np.float32),
        actions=np.zeros((n, 3), np.float32),
        rewards=np.asarray(REWARDS, np.float32),
        terminals=np.asarray(TERMINALS, bool),
        timeouts=np.asarray(TIMEOUTS, bool),
        metadata={"env_name": "hopper"},
    )


def test_statistics_count_complete_episodes_only():
    s = dataset_statistics(_tiny_raw())
    assert s["transitions"] == 8
    assert s["complete_episodes"] == 3
    assert s["steps_in_complete_episodes"] == 6
    assert s["mean_episode_length"] == pytest.approx(2.0)
    assert s["episode_length_std"] == pytest.approx(np.sqrt(2 / 3))
    assert s["return_mean"] == pytest.approx(6.0)
    assert s["return_std"] == pytest.approx(np.sqrt(6.0))  # population std, as D4RL's statistics use
    norm = data.normalized_score("hopper", np.array([3.0, 6.0, 9.0]))
    assert s["normalized_mean"] == pytest.approx(norm.mean())
    assert s["normalized_std"] == pytest.approx(norm.std())
    assert (s["return_min"], s["return_max"]) == (3.0, 9.0)
    rows = {r.statistic: r for r in compare(s, get_target("hopper-medium-replay-v2"))}
    best, worst = rows["normalised best episode"], rows["normalised worst episode"]
    assert (best.ours, worst.ours) == pytest.approx((norm.max(), norm.min()))
    assert best.d4rl == pytest.approx(98.7, abs=0.05) and worst.d4rl == pytest.approx(0.6, abs=0.05)  # published
    assert best.passed is None and worst.passed is None  # shown, not checked


def test_statistics_without_a_complete_episode_are_nan_and_fail():
    raw = dataclasses.replace(_tiny_raw(), terminals=np.zeros(8, bool), timeouts=np.zeros(8, bool))
    s = dataset_statistics(raw)
    assert s["complete_episodes"] == 0 and np.isnan(s["return_mean"])
    rows = {r.statistic: r for r in compare(s, get_target("hopper-medium-v2"))}
    assert rows["normalised return mean"].passed is False


def test_statistics_need_an_env():
    raw = dataclasses.replace(_tiny_raw(), metadata={})
    with pytest.raises(data.DatasetError, match="env_name"):
        dataset_statistics(raw)
    assert dataset_statistics(raw, env="walker2d")["complete_episodes"] == 3


# D4RL v2's dataset-mean normalised returns as published (two decimals), to check the copied raw returns.
PUBLISHED_NORMALISED = {
    "halfcheetah": (-0.07, 40.68, 27.17, 88.09, 64.39),
    "hopper": (1.19, 44.32, 14.98, 108.51, 64.84),
    "walker2d": (0.01, 62.09, 14.84, 107.15, 82.67),
}
KINDS = ("random", "medium", "medium-replay", "expert", "medium-expert")


def test_table_has_the_15_tasks_and_their_published_normalised_means():
    assert len(TARGETS) == 15
    for env, means in PUBLISHED_NORMALISED.items():
        for kind, mean in zip(KINDS, means):
            t = get_target(f"{env}-{kind}-v2")
            assert t.normalized_mean == pytest.approx(mean, abs=0.01), t.task
            slope = 100.0 / (data.ENVS[env].ref_max_score - data.ENVS[env].ref_min_score)
            assert t.normalized_std == pytest.approx(t.return_std * slope)
            assert t.approximate == bool(t.approximate_fields)
            assert t.return_tolerance == (5.0 if kind in ("medium-replay", "medium-expert") else 3.0)
            assert t.checks_transitions == (kind == "medium-replay")
            assert t.return_min < t.return_mean < t.return_max
    exact = {t.task for t in TARGETS.values() if not t.approximate}
    assert exact == {"halfcheetah-medium-v2", "halfcheetah-medium-replay-v2", "halfcheetah-expert-v2"}
    with pytest.raises(ValueError, match="no D4RL v2 statistics for task 'hopper-full-replay-v2'"):
        get_target("hopper-full-replay-v2")


def _stats_like(t: targets.D4RLTarget, **changes) -> dict:
    s = {
        "transitions": t.transitions,
        "complete_episodes": t.complete_episodes,
        "mean_episode_length": t.mean_episode_length,
        "return_mean": t.return_mean,
        "return_std": t.return_std,
        "normalized_mean": t.normalized_mean,
        "normalized_std": t.normalized_std,
    }
    return s | changes


def _verdicts(stats: dict, t: targets.D4RLTarget) -> dict:
    return {r.statistic: r.passed for r in compare(stats, t)}


def test_tolerance_edges_pass_and_beyond_fails():
    t = dataclasses.replace(get_target("hopper-medium-v2"), complete_episodes=2000, mean_episode_length=500.0)
    assert all(v is not False for v in _verdicts(_stats_like(t), t).values())
    edge = _stats_like(t, complete_episodes=2400, mean_episode_length=400.0, normalized_mean=t.normalized_mean - 3.0)
    v = _verdicts(edge, t)
    assert v["complete episodes"] and v["mean episode length"] and v["normalised return mean"]
    beyond = _stats_like(t, complete_episodes=2401, mean_episode_length=399.9, normalized_mean=t.normalized_mean + 3.01)
    v = _verdicts(beyond, t)
    assert v["complete episodes"] is False and v["mean episode length"] is False
    assert v["normalised return mean"] is False
    assert v["transitions"] is None and v["return mean"] is None  # shown, not checked


def test_episode_count_target_scales_with_a_shorter_file():
    t = get_target("hopper-medium-v2")  # 2,186 episodes in 1M transitions
    rows = {r.statistic: r for r in compare(_stats_like(t, transitions=500_000, complete_episodes=1093), t)}
    assert rows["complete episodes"].d4rl == pytest.approx(1093.0) and rows["complete episodes"].passed
    rows = {r.statistic: r for r in compare(_stats_like(t, transitions=500_000), t)}  # 2,186: twice too many
    assert rows["complete episodes"].passed is False


def test_medium_replay_checks_size_and_has_the_wider_return_tolerance():
    t = get_target("walker2d-medium-replay-v2")
    v = _verdicts(_stats_like(t, transitions=round(302_000 * 0.8), normalized_mean=t.normalized_mean + 5.0), t)
    assert v["transitions"] and v["normalised return mean"]
    v = _verdicts(_stats_like(t, transitions=302_000 * 0.8 - 1, normalized_mean=t.normalized_mean + 5.01), t)
    assert v["transitions"] is False and v["normalised return mean"] is False
    assert within_absolute(float("nan"), 0.0, 1.0) is False
    with pytest.raises(KeyError, match="dataset_statistics"):
        compare({"transitions": 1}, t)


def test_report_cli_on_a_file(tmp_path, capsys):
    from experiments import dataset_report

    raw = _tiny_raw()
    path = tmp_path / "tiny.hdf5"
    arrays = {k: getattr(raw, k) for k in ("observations", "actions", "rewards", "terminals", "timeouts")}
    data.write_d4rl_hdf5(path, arrays, {"env_name": "hopper"})
    out = tmp_path / "report.json"
    flags.FLAGS.mark_as_parsed()
    with flagsaver.flagsaver(task="hopper-medium-v2", dataset=str(path), size=None, out=str(out)):
        assert dataset_report.main([]) == 1  # a 6-step dataset is nothing like hopper-medium
    printed = capsys.readouterr().out
    assert "| statistic | ours | D4RL v2 | tolerance | pass/fail |" in printed
    assert "| complete episodes | 3 | 0.02 | ±20% (D4RL's × 8e-06, our size / theirs) | FAIL |" in printed
    doc = json.loads(out.read_text())
    (report,) = doc["reports"]
    assert report["statistics"]["complete_episodes"] == 3 and report["passed"] is False
    assert doc["meta"]["command"] == "python -m experiments.dataset_report --task=hopper-medium-v2 --dataset=tiny.hdf5"
    # the summary table of that JSON, written into a document's block, and checked against it
    page = tmp_path / "page.md"
    page.write_text(f"intro\n{dataset_report.BEGIN}\nold\n{dataset_report.END}\noutro\n")
    with flagsaver.flagsaver(render=str(out), doc=str(page), check=True):
        assert dataset_report.main([]) == 1  # the block is stale
    with flagsaver.flagsaver(render=str(out), doc=str(page), check=False):
        assert dataset_report.main([]) == 0
    with flagsaver.flagsaver(render=str(out), doc=str(page), check=True):
        assert dataset_report.main([]) == 0
    text = page.read_text()
    assert text.startswith("intro\n") and text.endswith("outro\n") and "old" not in text
    # 6 steps, 3 complete episodes, D4RL's 2,186 per 1M scaled to 8e-06 of them: every checked cell fails
    assert "| hopper-medium-v2 | " in text and "3 / 0.02 ✗" in text and "| FAIL |" in text
    # a later report's task replaces the earlier row in its place, and the text says where each came from
    newer = json.loads(out.read_text())
    newer["meta"] |= {"commit": "abc1234", "generator_version": "cocoa_jax-datasets-9"}
    newer["reports"][0]["rows"][0]["ours"] = 7.0  # transitions
    extra = dict(newer["reports"][0], task="hopper-expert-v2")
    newer["reports"].append(extra)
    second = tmp_path / "newer.json"
    second.write_text(json.dumps(newer))
    with flagsaver.flagsaver(render=f"{out},{second}", doc=None):
        assert dataset_report.main([]) == 0
    table = capsys.readouterr().out
    assert "; the rows of hopper-medium-v2, hopper-expert-v2 from `python -m" in table
    assert "at commit `abc1234`" in table and "`cocoa_jax-datasets-9`" in table
    body = [ln for ln in table.splitlines() if ln.startswith("| hopper")]
    assert [ln.split(" |")[0] for ln in body] == ["| hopper-medium-v2", "| hopper-expert-v2"]
    assert body[0].split(" | ")[4].startswith("7 / ")  # the transitions cell, from the newer file
    with flagsaver.flagsaver(task="all", dataset=str(path), size=None, out=None):
        with pytest.raises(Exception, match="--task=all"):
            dataset_report.main([])


# in the order DATASETS.md renders them: a later report's rows replace an earlier one's
REPORTS = (  # version 8 (current): 12 files, then the 3 medium-replay ones
    "2026-12-25/datasets/d4rl_match_v8_rest.json",
    "2026-12-25/datasets/d4rl_match_v8_replay.json",
)


def test_datasets_md_holds_the_committed_report():
    """DATASETS.md's D4RL comparison is the table of the committed report JSONs, unedited; a row measured
    at an earlier generator version is of data the current version makes from the same policy files."""
    from cocoa_jax.behavior.policy_io import GENERATOR_VERSION
    from cocoa_jax.datagen.generate import policy_shas
    from experiments import dataset_report

    repo = pathlib.Path(__file__).resolve().parents[1]
    paths = [repo / "benchmarks" / name for name in REPORTS]
    flags.FLAGS.mark_as_parsed()
    with flagsaver.flagsaver(render=",".join(map(str, paths)), doc=str(repo / "DATASETS.md"), check=True):
        assert dataset_report.main([]) == 0
    version_of = {}
    for path in paths:
        doc = json.loads(path.read_text())
        version_of |= {r["task"]: doc["meta"]["generator_version"] for r in doc["reports"]}
    for task, version in version_of.items():
        if version != GENERATOR_VERSION:
            task_ = data.parse_task(task)
            assert policy_shas(task_, generator_version=version) == policy_shas(task_), task
