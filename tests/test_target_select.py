"""The medium and expert rules that target D4RL v2's statistics: their checks by hand, their preferences,
their advice when nothing is in band, the episode count, and shipping a medium beside a kept expert or an
expert picked by the rule."""

import json
import math
import pathlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cocoa_jax import networks
from cocoa_jax.behavior import policy_io, sac, select, target_select
from cocoa_jax.behavior.returns import numpy_policy_episodes
from cocoa_jax.behavior.target_select import NoCheckpointInBand, TargetRule, judge, pick_by_target
from cocoa_jax.data import normalized_score
from cocoa_jax.data.d4rl_targets import bc_level_band
from tests.helpers import fake_sac_run

# hopper-medium-v2: 1422.1 raw = 44.32 normalised, mean length 457.4; hopper-medium-replay-v2: 402,000 rows
HOPPER_TARGET = 44.32


def _raw(norm: float) -> float:
    """hopper raw return of a normalised score (REF_MIN −20.272305, REF_MAX 3234.3)."""
    return -20.272305 + norm / 100 * (3234.3 + 20.272305)


def _score(norm: float, length: float = 457.0, det_gap: float = 10.0, std: float = 9.0) -> dict:
    r = _raw(norm)
    return {
        "episodes": 120,
        "return_mean": r,
        "return_std": std / 100 * (3234.3 + 20.272305),
        "normalized_mean": norm,
        "normalized_std": std,
        "standard_error": 0.8,
        "mean_episode_length": length,
        "deterministic_return_mean": r + det_gap,
        "deterministic_normalized": float(normalized_score("hopper", r + det_gap)),
    }


def test_judge_by_hand():
    assert normalized_score("hopper", 1422.1) == pytest.approx(HOPPER_TARGET, abs=0.01)
    ok = judge(_score(46.0, length=420.0), "hopper", env_steps=380_000)
    assert ok["gap"] == pytest.approx(46.0 - HOPPER_TARGET, abs=0.01)
    assert ok["return_ok"] and ok["length_ok"] and ok["replay_ok"] and ok["deterministic_ok"] and ok["spread_ok"]
    bad = judge(_score(47.5, length=360.0, det_gap=-5.0, std=26.6), "hopper", env_steps=300_000)
    # 47.5 − 44.32 > 3; 360 / 457.4 − 1 = −21 %; 300k / 402k − 1 = −25 %; deterministic below sampled;
    # a std of 26.6 points against D4RL's 379.0 raw = 11.66 points is +128 %
    assert not (bad["return_ok"] or bad["length_ok"] or bad["replay_ok"] or bad["deterministic_ok"])
    assert not bad["spread_ok"]
    # a BC of 53.51 ± 6 on D4RL's file, offsets −2.6 to +3.3 over the deterministic return: [50.11, 56.21]
    assert bc_level_band("hopper-medium-v2") == pytest.approx((50.11, 56.21))
    # deterministic 46.0 + 10 raw = 46.3 points; +250 raw: 53.7; +400 raw: 58.3, within 6 of 53.51 but a BC
    # 3.3 over it would not be
    assert not ok["bc_level_ok"] and judge(_score(46.0, det_gap=250.0), "hopper", 400_000)["bc_level_ok"]
    assert not judge(_score(46.0, det_gap=400.0), "hopper", 400_000)["bc_level_ok"]
    assert judge(_score(46.0, std=17.4), "hopper", 400_000)["spread_ok"]  # +49 %
    assert not judge(_score(46.0, std=5.8), "hopper", 400_000)["spread_ok"]  # −50.3 %


def _pick(scores: dict[int, dict], steps: list[int], candidates: int = 6, kind: str = "medium"):
    screen = [{"checkpoint": i, "return_mean": scores[i]["return_mean"]} for i in range(len(steps))]
    paths = [str(i) for i in range(len(steps))]
    seen = []

    def fake(env, path, rule, workers):
        seen.append(int(path))
        return scores[int(path)]

    choice, table = pick_by_target(
        "hopper", screen, paths, steps, TargetRule(candidates=candidates), score_fn=fake, kind=kind
    )
    return choice, table, seen


def test_preference_replay_size_then_deterministic_then_bc_level_then_spread_then_nearest():
    scores = {0: _score(10.0), 1: _score(43.9), 2: _score(46.5), 3: _score(45.0, det_gap=-20.0), 4: _score(90.0)}
    steps = [100_000, 200_000, 400_000, 410_000, 500_000]
    choice, table, seen = _pick(scores, steps, candidates=4)
    assert sorted(seen) == [0, 1, 2, 3]  # the 4 screened nearest the target; 90.0 is farther than 10.0
    # 1 is nearest but its buffer (200k) is off D4RL's 402k; 3 has the size but a deterministic return
    # below its sampled one; 2 has both
    assert choice == 2
    assert [r["checkpoint"] for r in table] == [0, 1, 2, 3]
    scores[2] = _score(46.5, length=300.0)  # now out of band by its episode length
    assert _pick(scores, steps)[0] == 3
    # then the deterministic return at a BC's level on D4RL's file, then the spread, then the distance
    scores = {0: _score(44.5, std=26.6), 1: _score(46.5, std=12.0), 2: _score(44.0, std=12.0, det_gap=-1.0)}
    assert _pick(scores, [400_000] * 3)[0] == 1
    scores[0] = _score(44.5, std=26.6, det_gap=250.0)
    assert _pick(scores, [400_000] * 3)[0] == 0


def test_replay_window_scores_only_checkpoints_with_a_buffer_of_d4rls_size():
    """hopper-medium-replay: 402,000 rows ± 20 % = [321,600, 482,400]. The window leaves out the nearest
    screens whose buffers are too small or too large, fills the candidates from the rest, and scores the same
    values (the window is not part of the scoring settings, so earlier full scores are reused)."""
    scores = {0: _score(44.3), 1: _score(44.0), 2: _score(47.0), 3: _score(40.0), 4: _score(44.2)}
    steps = [200_000, 320_000, 330_000, 480_000, 490_000]
    screen = [{"checkpoint": i, "return_mean": scores[i]["return_mean"]} for i in range(5)]
    seen = []

    def fake(env, path, rule, workers):
        seen.append(int(path))
        return scores[int(path)]

    rule = TargetRule(candidates=2, replay_window=True)
    choice, table = pick_by_target("hopper", screen, [str(i) for i in range(5)], steps, rule, score_fn=fake)
    assert sorted(seen) == [2, 3] and choice == 2  # 0, 1 and 4 are nearer the target, outside the window
    assert all(r["replay_ok"] for r in table)
    assert target_select.scoring_settings(rule) == target_select.scoring_settings(TargetRule())
    with pytest.raises(NoCheckpointInBand, match="no checkpoint's buffer is within 20 %"):
        pick_by_target("hopper", screen[:2], ["0", "1"], steps[:2], rule, score_fn=fake)
    seen.clear()
    pick_by_target("hopper", screen, [str(i) for i in range(5)], steps, TargetRule(candidates=2), score_fn=fake)
    assert sorted(seen) == [0, 4]  # without the window: the two nearest screens


def test_no_checkpoint_in_band_says_what_to_do():
    steps = [100_000, 200_000, 300_000, 400_000]
    crossing = {0: _score(20.0), 1: _score(38.0), 2: _score(52.0), 3: _score(80.0)}
    with pytest.raises(NoCheckpointInBand, match="checkpoint 1: 38.0.*smaller --checkpoint_every") as err:
        _pick(crossing, steps)
    assert [r["checkpoint"] for r in err.value.table] == [0, 1, 2, 3]  # the scores are not lost
    above = {0: _score(50.0), 1: _score(60.0), 2: _score(48.0), 3: _score(80.0)}  # never crosses the band
    with pytest.raises(NoCheckpointInBand, match="another seed"):
        _pick(above, steps)
    too_short = {0: _score(44.0, length=200.0), 1: _score(45.0, length=600.0), 2: _score(80.0), 3: _score(90.0)}
    with pytest.raises(NoCheckpointInBand, match="length 200"):
        _pick(too_short, steps)


def test_expert_rule_by_hand():
    """hopper-expert-v2: 3511.4 raw = 108.51 normalised, mean length 973.2; no replay or BC-signature check."""
    assert normalized_score("hopper", 3511.4) == pytest.approx(108.51, abs=0.01)
    ok = judge(_score(110.0, length=980.0, det_gap=-50.0), "hopper", env_steps=0, kind="expert")
    assert set(ok) == {"gap", "return_ok", "length_ok"} and ok["return_ok"] and ok["length_ok"]
    assert ok["gap"] == pytest.approx(110.0 - 108.51, abs=0.01)
    far = judge(_score(111.6, length=770.0), "hopper", env_steps=0, kind="expert")  # +3.09 points; −20.9 %
    assert not (far["return_ok"] or far["length_ok"])
    steps = [100_000, 200_000, 300_000, 400_000]
    # the 3 nearest 108.5 by the screen: 1, 2, 3; 2 falls short in length, 3 is 3.5 over: 1 wins, its
    # deterministic return far below its sampled one notwithstanding
    scores = {
        0: _score(40.0),
        1: _score(106.0, length=990.0, det_gap=-50.0),
        2: _score(107.0, length=700.0),
        3: _score(112.0, length=990.0),
    }
    choice, table, seen = _pick(scores, steps, candidates=3, kind="expert")
    assert choice == 1 and sorted(seen) == [1, 2, 3] and "replay_ok" not in table[0]
    below = {0: _score(50.0, length=990.0), 1: _score(90.0, length=990.0), 2: _score(100.0, length=990.0)}
    with pytest.raises(NoCheckpointInBand, match="no expert candidate.*train longer"):
        _pick(below, steps[:3], kind="expert")
    with pytest.raises(ValueError, match="kind='replay'"):
        _pick(scores, steps, kind="replay")


def test_ship_an_expert_picked_by_the_rule(tmp_path, monkeypatch):
    """expert_rule=d4rl_target: the expert is the in-band checkpoint (the run treated as stopped there), the
    medium is picked among the checkpoints up to it, and each rule keeps its scores in its own file."""
    run, norms = tmp_path / "run", [2.0, 44.0, 80.0, 107.0, 115.0, 60.0]
    fake = fake_sac_run(run, [_raw(n) for n in norms], lambda i: 100_000 * (i + 1), lambda i: [10_000] + [100_000] * i)
    monkeypatch.setattr(select, "evaluate_checkpoints", lambda *a, **k: fake)
    full = {i: _score(n, length=990.0 if n > 100 else 457.0) for i, n in enumerate(norms)}
    monkeypatch.setattr(
        target_select, "score_policy", lambda env, path, rule, workers: full[int(path.split("ckpt_")[1][:4])]
    )
    root, two = tmp_path / "policies", TargetRule(candidates=2)
    with pytest.raises(ValueError, match="keep_expert ships no expert"):
        select.select_and_ship(run, "hopper", policy_dir=root, keep_expert=True, expert_rule="d4rl_target")
    out = select.select_and_ship(
        run, "hopper", policy_dir=root, replay_sequence=2, expert_rule="d4rl_target", expert_target_rule=two
    )
    assert out["expert"]["checkpoint_index"] == 3 and out["medium"]["checkpoint_index"] == 1
    assert out["expert"]["eval_return_mean"] == full[3]["return_mean"] and out["expert"]["eval_episodes"] == 120
    assert "expert: checkpoint 3" in out["expert"]["notes"] and "expert rule d4rl_target" in out["expert"]["notes"]
    assert [r["checkpoint"] for r in out["expert_candidates"]] == [3, 4]
    assert [r["checkpoint"] for r in json.loads((run / "expert_selection.json").read_text())] == [3, 4]
    assert [r["checkpoint"] for r in json.loads((run / "medium_selection.json").read_text())] == [0, 1, 2, 3]
    full[3] = _score(100.0, length=990.0)  # now every candidate misses the band (a fresh run directory)
    (run / "expert_selection.json").unlink()
    with pytest.raises(NoCheckpointInBand, match="no expert candidate"):
        select.select_and_ship(run, "hopper", policy_dir=root, expert_rule="d4rl_target", expert_target_rule=two)
    assert len(json.loads((run / "expert_selection.json").read_text())) == 2  # kept for the next call


def test_ship_an_expert_beside_a_kept_medium(tmp_path, monkeypatch):
    """keep_medium: a run trained for its expert replaces only the expert; the medium, its replay policies and
    replay.json (shipped from another run) stay byte for byte."""
    first, second = tmp_path / "medium_run", tmp_path / "expert_run"
    runs = {
        first: fake_sac_run(
            first, [_raw(n) for n in (2.0, 44.0, 80.0)], lambda i: 100_000 * (i + 1), lambda i: [10_000] + [100_000] * i
        ),
        second: fake_sac_run(
            second,
            [_raw(n) for n in (50.0, 95.0, 108.0, 99.0)],
            lambda i: 250_000 * (i + 1),
            lambda i: [10_000] + [100_000] * i,
        ),
    }
    monkeypatch.setattr(select, "evaluate_checkpoints", lambda run_dir, *a, **k: runs[pathlib.Path(run_dir)])
    full = {("medium_run", 1): _score(44.0), ("expert_run", 2): _score(108.0, length=990.0)}
    monkeypatch.setattr(
        target_select,
        "score_policy",
        lambda env, path, rule, workers: full.get(
            (pathlib.Path(path).parents[1].name, int(path.split("ckpt_")[1][:4])), _score(10.0)
        ),
    )
    root = tmp_path / "policies"
    with pytest.raises(policy_io.PolicyNotShippedError):  # no medium to keep: refused before anything is scored
        select.select_and_ship(second, "hopper", policy_dir=root, keep_medium=True)
    with pytest.raises(ValueError, match="keep_medium ships only the expert"):
        select.select_and_ship(second, "hopper", policy_dir=root, keep_medium=True, keep_expert=True)
    select.select_and_ship(first, "hopper", policy_dir=root, replay_sequence=1)
    kept = {p.name: p.read_bytes() for p in (root / "hopper").iterdir() if not p.name.startswith("expert.")}
    out = select.select_and_ship(
        second,
        "hopper",
        policy_dir=root,
        keep_medium=True,
        expert_rule="d4rl_target",
        expert_target_rule=TargetRule(candidates=2),
    )
    assert {p.name: p.read_bytes() for p in (root / "hopper").iterdir() if not p.name.startswith("expert.")} == kept
    _, card = policy_io.load_policy("hopper", "expert", root)
    assert card.checkpoint_index == 2 and card.eval_return_mean == full[("expert_run", 2)]["return_mean"]
    assert "medium kept" in card.notes and "expert: checkpoint 2" in card.notes and "expert_run" in card.notes
    assert out["medium"]["checkpoint_index"] == 1 and out["replay"]["medium_checkpoint"] == 1
    assert [r["checkpoint"] for r in out["expert_candidates"]] == [2, 3]


def _policy_file(tmp_path, seed: int = 0) -> str:
    actor = networks.make_actor(networks.NetConfig(hidden_dims=(8, 8)), 3)
    cfg = sac.SACConfig(env="hopper", hidden_dims=(8, 8))
    sac.save_checkpoint(tmp_path, seed, 1000, actor.init(jax.random.key(seed), jnp.zeros((1, 11))), cfg)
    return str(tmp_path / "checkpoints" / f"ckpt_{seed:04d}.npz")


def test_score_policy_episodes_are_the_collection_episodes_and_stop_at_the_standard_error(tmp_path):
    path = _policy_file(tmp_path)
    policy = policy_io.NumpyPolicy(dict(np.load(path)))
    rule = TargetRule(min_episodes=50, max_episodes=150, max_standard_error=1e3, deterministic_episodes=3)
    s = target_select.score_policy("hopper", path, rule)
    returns, lengths = numpy_policy_episodes("hopper", policy, 50, seed=rule.seed)  # one chunk of 50
    assert s["episodes"] == 50
    assert s["return_mean"] == pytest.approx(returns.mean()) and s["mean_episode_length"] == lengths.mean()
    det, _ = numpy_policy_episodes("hopper", policy, 3, seed=rule.seed + 10_000, deterministic=True)
    assert s["deterministic_return_mean"] == pytest.approx(det.mean())
    assert s["standard_error"] == pytest.approx(s["normalized_std"] * math.sqrt(50 / 49) / math.sqrt(50), rel=1e-9)
    capped = target_select.score_policy(
        "hopper", path, TargetRule(min_episodes=50, max_episodes=100, max_standard_error=1e-6)
    )
    assert capped["episodes"] == 100  # the standard error is never that small: stopped at max_episodes


def test_ship_medium_beside_a_kept_expert(tmp_path, monkeypatch):
    run, norms = tmp_path / "run", [2.0, 30.0, 44.0, 70.0]
    fake = fake_sac_run(run, [_raw(n) for n in norms], lambda i: 100_000 * (i + 1), lambda i: [10_000] + [100_000] * i)
    monkeypatch.setattr(select, "evaluate_checkpoints", lambda *a, **k: fake)
    monkeypatch.setattr(
        target_select, "score_policy", lambda env, path, rule, workers: _score(44.0 if "0002" in path else 10.0)
    )
    root = tmp_path / "policies"
    expert = policy_io.NumpyPolicy(dict(np.load(_policy_file(tmp_path / "expert_run", seed=9))))
    policy_io.save_policy(expert, policy_io.PolicyCard(env="hopper", name="expert"), root)
    before = (root / "hopper" / "expert.npz").read_bytes()
    with pytest.raises(policy_io.PolicyNotShippedError):  # nothing to keep: refused before anything is deleted
        select.select_and_ship(run, "hopper", policy_dir=tmp_path / "empty", keep_expert=True)
    out = select.select_and_ship(run, "hopper", policy_dir=root, replay_sequence=2, keep_expert=True)
    assert (root / "hopper" / "expert.npz").read_bytes() == before
    assert out["medium"]["eval_episodes"] == 120 and "medium rule d4rl_target" in out["medium"]["notes"]
    assert out["medium"]["checkpoint_index"] == 2 and out["replay"]["buffer_rows"] == 210_000
    assert len(json.loads((run / "medium_selection.json").read_text())) == 4
    # shipping that choice again, from the saved screen and full scores: nothing is scored anew
    screened = []
    monkeypatch.setattr(
        select, "evaluate_checkpoints", lambda *a, skip, **k: screened.extend(set(range(4)) - skip) or []
    )
    monkeypatch.setattr(target_select, "score_policy", lambda *a, **k: pytest.fail("scored again"))
    (run / "cpu_eval.json").write_text(json.dumps(fake))
    again = select.select_and_ship(
        run, "hopper", policy_dir=root, replay_sequence=2, keep_expert=True, medium_checkpoint=2, reuse_evals=True
    )
    assert "medium fixed at checkpoint 2" in again["medium"]["notes"]  # the card says it was not the rule's pick
    same = lambda card: {k: v for k, v in card.items() if k != "notes"}  # noqa: E731
    assert same(again["medium"]) == same(out["medium"]) and again["replay"] == out["replay"] and not screened
    with pytest.raises(ValueError, match="medium_checkpoint=7: expected 0..3"):
        select.select_and_ship(run, "hopper", policy_dir=root, medium_checkpoint=7, reuse_evals=True)


def test_buffer_prediction_from_the_training_log():
    """The buffer at checkpoint i: the training episodes ended up to i and their mean return, by hand."""
    log = [
        {"checkpoint": 0, "train_episodes": 100, "train_return": 10.0},
        {"checkpoint": 1, "train_episodes": 0, "train_return": float("nan")},  # no episode ended in chunk 1
        {"checkpoint": 2, "train_episodes": 50, "train_return": 400.0},
    ]
    b = target_select.buffer_prediction(log, 2)
    assert b == {"buffer_episodes": 150, "buffer_return_mean": pytest.approx((100 * 10.0 + 50 * 400.0) / 150)}
    assert target_select.buffer_prediction(log, 0)["buffer_episodes"] == 100
    # hopper-medium-replay-v2: 2,041 episodes, 14.98 points
    near = target_select.judge_buffer({"buffer_episodes": 2100, "buffer_return_mean": _raw(16.0)}, "hopper")
    many = target_select.judge_buffer({"buffer_episodes": 2853, "buffer_return_mean": _raw(16.0)}, "hopper")
    weak = target_select.judge_buffer({"buffer_episodes": 2100, "buffer_return_mean": _raw(9.0)}, "hopper")
    assert near["buffer_ok"] and not many["buffer_ok"] and not weak["buffer_ok"]
    assert near["buffer_normalized"] == pytest.approx(16.0)


def test_buffer_preview_ranks_after_the_replay_size():
    scores = {0: _score(43.0), 1: _score(45.0)}
    steps = [400_000, 400_000]  # both buffers of D4RL's size
    good = {"buffer_episodes": 2000, "buffer_return_mean": _raw(15.0)}
    bad = {"buffer_episodes": 5000, "buffer_return_mean": _raw(5.0)}
    screen = [{"checkpoint": i, "return_mean": scores[i]["return_mean"]} for i in range(2)]
    fake = lambda env, path, rule, workers: scores[int(path)]  # noqa: E731
    pick = lambda buffers: pick_by_target(  # noqa: E731
        "hopper", screen, ["0", "1"], steps, TargetRule(), score_fn=fake, buffers=buffers
    )[0]
    assert pick([bad, good]) == 1 and pick([good, bad]) == 0  # without it: the nearer, checkpoint 1
    assert pick(None) == 1


def test_an_extended_run_screens_and_scores_only_what_is_new(tmp_path, monkeypatch):
    """After more checkpoints (a run resumed with a larger --total_steps), a second selection screens the
    new checkpoints only and keeps the full scores of candidates whose policy file is unchanged."""
    run, norms = tmp_path / "run", [2.0, 30.0, 38.0, 70.0]
    fake = fake_sac_run(run, [_raw(n) for n in norms], lambda i: 100_000 * (i + 1), lambda i: [10_000] + [100_000] * i)
    screened, scored = [], []

    def screen(*a, skip=frozenset(), **k):
        new = [e for e in fake if e["checkpoint"] not in skip]
        screened.append([e["checkpoint"] for e in new])
        return new

    def score(env, path, rule, workers):
        i = int(path.split("ckpt_")[1][:4])
        scored.append(i)
        return _score(45.0 if i == 4 else norms[i] if i < 4 else 80.0)

    monkeypatch.setattr(select, "evaluate_checkpoints", screen)
    monkeypatch.setattr(target_select, "score_policy", score)
    root, rule = tmp_path / "policies", TargetRule(candidates=3)
    with pytest.raises(NoCheckpointInBand, match="smaller --checkpoint_every"):
        select.select_and_ship(run, "hopper", policy_dir=root, target_rule=rule)
    assert screened == [[0, 1, 2, 3]] and sorted(scored) == [1, 2, 3]
    # the run goes on: checkpoint 4 lands in band; checkpoint 3's file changed (another run in the directory)
    fake = fake_sac_run(
        run, [_raw(n) for n in norms + [45.0]], lambda i: 100_000 * (i + 1), lambda i: [10_000] + [100_000] * i
    )
    json.dump(fake[:4], (run / "cpu_eval.json").open("w"))
    stem = run / "checkpoints" / "ckpt_0003.npz"
    np.savez(stem, **{k: v + 1.0 for k, v in np.load(stem).items()})
    screened.clear()
    scored.clear()
    out = select.select_and_ship(run, "hopper", policy_dir=root, target_rule=TargetRule(candidates=4), reuse_evals=True)
    assert screened == [[4]] and sorted(scored) == [3, 4]  # 1 and 2 kept their scores
    assert out["medium"]["checkpoint_index"] == 4
    rows = json.loads((run / "medium_selection.json").read_text())
    assert [r["checkpoint"] for r in rows] == [1, 2, 3, 4] and rows[0]["scoring"]["min_episodes"] == 100
    # other scoring settings score again
    scored.clear()
    select.select_and_ship(
        run, "hopper", policy_dir=root, target_rule=TargetRule(candidates=4, min_episodes=200), reuse_evals=True
    )
    assert sorted(scored) == [1, 2, 3, 4]
