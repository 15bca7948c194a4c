"""D4RL collection rules, determinism, replay check, stitching and task resolution.

Reference: ``Farama-Foundation/D4RL`` ``scripts/generation/mujoco/{collect_data,convert_buffer,stitch_dataset}.py``.
"""

import hashlib
import json
import math

import h5py
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cocoa_jax import data, networks
from cocoa_jax.behavior import policy_io
from cocoa_jax.data import DatasetError
from cocoa_jax.datagen import check_dataset, collect, dataset_summary, generate, get_dataset, stitch
from cocoa_jax.datagen.collect import CollectConfig
from cocoa_jax.datagen.generate import load_replay_manifest, replay_budgets


def _sha(path):
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _ship_fake(policy_dir, env="hopper", obs_dim=11, act_dim=3, names=("medium", "expert")):
    """Small untrained policies (tests only), with a shrunken log-std so hopper survives a little."""
    for i, name in enumerate(names):
        actor = networks.make_actor(networks.NetConfig(hidden_dims=(8, 8)), act_dim)
        p = policy_io.policy_from_flax(actor.init(jax.random.key(i), jnp.zeros((1, obs_dim))))
        w = dict(p.weights)
        w["last_fc_log_std.bias"] = np.full(act_dim, -1.0 - i, np.float32)
        policy_io.save_policy(
            policy_io.NumpyPolicy(w), policy_io.PolicyCard(env=env, name=name, training_step=10 * i), policy_dir
        )


def _episodes(d):
    ends = np.flatnonzero(d["terminals"] | d["timeouts"])
    starts = np.concatenate([[0], ends[:-1] + 1])
    return starts, ends


def test_episode_mode_rules_halfcheetah_timeouts_only():
    d = collect(CollectConfig("halfcheetah", num_envs=3, max_episode_steps=30), [None], num_transitions=100)
    assert len(d["observations"]) == 100  # exactly N
    assert not d["terminals"].any()  # halfcheetah never terminates (D4RL issue #22)
    np.testing.assert_array_equal(np.flatnonzero(d["timeouts"]), [29, 59, 89])  # t == max only
    assert not (d["terminals"] | d["timeouts"])[-1]  # the last trajectory is incomplete (10 of 30 rows)
    np.testing.assert_array_equal(d["action_log_probs"], np.float32(-6 * math.log(2.0)))  # random: constant
    assert np.abs(d["actions"]).max() <= 1.0
    # within an episode next_observations[t] == observations[t + 1]; qpos/qvel are pre-step
    starts, ends = _episodes(d)
    inner = np.setdiff1d(np.arange(99), ends)
    np.testing.assert_array_equal(d["next_observations"][inner], d["observations"][inner + 1])
    np.testing.assert_array_equal(d["observations"][:, :8], d["qpos"][:, 1:])


def test_episode_mode_rules_hopper_terminals(tmp_path):
    _ship_fake(tmp_path)
    policy, _ = policy_io.load_policy("hopper", "medium", tmp_path)
    d = collect(CollectConfig("hopper", num_envs=4, max_episode_steps=40), [policy], num_transitions=600)
    assert len(d["rewards"]) == 600 and not (d["terminals"] & d["timeouts"]).any()
    starts, ends = _episodes(d)
    lengths = ends - starts + 1
    assert (lengths <= 40).all()
    np.testing.assert_array_equal(d["timeouts"][ends], lengths == 40)  # timeout exactly at the limit
    np.testing.assert_array_equal(d["terminals"][ends], lengths < 40)  # else only the env's termination
    assert d["terminals"].sum() > 0
    # terminal rows' next states are unhealthy for hopper (z <= 0.7 or |angle| >= 0.2 or |rest| >= 100)
    nxt = d["next_observations"][d["terminals"]]
    unhealthy = (nxt[:, 0] <= 0.7) | (np.abs(nxt[:, 1]) >= 0.2) | (np.abs(nxt[:, 1:]) >= 100).any(1)
    assert unhealthy.all()
    # sampled actions: log-probs vary and are the tanh-Gaussian's, not the mean's constant
    assert np.std(d["action_log_probs"]) > 0


def test_budget_mode_cuts_iterations_with_timeouts():
    budgets = [(0, 25), (1, 25), (0, 7)]
    d = collect(CollectConfig("halfcheetah", num_envs=2, max_episode_steps=10), [None, None], budgets=budgets)
    assert len(d["rewards"]) == 57
    # each iteration: episodes of 10 (timeouts at 10), then the budget cut at 25 / 7 is also a timeout
    np.testing.assert_array_equal(np.flatnonzero(d["timeouts"]), [9, 19, 24, 34, 44, 49, 56])
    assert replay_budgets([{"steps": 2500}, {"steps": 500}], 1000, None) == [(0, 1000), (0, 1000), (0, 500), (1, 500)]
    scaled = replay_budgets([{"steps": 2}, {"steps": 1}], 1000, 10)  # 2:1 -> 7:3 (largest remainder)
    assert scaled == [(0, 7), (1, 3)]


def test_parallel_collection_equals_serial(tmp_path):
    # Each unit's rows depend only on its index, so worker processes (chunks of units, concatenated
    # in order) and the number of envs per process change nothing, in both modes.
    _ship_fake(tmp_path)
    policy, _ = policy_io.load_policy("hopper", "medium", tmp_path)
    cfg = CollectConfig("hopper", num_envs=2, max_episode_steps=40)
    serial = collect(CollectConfig("hopper", num_envs=3, max_episode_steps=40), [policy], num_transitions=900)
    parallel = collect(cfg, [policy], num_transitions=900, workers=2)
    budgets = [(0, 30), (1, 45), (0, 7), (1, 60), (0, 33)]
    serial_b = collect(cfg, [None, policy], budgets=budgets)
    parallel_b = collect(cfg, [None, policy], budgets=budgets, workers=2)
    for a, b in ((serial, parallel), (serial_b, parallel_b)):
        assert a.keys() == b.keys()
        for k in a:
            assert a[k].dtype == b[k].dtype
            np.testing.assert_array_equal(a[k], b[k])
    assert len(parallel["rewards"]) == 900 and len(parallel_b["rewards"]) == 175
    assert serial["terminals"].any() and serial["timeouts"].any()  # both episode ends are exercised
    with pytest.raises(ValueError, match="workers"):
        collect(cfg, [policy], num_transitions=10, workers=0)


def test_regeneration_is_byte_identical_and_replay_check(tmp_path):
    a = generate("hopper-random-v2", tmp_path / "a.hdf5", 3000, num_envs=4)
    b = generate("hopper-random-v2", tmp_path / "b.hdf5", 3000, num_envs=4)
    assert _sha(a) == _sha(b)
    w = generate("hopper-random-v2", tmp_path / "w.hdf5", 3000, num_envs=4, workers=2)
    assert _sha(a) == _sha(w)  # worker processes do not change the file
    c = generate("hopper-random-v2", tmp_path / "c.hdf5", 3000, num_envs=4, seed=1)
    assert _sha(a) != _sha(c)
    raw = data.load_task("hopper-random-v2", path=a)  # the foundation loader accepts it
    assert len(raw) == 3000 and raw.metadata["generator"] == "cocoa_jax"
    assert raw.metadata["env_name"] == "hopper" and "generator_version" in raw.metadata
    r = check_dataset(a, dynamics_rows=100)
    assert r.ok and r.rows_checked == 3000 and r.max_obs_error < 1e-6 and r.max_next_obs_error < 1e-3
    # corrupt one observation: the check names the row
    with h5py.File(a, "r+") as f:
        f["observations"][1234, 2] += 0.01
    with pytest.raises(DatasetError, match="row 1234"):
        check_dataset(a)
    # and an off-by-one qpos (D4RL's v1 bug) fails too
    raw2 = data.load_d4rl_hdf5(b)
    raw2.infos["qpos"] = np.roll(raw2.infos["qpos"], 1, axis=0)
    assert not check_dataset(raw2, "hopper", raise_on_failure=False, max_rows=200).ok


def test_medium_expert_stitching_and_metadata(tmp_path):
    pol = tmp_path / "policies"
    _ship_fake(pol)
    n = 500
    med = generate("hopper-medium-v2", tmp_path / "m.hdf5", n, policy_dir=pol, num_envs=4)
    exp = generate("hopper-expert-v2", tmp_path / "e.hdf5", n, policy_dir=pol, num_envs=4)
    me = generate("hopper-medium-expert-v2", tmp_path / "me.hdf5", n, policy_dir=pol, num_envs=4)
    m, e, s = (data.load_d4rl_hdf5(p) for p in (med, exp, me))
    last_end = int(np.flatnonzero(m.terminals | m.timeouts)[-1])  # by hand: cut after medium's last end
    assert len(s) == min(last_end + 1 + n, 2 * n)
    np.testing.assert_array_equal(s.observations[: last_end + 1], m.observations[: last_end + 1])
    np.testing.assert_array_equal(s.observations[last_end + 1 :], e.observations[: len(s) - last_end - 1])
    assert m.metadata["algorithm"] == "SAC" and set(m.metadata["policy"]) >= {
        "fc0",
        "fc1",
        "last_fc",
        "last_fc_log_std",
    }
    assert json.loads(m.metadata["policy_card"])["name"] == "medium"
    assert m.metadata["policy"]["fc0"]["weight"].shape == (8, 11)
    assert check_dataset(me).ok
    # stitch by hand on a toy
    first = {"terminals": np.array([0, 1, 0, 0], bool), "timeouts": np.zeros(4, bool), "x": np.arange(4)}
    second = {"terminals": np.zeros(3, bool), "timeouts": np.zeros(3, bool), "x": np.arange(10, 13)}
    np.testing.assert_array_equal(stitch(first, second, max_size=4)["x"], [0, 1, 10, 11])


def test_medium_replay_from_manifest(tmp_path):
    pol = tmp_path / "policies"
    _ship_fake(pol, names=("medium", "replay_00", "replay_01"))
    (pol / "hopper" / "replay.json").write_text(
        json.dumps(
            {
                "iteration_steps": 100,
                "segments": [
                    {"policy": "random", "steps": 150},
                    {"policy": "replay_00", "steps": 100},
                    {"policy": "replay_01", "steps": 50},
                ],
            }
        )
    )
    path = generate("hopper-medium-replay-v2", tmp_path / "mr.hdf5", policy_dir=pol, num_envs=3)
    raw = data.load_d4rl_hdf5(path)
    assert len(raw) == 300
    lp = raw.infos["action_log_probs"]
    np.testing.assert_array_equal(lp[:150], np.float32(-3 * math.log(2.0)))  # the random warm-up first
    assert np.std(lp[150:]) > 0
    assert raw.timeouts[[99, 149, 249, 299]].all()  # iteration cuts (100 steps) end in timeouts
    assert "replay_manifest" in raw.metadata and check_dataset(raw, "hopper").ok


def test_recipe_files_missing_a_field_are_clear_errors(tmp_path):
    # what select_and_ship writes always has these fields; a file without them is refused, not defaulted
    (tmp_path / "hopper").mkdir()
    (tmp_path / "hopper" / "replay.json").write_text(json.dumps({"segments": [{"policy": "random", "steps": 5}]}))
    with pytest.raises(DatasetError, match="iteration_steps"):
        load_replay_manifest("hopper", tmp_path)
    card = json.loads(policy_io.PolicyCard(env="hopper", name="medium").to_json())
    del card["hidden_dims"]
    with pytest.raises(DatasetError, match="not a valid policy card.*hidden_dims"):
        policy_io.PolicyCard.from_json(json.dumps(card), "medium.json")


def test_get_dataset_resolution_and_cache(tmp_path, caplog):
    cache, d4rl_dir = tmp_path / "cache", tmp_path / "d4rl"
    # a policy directory without the policy: a clear error naming the training command
    with pytest.raises(policy_io.PolicyNotShippedError, match="train_behavior --env=walker2d"):
        get_dataset("walker2d-medium-v2", 1000, cache, policy_dir=tmp_path / "none")
    path, source = get_dataset("hopper-random-v2", 2000, cache, progress=False, num_envs=4)
    assert source == f"generated by cocoa_jax at {path}" and path.parent == cache
    mtime = path.stat().st_mtime_ns
    path2, _ = get_dataset("hopper-random-v2", 2000, cache, progress=False)  # cached, even with other num_envs
    assert path2 == path and path.stat().st_mtime_ns == mtime
    # a user's D4RL file wins for the default recipe
    raw = data.load_d4rl_hdf5(path)
    d4rl_dir.mkdir()
    user = d4rl_dir / "hopper_random-v2.hdf5"
    data.write_d4rl_hdf5(
        user,
        {
            "observations": raw.observations,
            "actions": raw.actions,
            "rewards": raw.rewards,
            "terminals": raw.terminals,
            "timeouts": raw.timeouts,
        },
    )
    p, source = get_dataset("hopper-random-v2", cache_dir=cache, d4rl_dir=d4rl_dir)
    assert p == user and source == f"d4rl file at {user}"
    s = dataset_summary(path, "hopper")
    assert s["transitions"] == 2000 and s["episodes"] == s["complete_episodes"] + 1
    assert 0.0 < s["normalized_mean"] < 5.0  # uniform random hopper: near D4RL's REF_MIN


def test_our_dir_rule(monkeypatch, tmp_path):
    from cocoa_jax.datagen import our_dataset_dir

    monkeypatch.delenv("COCOA_JAX_DATASET_DIR", raising=False)
    monkeypatch.setenv("D4RL_DATASET_DIR", str(tmp_path))
    assert our_dataset_dir() == tmp_path / "cocoa_jax"  # never D4RL's own folder
    monkeypatch.setenv("COCOA_JAX_DATASET_DIR", str(tmp_path / "x"))
    assert our_dataset_dir() == tmp_path / "x"
    assert our_dataset_dir(tmp_path / "y") == tmp_path / "y"


def test_an_earlier_generator_version_stays_reachable(tmp_path):
    """Version 1 (medium = a third of the expert) collects from its own policies, into its own file name,
    with the same collection code: its arrays are those of its policies collected under the current one."""
    v1 = "cocoa_jax-datasets-1"
    v1_dir = policy_io.policy_dir_for(v1)
    assert v1_dir != policy_io.policy_dir_for() and policy_io.GENERATOR_VERSION != v1
    _, card = policy_io.load_policy("hopper", "medium", v1_dir)
    assert card.generator_version == v1
    old, _ = get_dataset("hopper-medium-v2", 1500, tmp_path / "a", progress=False, generator_version=v1)
    assert old.name == "hopper_medium-v2-n1500-s0-gen1.hdf5"
    same, _ = get_dataset("hopper-medium-v2", 1500, tmp_path / "b", progress=False, policy_dir=v1_dir)
    a, b = data.load_d4rl_hdf5(old), data.load_d4rl_hdf5(same)
    np.testing.assert_array_equal(a.observations, b.observations)
    np.testing.assert_array_equal(a.actions, b.actions)
    assert json.loads(a.metadata["recipe"])["generator_version"] == v1
    assert json.loads(b.metadata["recipe"])["generator_version"] == policy_io.GENERATOR_VERSION
    with pytest.raises(DatasetError, match="generator_version='cocoa_jax-datasets-0': expected one of"):
        get_dataset("hopper-medium-v2", 1500, tmp_path / "c", generator_version="cocoa_jax-datasets-0")


def test_medium_expert_from_cached_parts_is_the_same_file(tmp_path, caplog):
    """medium-expert collects exactly the medium and expert datasets, then stitches: with both cached it
    stitches them instead, into the same bytes."""
    pol = tmp_path / "pol"
    _ship_fake(pol)
    fresh, _ = get_dataset("hopper-medium-expert-v2", 1200, tmp_path / "a", progress=False, policy_dir=pol)
    cache = tmp_path / "b"
    for kind in ("medium", "expert"):
        get_dataset(f"hopper-{kind}-v2", 1200, cache, progress=False, policy_dir=pol)
    with caplog.at_level("INFO", logger="cocoa_jax.datagen.registry"):
        stitched, _ = get_dataset("hopper-medium-expert-v2", 1200, cache, progress=False, policy_dir=pol)
    assert "stitching the cached medium and expert files" in caplog.text
    assert _sha(stitched) == _sha(fresh)
