"""MOPO and MOBILE: penalties against hand-computed values, rollouts that stop at termination, per-task
settings, learning on the one-step bandit (they beat BC there), and a resumed run equal to a straight one.

The hand-computed cases use a "constant" ensemble: zero weights, so every member predicts its output
bias whatever the input, with log-variances tiny enough that a sample is its mean to ~1e-6.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cocoa_jax import algos, dynamics
from cocoa_jax.algos import mobile, model_based
from cocoa_jax.cocoa.anchors import CocoaState
from cocoa_jax.data.buffer import Batch
from cocoa_jax.networks import NetConfig
from cocoa_jax.train import TrainConfig, train
from cocoa_jax.train.epoch import Carry, init_buffer, make_epoch_fn
from tests.helpers import log_rows, write_tiny_hopper

OD, AD = 3, 1
TINY_LV = -30.0  # σ = e^-15


def constant_ensemble(means, logvars, num_elites):
    """Members predict ``means[e]`` ([Δs, r]) with log-variance ``logvars[e]``, for any (s, a)."""
    means, logvars = np.asarray(means, np.float32), np.asarray(logvars, np.float32)
    cfg = dynamics.forward_config(
        OD, AD, hidden=(4,), weight_decays=(0.0, 0.0), num_members=len(means), num_elites=num_elites
    )
    model = dynamics.init_model(jax.random.key(0), cfg)
    p = model.params
    params = p.replace(
        weights=tuple(jnp.zeros_like(w) for w in p.weights),
        biases=p.biases[:-1] + (jnp.asarray(np.concatenate([means, logvars], axis=1)),),
        max_logvar=jnp.full_like(p.max_logvar, 10.0),
        min_logvar=jnp.full_like(p.min_logvar, -40.0),
    )
    return model.replace(params=params)


def _clamped_std(logvar):
    lv = dynamics.soft_clamp_logvar(jnp.asarray(logvar), jnp.float32(10.0), jnp.float32(-40.0))
    return np.exp(0.5 * np.asarray(lv))


def _algo(name, **over):
    base = dict(net=NetConfig(hidden_dims=(8,)), termination="hopper")
    return algos.make_algorithm(name, OD, AD, **(base | over))


def test_mopo_rollouts_penalise_rewards_and_stop_at_termination():
    # Elites 0-1 lower the height by 0.12 and predict reward 1.5; member 2 (not an elite) has σ = 1 per
    # output, so u = max_e ||σ_e||_2 = 2 (all members count), and every model reward is 1.5 − λ·2.
    lam = 0.75
    means = [[-0.12, 0.0, 0.0, 1.5]] * 2 + [[5.0, 5.0, 5.0, 9.0]]
    logvars = [[TINY_LV] * 4] * 2 + [[0.0] * 4]
    model = constant_ensemble(means, logvars, num_elites=2)
    alg = _algo("mopo", penalty_coef=lam, rollout_length=3, rollout_batch_size=64)
    state = alg.init(jax.random.key(1), CocoaState(None, model))
    # dataset states of height 1.0 or 0.75 (hopper lives while height > 0.7 and |angle| < 0.2)
    heights = np.where(np.arange(40) % 2 == 0, 1.0, 0.75).astype(np.float32)
    obs = np.stack([heights, np.zeros(40), np.zeros(40)], axis=1).astype(np.float32)
    data = Batch(jnp.asarray(obs), jnp.zeros((40, AD)), jnp.zeros(40), jnp.asarray(obs), jnp.zeros(40))
    rows, valid = jax.jit(alg.collect.rollout)(state, data, jax.random.key(2))
    h, n = 3, 64
    start = np.asarray(rows.observations).reshape(h, n, OD)[0, :, 0]
    valid = np.asarray(valid).reshape(h, n)
    done = np.asarray(rows.terminals).reshape(h, n)
    high = np.isclose(start, 1.0)
    assert high.any() and (~high).any()
    # 0.75 → 0.63: done at step 1 and never stored again; 1.0 → 0.88 → 0.76 → 0.64: done at step 3
    np.testing.assert_array_equal(valid, np.stack([np.ones(n, bool), high, high]))
    np.testing.assert_array_equal(done[0], (~high).astype(np.float32))
    np.testing.assert_array_equal(done[2][high], 1.0)
    np.testing.assert_array_equal(done[1][high], 0.0)
    next_h = np.asarray(rows.next_observations).reshape(h, n, OD)[..., 0]
    np.testing.assert_allclose(next_h[0], start - 0.12, atol=1e-5)
    np.testing.assert_allclose(next_h[2][high], 0.64, atol=1e-5)
    u = _clamped_std([0.0] * 4).tolist()
    np.testing.assert_allclose(np.asarray(rows.rewards), 1.5 - lam * np.linalg.norm(u), atol=1e-5)
    assert alg.collect.capacity == 64 * 3 * 5 and alg.collect.every == 1000


def test_mobile_penalty_is_the_unbiased_std_over_elites_and_zero_on_real_rows():
    # Elite k moves the state by c_k; the two target critics are Q(s, a) = w·s (no action weight), so
    # mean_m Q̄(s'_{m,k}) = w·(s + c_k) and U = std_k(w·c_k) with K − 1 in the denominator.
    c = np.array([[0.1, 0.0, 0.2], [-0.3, 0.5, 0.0], [0.0, 0.0, 1.0], [9.0, 9.0, 9.0]], np.float32)
    means = np.concatenate([c, np.zeros((4, 1), np.float32)], axis=1)
    model = constant_ensemble(means, [[TINY_LV] * 4] * 4, num_elites=3)
    model = model.replace(elites=jnp.array([0, 1, 2], jnp.int32))
    alg = _algo("mobile", net=NetConfig(hidden_dims=()), real_ratio=0.3, num_samples=4)
    state = alg.init(jax.random.key(0), CocoaState(None, model))
    w = np.array([1.0, -2.0, 0.5], np.float32)
    kernel = np.zeros((2, OD + AD, 1), np.float32)
    kernel[:, :OD, 0] = w
    target = {"params": {"critics": {"out": {"kernel": jnp.asarray(kernel), "bias": jnp.zeros((2, 1))}}}}
    state = state.replace(critic_target=target)
    obs = jax.random.normal(jax.random.key(3), (10, OD))
    act = jnp.zeros((10, AD))
    u = np.asarray(jax.jit(mobile.make_penalty(alg.config, AD))(state, obs, act, jax.random.key(4)))
    expected = np.std(c[:3] @ w, ddof=1)
    np.testing.assert_array_equal(u[:3], 0.0)  # int(10 · 0.3) = 3 dataset rows come first
    np.testing.assert_allclose(u[3:], expected, rtol=1e-4)
    np.testing.assert_allclose(
        mobile.penalty_from_q(jnp.array([[[1.0], [2.0], [6.0]], [[3.0], [2.0], [4.0]]])),
        [np.std([2.0, 2.0, 5.0], ddof=1)],
        rtol=1e-6,
    )
    # the target: y = max(r − β·U + γ(1−d)·…, 0); terminal rows leave r − β·U, clamped at 0
    beta = 2.0
    alg_b = _algo("mobile", net=NetConfig(hidden_dims=()), real_ratio=0.3, num_samples=4, penalty_coef=beta)
    r = jnp.array([-1.0, 2.0, 0.5, 3.0, 0.1, 2.0, -4.0, 1.0, 0.0, 5.0])
    batch = Batch(obs, act, r, obs, jnp.ones(10))
    _, m = jax.jit(alg_b.update)(state, batch, jax.random.key(4))
    y = np.maximum(np.asarray(r) - beta * u, 0.0)  # U does not depend on the key here (σ ≈ 0, Q ignores a)
    assert float(m["penalty_mean"]) == pytest.approx(u.mean(), rel=1e-4)
    assert float(m["target_q_mean"]) == pytest.approx(y.mean(), rel=1e-4)


def test_update_penalty_key_matches_make_penalty():
    """The update splits its key into (penalty, next, actor) keys: the first feeds ``make_penalty``."""
    c = np.array([[0.1, 0.0, 0.2], [-0.3, 0.5, 0.0], [0.0, 0.0, 1.0]], np.float32)
    model = constant_ensemble(np.concatenate([c, np.zeros((3, 1), np.float32)], 1), [[0.0] * 4] * 3, 3)
    alg = _algo("mobile", real_ratio=0.2, num_samples=3)
    state = alg.init(jax.random.key(0), CocoaState(None, model))
    obs = jax.random.normal(jax.random.key(3), (10, OD))
    batch = Batch(obs, jnp.zeros((10, AD)), jnp.zeros(10), obs, jnp.zeros(10))
    key = jax.random.key(9)
    u = jax.jit(mobile.make_penalty(alg.config, AD))(state, obs, batch.actions, jax.random.split(key, 3)[0])
    _, m = jax.jit(alg.update)(state, batch, key)
    assert float(m["penalty_mean"]) == pytest.approx(float(u.mean()), rel=1e-6) and float(u[2:].min()) > 0


def test_task_settings_follow_the_published_tables():
    c = algos.paper_config("mopo", "walker2d-medium-replay-v2")
    assert (c.penalty_coef, c.rollout_length, c.termination) == (2.5, 1, "walker2d")
    c = algos.paper_config("mopo", "hopper-medium-v2", cocoa=True)
    assert (c.penalty_coef, c.rollout_length, c.anchor_horizon) == (5.0, 10, 1)
    c = algos.paper_config("mobile", "hopper-medium-v2")
    assert (c.penalty_coef, c.rollout_length, c.auto_alpha) == (1.5, 5, False)
    c = algos.paper_config("mobile", "halfcheetah-medium-expert-v2")
    assert (c.penalty_coef, c.real_ratio, c.termination) == (1.0, 0.5, "halfcheetah")
    c = algos.paper_config("mobile", "walker2d-medium-replay-v2", cocoa=True, penalty_coef=0.3)
    assert (c.penalty_coef, c.rollout_length, c.auto_alpha) == (0.3, 3, True)  # a flag's override wins
    assert algos.run_defaults("mobile").epochs_for(True) == 2000 and algos.run_defaults("mopo").epochs_for(True) == 3000
    assert [TrainConfig(algo="mobile", cocoa=v).epochs for v in (False, True)] == [3000, 2000]
    assert algos.real_rows(256, 0.05) == 12  # the Kit's int(), not round()
    with pytest.raises(ValueError, match="termination"):
        algos.make_config("mopo", termination="ant")


# --------------------------------------------------------------------------------------------------
# Learning: the one-step bandit of test_algos_learning (best action 0.4, behaviour mean −0.2)
# --------------------------------------------------------------------------------------------------

BOD, N, A_STAR = 2, 4096, 0.4


def _reward(a):
    return 5.0 * (1.0 - (a[..., 0] - A_STAR) ** 2)


@pytest.fixture(scope="module")
def bandit():
    k1, k2 = jax.random.split(jax.random.key(1))
    obs = jax.random.normal(k1, (N, BOD))
    act = jnp.clip(-0.2 + 0.4 * jax.random.normal(k2, (N, 1)), -1.0, 1.0)
    data = Batch(obs, act, _reward(act), obs, jnp.ones(N))
    cfg = dynamics.forward_config(
        BOD, 1, hidden=(32, 32), weight_decays=(0.0, 0.0, 0.0), num_members=3, num_elites=2, max_epochs=40
    )
    arrays = {
        "observations": np.asarray(obs),
        "actions": np.asarray(act),
        "next_observations": np.asarray(obs),
        "rewards": np.asarray(data.rewards),
    }
    model, _ = dynamics.train_ensemble(cfg, arrays, jax.random.key(2))
    return data, model


def _train(alg, data, model, steps=2000, batch_size=128):
    agent = jax.tree.map(lambda x: x[None], jax.jit(alg.init)(jax.random.key(0), CocoaState(None, model)))
    buffer = init_buffer(alg, jax.tree.map(lambda x: x[0], agent), data)
    carry = Carry(agent, None if buffer is None else jax.tree.map(lambda x: x[None], buffer))
    carry, metrics = make_epoch_fn(alg, steps, batch_size, False)(carry, data, None, jax.random.key(5)[None])
    agent = jax.tree.map(lambda x: x[0], carry.agent)
    obs = jax.random.normal(jax.random.key(3), (512, BOD))
    a = jax.jit(alg.act)(alg.policy_params(agent), obs)
    return float(_reward(a).mean()), float(a.mean()), metrics


def test_mopo_and_mobile_beat_bc_on_the_bandit(bandit):
    data, model = bandit
    net = NetConfig(hidden_dims=(64,))
    fast = dict(
        actor_lr=1e-3,
        critic_lr=1e-3,
        alpha_lr=1e-3,
        lr_decay=False,
        termination="always",
        rollout_batch_size=256,
        rollout_every=100,
        real_ratio=0.05,
    )
    bc = algos.make_algorithm("bc", BOD, 1, net=net, lr=1e-3)
    r_bc, a_bc, _ = _train(bc, data, model)
    for name, over in (("mopo", dict(penalty_coef=0.5)), ("mobile", dict(penalty_coef=0.5))):
        alg = algos.make_algorithm(name, BOD, 1, net=net, **fast, **over)
        r, a, m = _train(alg, data, model)
        assert all(np.isfinite(np.asarray(v)).all() for v in m.values()), name
        assert r > r_bc + 0.4 and a > a_bc + 0.15, (name, r, r_bc, a, a_bc)
        assert float(m["model_rows"][0]) == 256 * 5  # the ring is full after 20 rollouts of 256 rows


def test_model_based_policy_params_leave_the_ensemble_out_alone(bandit):
    _, model = bandit
    alg = algos.make_algorithm("mopo", BOD, 1, net=NetConfig(hidden_dims=(8,)))
    state = alg.init(jax.random.key(0), CocoaState(None, model))
    assert alg.policy_params(state).cocoa is None
    with pytest.raises(ValueError, match="frozen forward ensemble"):
        jax.eval_shape(
            alg.collect.rollout,
            alg.init(jax.random.key(0)),
            Batch(*(jnp.zeros((4,) + s) for s in ((BOD,), (1,), (), (BOD,), ()))),
            jax.random.key(1),
        )
    assert model_based.terminations() == ("halfcheetah", "hopper", "walker2d", "always", "never")


def test_a_resumed_mopo_run_equals_a_straight_one(tmp_path):
    """Through train(): the forward ensemble is fitted once and restored, the model buffer travels in the
    checkpoint, and every logged loss and score of the resumed run is the straight run's, bitwise; a run
    that reuses the straight run's ensemble (``cocoa_models_from``) trains to the same numbers too."""
    import dataclasses

    from cocoa_jax.cocoa.pipeline import CocoaPipelineConfig

    path = write_tiny_hopper(tmp_path / "hopper_medium-v2.hdf5")
    cfg = TrainConfig(
        algo="mopo",
        task="hopper-medium-v2",
        num_seeds=2,
        epochs=3,
        steps_per_epoch=20,
        batch_size=16,
        eval_every=1,
        last_k=1,
        eval_backend="cpu",
        eval_episodes=2,
        dataset=str(path),
        cocoa_pipeline=CocoaPipelineConfig(
            dynamics_hidden=(8, 8), dynamics_members=3, dynamics_elites=2, dynamics_max_epochs=2
        ),
        algo_overrides=(
            ("net", NetConfig(hidden_dims=(8,))),
            ("rollout_batch_size", 24),
            ("rollout_every", 10),
            ("rollout_length", 2),
        ),
    )
    straight = train(cfg, tmp_path / "straight", progress=False)
    assert train(cfg, tmp_path / "resumed", progress=False, stop_after=2)["epoch"] == 2
    resumed = train(cfg, tmp_path / "resumed", progress=False)
    assert log_rows(tmp_path / "resumed") == log_rows(tmp_path / "straight")
    assert resumed["last_k_score_per_seed"] == straight["last_k_score_per_seed"]
    rows = log_rows(tmp_path / "straight")
    # 2 rollouts per epoch of 24 starts × 2 steps (terminated rows are not stored), into a ring of 240
    assert all(0 < r["metrics"]["model_rows"][0] <= 48 * 2 * e for e, r in enumerate(rows, 1))
    assert all(24 <= r["metrics"]["rollout_rows"][0] <= 48 for r in rows)  # step 1 of every start is kept
    assert (tmp_path / "straight" / "checkpoints" / "cocoa_models").exists()
    reused = train(
        dataclasses.replace(cfg, cocoa_models_from=str(tmp_path / "straight")), tmp_path / "reused", progress=False
    )
    assert (
        log_rows(tmp_path / "reused") == rows and reused["last_k_score_per_seed"] == straight["last_k_score_per_seed"]
    )
    # the model buffer checkpointed as the record of its rollouts: the resumed run runs them again
    replay = dataclasses.replace(cfg, cocoa_models_from=str(tmp_path / "straight"), model_buffer_checkpoint="replay")
    assert train(replay, tmp_path / "replay", progress=False, stop_after=2)["epoch"] == 2
    again = train(replay, tmp_path / "replay", progress=False)
    assert log_rows(tmp_path / "replay") == rows and again["last_k_score_per_seed"] == straight["last_k_score_per_seed"]


# MOBILE+COCOA is slow: its anchors and penalty compile on top of the path MOPO+COCOA checks
@pytest.mark.parametrize("name", ["mopo", pytest.param("mobile", marks=pytest.mark.slow)])
def test_cocoa_variants_roll_out_with_anchors_and_train(bandit, name):
    """+COCOA end to end in the trainer's epoch: the rollout stores the anchors of s and s' with its rows
    (the anchor function's values), MOBILE anchors its sampled next states, and nothing goes NaN."""
    from cocoa_jax.cocoa.anchor_seeker import SeekerConfig

    data, model = bandit
    seeker = SeekerConfig(hidden_dims=(8,)).network(1)
    cocoa_state = CocoaState(jax.jit(seeker.init)(jax.random.key(7), jnp.zeros((1, BOD))), model)
    net = NetConfig(cocoa=True, hidden_dims=(8,), tr_hidden_dims=(8,), embedding_dim=2)
    config = algos.make_config(
        name, cocoa=True, net=net, termination="never", rollout_batch_size=64, rollout_every=10, rollout_length=2
    )
    anchor_fn = algos.default_anchor_fn(config, 1, seeker=seeker)
    alg = algos.make_algorithm(name, BOD, 1, config=config, anchor_fn=anchor_fn)
    agent = jax.jit(alg.init)(jax.random.key(0), cocoa_state)
    rows, valid = jax.jit(alg.collect.rollout)(agent, data, jax.random.key(1))
    assert bool(valid.all())  # "never" terminates: both steps of all 64 starts
    np.testing.assert_allclose(rows.anchors, anchor_fn(cocoa_state, rows.observations, None), rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(
        rows.next_anchors, anchor_fn(cocoa_state, rows.next_observations, None), rtol=1e-5, atol=1e-5
    )
    np.testing.assert_allclose(rows.observations[64:], rows.next_observations[:64])  # step 2 starts where 1 ended
    stacked = jax.tree.map(lambda x: x[None], agent)
    buffer = jax.tree.map(lambda x: x[None], init_buffer(alg, agent, data))
    carry, m = make_epoch_fn(alg, 30, 32, False)(Carry(stacked, buffer), data, None, jax.random.key(5)[None])
    assert all(np.isfinite(np.asarray(v)).all() for v in m.values()), m
    assert all(np.isfinite(np.asarray(x)).all() for x in jax.tree.leaves(carry.agent))
    assert float(m["model_rows"][0]) == 3 * 128
