"""Online SAC pieces against hand-derived answers: ring buffer, bootstrap masks, a tiny run, policy export."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import struct

from cocoa_jax import networks
from cocoa_jax.behavior import policy_io, sac, select
from cocoa_jax.data import ring_push, ring_sample
from cocoa_jax.run_io import CheckpointStore
from tests.helpers import fake_sac_run


@struct.dataclass
class ToyState:
    obs: jax.Array
    reward: jax.Array
    done: jax.Array
    terminated: jax.Array
    truncated: jax.Array
    steps: jax.Array
    act: jax.Array  # zero-size, as MJX's data.act in models without actuator state (checkpointing must cope)


class ToyEnv:
    """1-D point: x' = x + 0.3 a, reward -|x'|; terminates when |x'| > 2, truncates at max steps."""

    obs_dim, action_size = 2, 1

    def __init__(self, max_episode_steps=10):
        self.max_episode_steps = max_episode_steps

    def _state(self, x, reward, terminated, steps):
        truncated = steps >= self.max_episode_steps
        return ToyState(
            jnp.stack([x, jnp.float32(1.0)]),
            jnp.float32(reward),
            terminated | truncated,
            terminated,
            truncated,
            steps,
            jnp.zeros((0,)),
        )

    def reset(self, key):
        return self._state(jax.random.uniform(key, (), minval=-1.0, maxval=1.0), 0.0, jnp.bool_(False), jnp.int32(0))

    def step(self, s, a):
        x = s.obs[0] + 0.3 * a[0]
        return self._state(x, -jnp.abs(x), jnp.abs(x) > 2.0, s.steps + 1)


def test_ring_buffer_wraps_and_overwrites_oldest():
    buf = sac.buffer_init(5, 1, 1)
    for start in (0, 3, 6):  # pushes of 3 rows: 0-2, 3-5, 6-8
        rows = {
            "obs": jnp.arange(start, start + 3.0)[:, None],
            "action": jnp.zeros((3, 1)),
            "reward": jnp.arange(start, start + 3.0),
            "next_obs": jnp.zeros((3, 1)),
            "mask": jnp.ones(3),
            "policy_id": jnp.full(3, start, jnp.int32),
        }
        buf = ring_push(buf, rows)
    # 9 rows into capacity 5: rows 4..8 remain; 5,6,7,8 overwrote positions 0..3, position 4 holds row 4.
    np.testing.assert_array_equal(np.asarray(buf.data["reward"]), [5, 6, 7, 8, 4])
    assert int(buf.ptr) == 9 % 5 and int(buf.size) == 5
    np.testing.assert_array_equal(sac.buffer_histogram(buf, 7)[[1 + 3, 1 + 6]], [2, 3])  # ids 3: rows 4,5; 6: 6-8
    batch = ring_sample(buf, jax.random.key(0), 64)
    assert set(np.asarray(batch["reward"]).tolist()) <= {4.0, 5.0, 6.0, 7.0, 8.0}
    # before the buffer is full only the filled rows count (the empty slots are zeros, not warm-up rows)
    part = ring_push(sac.buffer_init(5, 1, 1), jax.tree.map(lambda x: x[:2], rows))
    np.testing.assert_array_equal(sac.buffer_histogram(part, 7), [0, 0, 0, 0, 0, 0, 0, 2])


def test_bootstrap_mask_truncation_vs_termination():
    env = ToyEnv(max_episode_steps=3)
    s = env.reset(jax.random.key(0)).replace(obs=jnp.array([1.9, 1.0]))
    nxt, trans, done, _ = sac.env_step(env, s, jnp.array([1.0]), jax.random.key(1))  # x=2.2: terminated
    assert bool(done) and float(trans["mask"]) == 0.0
    assert int(nxt.steps) == 0  # auto-reset
    np.testing.assert_allclose(trans["next_obs"], [2.2, 1.0], rtol=1e-6)  # the true final obs, not the reset one
    s = env.reset(jax.random.key(0)).replace(obs=jnp.array([0.0, 1.0]), steps=jnp.int32(2))
    nxt, trans, done, _ = sac.env_step(env, s, jnp.array([0.0]), jax.random.key(1))  # step 3 = time limit
    assert bool(done) and float(trans["mask"]) == 1.0  # bootstrap through truncation
    assert int(nxt.steps) == 0


def _tiny_cfg(**kw):
    base = dict(
        env="hopper",
        num_envs=4,
        updates_per_step=4,
        random_steps=256,
        checkpoint_every=128,
        total_steps=256 + 6 * 128,
        buffer_size=2048,
        batch_size=64,
        hidden_dims=(32, 32),
        max_episode_steps=10,
        eval_episodes=4,
        eval_every=3,
    )
    return sac.SACConfig(**(base | kw))


def test_updates_schedule_by_hand_and_its_checks():
    cfg = _tiny_cfg(updates_schedule=((512, 8), (768, 2)))  # chunks start at 256, 384, 512, 640, 768, ...
    assert [cfg.updates_for_chunk(k) for k in range(1, 7)] == [8, 8, 2, 2, 4, 4]
    for bad in (((300, 8),), ((768, 2), (512, 8)), ((512, 0),), ((256, 8),)):
        with pytest.raises(ValueError, match="updates_schedule"):
            _tiny_cfg(updates_schedule=bad).validate()


@pytest.mark.slow  # ~25 s; only regenerating the behaviour policies uses a UTD schedule
def test_updates_schedule_runs_its_chunks_with_their_counts_and_old_runs_resume(tmp_path):
    """A scheduled run's first chunks are those of a run at the scheduled count (bitwise); later ones
    differ; a run whose config.json predates the field resumes."""
    ckpt = lambda d, i: dict(np.load(d / "checkpoints" / f"ckpt_{i:04d}.npz"))  # noqa: E731
    scheduled = _tiny_cfg(total_steps=256 + 4 * 128, updates_per_step=2, updates_schedule=((512, 8),), eval_episodes=0)
    sac.train(scheduled, tmp_path / "a", env=ToyEnv(10))
    sac.train(_tiny_cfg(total_steps=256 + 4 * 128, updates_per_step=8, eval_episodes=0), tmp_path / "b", env=ToyEnv(10))
    for i in range(3):
        for k, v in ckpt(tmp_path / "b", i).items():
            np.testing.assert_array_equal(ckpt(tmp_path / "a", i)[k], v)
    assert any((ckpt(tmp_path / "a", 4)[k] != v).any() for k, v in ckpt(tmp_path / "b", 4).items())
    old = tmp_path / "b" / "config.json"
    saved = json.loads(old.read_text())
    del saved["updates_schedule"]
    old.write_text(json.dumps(saved))
    longer = _tiny_cfg(total_steps=256 + 5 * 128, updates_per_step=8, eval_episodes=0)
    assert sac.train(longer, tmp_path / "b", env=ToyEnv(10))["checkpoint"] == 5


# slow: behaviour-policy training is rare (the policies are shipped)
@pytest.mark.slow
def test_tiny_sac_run_learns_checkpoints_and_provenance(tmp_path):
    cfg = _tiny_cfg(total_steps=256 + 12 * 128, updates_per_step=8, eval_episodes=16, eval_every=6)
    lines = []
    last = sac.train(cfg, tmp_path, lines.append, env=ToyEnv(10))
    assert [line["checkpoint"] for line in lines] == list(range(13))
    for line in lines[1:]:
        for k in ("critic_loss", "actor_loss", "alpha", "q"):
            assert np.isfinite(line[k]), (k, line)
    assert all("eval_stochastic_mean" in lines[i] for i in (0, 6, 12)) and "eval_stochastic_mean" not in lines[1]
    # provenance: 256 random rows, then 128 per chunk tagged with the checkpoint that started the chunk
    assert last["buffer_histogram"] == [256] + [128] * 12 + [0]
    assert sac.read_log(tmp_path)[-1]["env_step"] == cfg.random_steps + 12 * cfg.checkpoint_every
    p = policy_io.NumpyPolicy(dict(np.load(tmp_path / "checkpoints" / "ckpt_0012.npz")))
    assert p.obs_dim == 2 and p.act_dim == 1
    card = json.loads((tmp_path / "checkpoints" / "ckpt_0012.json").read_text())
    assert card["training_step"] == last["env_step"] and card["checkpoint_index"] == 12
    # it learns: random actions drift away from 0 (return about -5..-8); a learnt policy walks to x=0.
    assert lines[-1]["eval_deterministic_mean"] > lines[0]["eval_deterministic_mean"] + 1.0, (lines[0], lines[-1])
    assert lines[-1]["eval_deterministic_mean"] > -3.0


def _strip_wall(lines):
    return [{k: v for k, v in line.items() if k != "wall_s"} for line in lines]


class Killed(Exception):
    pass


def _kill_at(checkpoint):
    def log_fn(line):  # runs after the log line is written and before that chunk's state is saved
        if line["checkpoint"] == checkpoint:
            raise Killed

    return log_fn


# slow: behaviour-policy training is rare (the policies are shipped)
@pytest.mark.slow
def test_killed_sac_run_resumes_to_the_uninterrupted_result(tmp_path):
    """Killed after chunk 3's log line (state saved every 2, so chunk 3 is recomputed), resumed: same log, actor."""
    cfg = _tiny_cfg(eval_episodes=0)
    straight = sac.train(cfg, tmp_path / "a", env=ToyEnv(10))
    with pytest.raises(Killed):
        sac.train(cfg, tmp_path / "b", _kill_at(3), env=ToyEnv(10), state_every=2)
    assert len(sac.read_log(tmp_path / "b")) == 4
    assert CheckpointStore(tmp_path / "b" / "state").latest_step() == 2
    resumed = sac.train(cfg, tmp_path / "b", env=ToyEnv(10), state_every=2)
    assert resumed["checkpoint"] == straight["checkpoint"] == 6
    log_a, log_b = sac.read_log(tmp_path / "a"), sac.read_log(tmp_path / "b")
    assert [line["checkpoint"] for line in log_b] == list(range(7))  # chunk 3's first line was cut, not doubled
    assert _strip_wall(log_a) == _strip_wall(log_b)
    for k in (3, 6):
        a = np.load(tmp_path / "a" / "checkpoints" / f"ckpt_{k:04d}.npz")
        b = np.load(tmp_path / "b" / "checkpoints" / f"ckpt_{k:04d}.npz")
        for name in a.files:
            np.testing.assert_array_equal(a[name], b[name], err_msg=f"ckpt {k} {name}")
    # a finished run called again does no more work and returns its last line
    again = sac.train(cfg, tmp_path / "b", env=ToyEnv(10), state_every=2)
    assert _strip_wall([again]) == _strip_wall([log_a[-1]])
    # other settings on the same directory: a clear error naming config.json and the field
    with pytest.raises(ValueError, match=r"config\.json.*batch_size"):
        sac.train(_tiny_cfg(eval_episodes=0, batch_size=32), tmp_path / "b", env=ToyEnv(10))
    with pytest.raises(ValueError, match=r"config\.json.*buffer_size"):  # a shape change: still our error
        sac.train(_tiny_cfg(eval_episodes=0, buffer_size=1024), tmp_path / "b", env=ToyEnv(10))


# slow: behaviour-policy training is rare (the policies are shipped)
@pytest.mark.slow
def test_sac_run_extended_by_total_steps_equals_the_longer_run(tmp_path):
    """A finished run resumed with a larger total_steps continues the same program: its checkpoints are
    those of a run started with the larger total; a smaller total is refused."""
    long = _tiny_cfg(eval_episodes=0)
    short = _tiny_cfg(eval_episodes=0, total_steps=256 + 3 * 128)
    sac.train(long, tmp_path / "a", env=ToyEnv(10))
    sac.train(short, tmp_path / "b", env=ToyEnv(10))
    last = sac.train(long, tmp_path / "b", env=ToyEnv(10))
    assert last["checkpoint"] == 6 and [ln["checkpoint"] for ln in sac.read_log(tmp_path / "b")] == list(range(7))
    for k in (3, 4, 6):
        a = np.load(tmp_path / "a" / "checkpoints" / f"ckpt_{k:04d}.npz")
        b = np.load(tmp_path / "b" / "checkpoints" / f"ckpt_{k:04d}.npz")
        for name in a.files:
            np.testing.assert_array_equal(a[name], b[name], err_msg=f"ckpt {k} {name}")
    with pytest.raises(ValueError, match=r"config\.json.*total_steps"):
        sac.train(short, tmp_path / "b", env=ToyEnv(10))


def test_sac_state_saving_schedules(tmp_path):
    cfg = _tiny_cfg(eval_episodes=0)
    # stop_after saves at the call's last chunk, whatever the interval, so no finished chunk is redone.
    part = sac.train(cfg, tmp_path / "stop", env=ToyEnv(10), state_every=100, stop_after=2)
    assert part["checkpoint"] == 2 and CheckpointStore(tmp_path / "stop" / "state").latest_step() == 2
    # A time interval of 0 s saves after every chunk; of 1e9 s only after the last one.
    with pytest.raises(Killed):
        sac.train(cfg, tmp_path / "every", _kill_at(4), env=ToyEnv(10), state_every_s=0.0)
    assert CheckpointStore(tmp_path / "every" / "state").latest_step() == 3
    with pytest.raises(Killed):
        sac.train(cfg, tmp_path / "never", _kill_at(4), env=ToyEnv(10), state_every_s=1e9)
    assert CheckpointStore(tmp_path / "never" / "state").latest_step() is None
    resumed = sac.train(cfg, tmp_path / "never", env=ToyEnv(10), state_every_s=1e9)  # starts over, same end
    assert CheckpointStore(tmp_path / "never" / "state").latest_step() == resumed["checkpoint"] == 6
    with pytest.raises(ValueError, match="state_every_s=-1"):
        sac.train(cfg, tmp_path / "bad", env=ToyEnv(10), state_every_s=-1)


def test_numpy_policy_matches_networks_tanh_gaussian():
    actor = networks.make_actor(networks.NetConfig(hidden_dims=(16, 16)), 3)
    params = actor.init(jax.random.key(0), jnp.zeros((1, 11)))
    obs = np.random.default_rng(0).normal(size=(5, 11)).astype(np.float32)
    dist = actor.apply(params, jnp.asarray(obs))
    policy = policy_io.policy_from_flax(params)
    assert policy.weights["fc0.weight"].shape == (16, 11)  # D4RL (out, in)
    mu, log_std = policy.dist(obs)
    np.testing.assert_allclose(mu, dist.mu, atol=1e-5)
    np.testing.assert_allclose(log_std, dist.log_std, atol=1e-5)
    eps = np.asarray(jax.random.normal(jax.random.key(3), mu.shape))
    a, logp = policy.sample(obs, eps)
    u = dist.mu + jnp.exp(dist.log_std) * eps
    a_ref = jnp.tanh(u)
    np.testing.assert_allclose(a, a_ref, atol=1e-5)
    np.testing.assert_allclose(logp, dist._log_prob_pre_tanh(u, a_ref), atol=1e-3)
    meta = policy.d4rl_metadata()
    assert meta["output_distribution"] == "tanh_gaussian" and set(meta["last_fc_log_std"]) == {"weight", "bias"}


def test_policy_roundtrip_card_and_missing_policy_error(tmp_path):
    actor = networks.make_actor(networks.NetConfig(hidden_dims=(8, 8)), 3)
    policy = policy_io.policy_from_flax(actor.init(jax.random.key(0), jnp.zeros((1, 11))))
    card = policy_io.PolicyCard(env="hopper", name="medium", training_step=123, eval_return_mean=1000.0)
    policy_io.save_policy(policy, card, tmp_path)
    loaded, card2 = policy_io.load_policy("hopper", "medium", tmp_path)
    assert card2.to_json() == card.to_json() and loaded.sha256() == policy.sha256()
    with pytest.raises(policy_io.PolicyNotShippedError, match="experiments.train_behavior --env=hopper"):
        policy_io.load_policy("hopper", "expert", tmp_path)
    assert policy_io.shipped_policy_bytes() < policy_io.MAX_SHIPPED_BYTES


def test_an_earlier_version_folder_as_a_layer_over_the_next(tmp_path, monkeypatch):
    new, old = tmp_path / "new", tmp_path / "old"
    for root, files in ((new, {"a.npz": b"x", "b.npz": b"y"}), (old, {"a.npz": b"x", "b.npz": b"z", "c.json": b"w"})):
        (root / "hopper").mkdir(parents=True)
        for name, data in files.items():
            (root / "hopper" / name).write_bytes(data)
    monkeypatch.setattr(policy_io, "GENERATOR_VERSIONS", {"new": new, "old": old})
    deleted = policy_io.layer_over(old, "new")
    assert deleted == [old / "hopper" / "a.npz"]  # only the file with the base's bytes goes
    assert (old / policy_io.BASE_FILE).read_text() == "new\n"
    assert policy_io.resolve_policy_file(old, "hopper/a.npz") == new / "hopper" / "a.npz"
    assert policy_io.resolve_policy_file(old, "hopper/b.npz") == old / "hopper" / "b.npz"  # its own bytes
    assert policy_io.resolve_policy_file(old, "hopper/c.json") == old / "hopper" / "c.json"
    assert policy_io.resolve_policy_file(old, "hopper/none.npz") == old / "hopper" / "none.npz"  # in no layer
    with pytest.raises(policy_io.DatasetError, match="already a layer over 'new'"):
        policy_io.layer_over(old, "new")
    # a write goes into the layer itself, never into the version it reads through
    actor = networks.make_actor(networks.NetConfig(hidden_dims=(8, 8)), 3)
    policy = policy_io.policy_from_flax(actor.init(jax.random.key(0), jnp.zeros((1, 11))))
    policy_io.save_policy(policy, policy_io.PolicyCard(env="hopper", name="a"), old)
    assert (new / "hopper" / "a.npz").read_bytes() == b"x" and (old / "hopper" / "a.npz").is_file()
    assert policy_io.load_policy("hopper", "a", old)[0].sha256() == policy.sha256()
    (old / "hopper" / "a.npz").unlink()
    (old / "hopper" / "a.json").unlink()
    (new / policy_io.BASE_FILE).write_text("old\n")
    with pytest.raises(policy_io.DatasetError, match="cycle"):
        policy_io.resolve_policy_file(old, "hopper/none.npz")
    (new / policy_io.BASE_FILE).write_text("v0\n")
    with pytest.raises(policy_io.DatasetError, match="names 'v0'"):
        policy_io.resolve_policy_file(new, "hopper/none.npz")


def test_pick_medium_and_replay_segments_by_hand():
    returns = np.array([0.0, 300.0, 850.0, 1100.0, 2000.0, 3000.0])
    assert select.pick_medium(returns, 5) == 3  # |1100 - 1000| < |850 - 1000|
    assert select.pick_medium(np.array([0.0, 900.0, 1100.0, 3000.0]), 3) == 1  # tie: the earlier one
    # buffer at medium=4: 100 random rows, ckpts 0..3 produced 10, 20, 30, 40 rows
    shipped, segs = select.replay_segments([100, 10, 20, 30, 40, 0, 0], medium=4, num_shipped=2, points="endpoints")
    assert shipped == [0, 3]
    # ckpt 0 -> 0, 1 -> 0 (nearest), 2 -> 3, 3 -> 3
    assert segs == [
        {"policy": "random", "steps": 100},
        {"policy": "replay_00", "checkpoint": 0, "steps": 30},
        {"policy": "replay_01", "checkpoint": 3, "steps": 70},
    ]
    # midpoints (version 2): the middle of [0, 2) and [2, 4), i.e. (0.5, 2.5) -> checkpoints 0 and 2 (round half
    # to even); 1 -> 0 (tie: the earlier), 3 -> 2
    shipped, segs = select.replay_segments([100, 10, 20, 30, 40, 0, 0], medium=4, num_shipped=2)
    assert shipped == [0, 2] and [s["steps"] for s in segs] == [100, 30, 70]
    # 47 producers in 8 ranges of 5.875: their middles, never the barely trained checkpoint 0
    assert select.replay_segments([1] * 49, medium=47, num_shipped=8)[0] == [2, 8, 14, 20, 26, 32, 38, 44]
    with pytest.raises(ValueError, match="points='middle'"):
        select.replay_segments([1, 1], medium=1, num_shipped=1, points="middle")


@pytest.mark.slow
def test_tiny_sac_on_mjx_halfcheetah(tmp_path):
    cfg = _tiny_cfg(env="halfcheetah", total_steps=256 + 2 * 128, max_episode_steps=20, eval_episodes=2)
    first = sac.train(cfg, tmp_path, stop_after=1)  # then resume: the run state holds MJX data (zero-size act)
    assert first["checkpoint"] == 1
    last = sac.train(cfg, tmp_path)
    assert np.isfinite(last["critic_loss"]) and last["buffer_histogram"][:3] == [256, 128, 128]
    assert [line["checkpoint"] for line in sac.read_log(tmp_path)] == [0, 1, 2]


def test_select_and_ship_expert_is_final_or_the_chosen_stop(tmp_path, monkeypatch):
    run = tmp_path / "run"
    returns = [10.0, 400.0, 900.0, 3000.0, 1200.0]  # the last policy falls, as walker2d's did
    fake = fake_sac_run(run, returns, lambda i: 1000 * (i + 1), lambda i: [100] + [50] * i)
    monkeypatch.setattr(select, "evaluate_checkpoints", lambda *a, **k: fake)

    third = dict(medium_rule="third_of_expert")
    final = select.select_and_ship(run, "hopper", policy_dir=tmp_path / "p1", replay_sequence=2, **third)
    assert (final["expert"]["checkpoint_index"], final["medium"]["checkpoint_index"]) == (4, 1)  # 1200/3 ~ 400
    stopped = select.select_and_ship(
        run, "hopper", policy_dir=tmp_path / "p2", replay_sequence=2, expert_checkpoint=3, **third
    )
    assert (stopped["expert"]["checkpoint_index"], stopped["medium"]["checkpoint_index"]) == (3, 2)  # 3000/3 ~ 900
    assert "expert: checkpoint 3" in stopped["expert"]["notes"] and stopped["expert"]["eval_return_mean"] == 3000.0
    assert stopped["replay"]["medium_checkpoint"] == 2 and stopped["replay"]["buffer_rows"] == 200
    _, card = policy_io.load_policy("hopper", "expert", tmp_path / "p2")
    assert card.training_step == 4000
    with pytest.raises(ValueError, match="expert_checkpoint=5: .*0..4"):
        select.select_and_ship(run, "hopper", policy_dir=tmp_path / "p3", expert_checkpoint=5, **third)
