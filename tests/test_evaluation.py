"""evaluation.evaluate: masking, shapes over [S] and [P, S], keys, errors; one MJX run vs C MuJoCo."""

from __future__ import annotations

import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import struct

from cocoa_jax import envs, evaluation
from cocoa_jax.data.tasks import normalized_score

warnings.filterwarnings("ignore", message=".*out of date.*")


@struct.dataclass
class _S:
    obs: jax.Array
    reward: jax.Array
    done: jax.Array
    metrics: dict


@struct.dataclass
class WalkEnv:
    """A 1-D walk: x += a; reward = a + 1; terminates when x >= goal. Exact known answers."""

    goal: float = struct.field(pytree_node=False, default=5.0)
    name: str = struct.field(pytree_node=False, default="hopper")  # for the normaliser
    max_episode_steps: int = struct.field(pytree_node=False, default=1000)
    observation_size: int = struct.field(pytree_node=False, default=1)
    action_size: int = struct.field(pytree_node=False, default=1)

    def reset(self, key):
        del key
        f = jnp.zeros(())
        return _S(
            obs=jnp.zeros(1),
            reward=f,
            done=jnp.zeros((), bool),
            metrics={"invalid_action": jnp.zeros((), bool), "invalid_state": jnp.zeros((), bool)},
        )

    def step(self, s, a):
        x = s.obs + a
        bad = ~jnp.all(jnp.isfinite(a))
        return _S(
            obs=x,
            reward=a[0] + 1.0,
            done=(x[0] >= self.goal) | bad,
            metrics={"invalid_action": bad, "invalid_state": jnp.zeros((), bool)},
        )


def const_policy(params, obs, key):
    del obs
    a = params["a"]
    return a if key is None else a + 0.0 * jax.random.normal(key, a.shape)


def noisy_policy(params, obs, key):
    del obs
    return params["a"] + (0.0 if key is None else jax.random.uniform(key, (1,)))


def test_masking_lengths_returns_and_shapes():
    env = WalkEnv()
    speeds = jnp.array([1.0, 0.5, 0.0])  # S = 3: ends after 5, 10, never (truncated by max_steps)
    r = evaluation.evaluate(env, const_policy, {"a": speeds[:, None]}, jax.random.key(0), 2, max_steps=40)
    assert r.returns.shape == r.lengths.shape == r.scores.shape == (3, 2)
    np.testing.assert_array_equal(r.lengths, [[5, 5], [10, 10], [40, 40]])
    np.testing.assert_allclose(r.returns, [[10.0, 10.0], [15.0, 15.0], [40.0, 40.0]])
    np.testing.assert_allclose(r.scores, normalized_score("hopper", np.asarray(r.returns)), rtol=1e-6)
    assert not r.invalid.any()
    # [P, S] snapshot stack: same answers, one call, shape [P, S, E]
    stacked = {"a": jnp.stack([speeds, speeds[::-1]])[..., None]}
    r2 = evaluation.evaluate(env, const_policy, stacked, jax.random.key(0), 2, max_steps=40, batch_ndim=2)
    assert r2.returns.shape == (2, 3, 2) and r2.mean_score().shape == (2, 3)
    np.testing.assert_array_equal(r2.lengths[0], r.lengths)
    np.testing.assert_array_equal(r2.lengths[1], r.lengths[::-1])


def test_sampled_actions_use_keys():
    env = WalkEnv(goal=1e9)
    p = {"a": jnp.zeros((2, 1))}
    det = evaluation.evaluate(env, noisy_policy, p, jax.random.key(0), 3, max_steps=7)
    np.testing.assert_allclose(det.returns, 7.0)  # key=None: the mean action (0) every step
    s1 = evaluation.evaluate(env, noisy_policy, p, jax.random.key(0), 3, max_steps=7, deterministic=False)
    s2 = evaluation.evaluate(env, noisy_policy, p, jax.random.key(0), 3, max_steps=7, deterministic=False)
    s3 = evaluation.evaluate(env, noisy_policy, p, jax.random.key(1), 3, max_steps=7, deterministic=False)
    np.testing.assert_array_equal(s1.returns, s2.returns)
    assert len(np.unique(np.asarray(s1.returns))) == 6  # every (seed, episode) has its own keys
    assert not np.allclose(s1.returns, s3.returns)
    assert np.all((s1.returns > 7.0) & (s1.returns < 14.0))


def test_bad_inputs():
    env = WalkEnv()
    with pytest.raises(ValueError, match=r"must return an action of shape \(1,\)"):
        evaluation.evaluate(env, const_policy, {"a": jnp.zeros((2, 3))}, jax.random.key(0), 1, max_steps=3)
    with pytest.raises(ValueError, match="share the leading axes"):
        evaluation.evaluate(env, const_policy, {"a": jnp.zeros((2, 1)), "b": jnp.zeros((3,))}, jax.random.key(0), 1)
    with pytest.raises(ValueError, match="num_episodes"):
        evaluation.evaluate(env, const_policy, {"a": jnp.zeros((2, 1))}, jax.random.key(0), 0)
    nan = {"a": jnp.array([[1.0], [jnp.nan]])}
    with pytest.raises(ValueError, match="1 of 2 episodes produced a non-finite"):
        evaluation.evaluate(env, const_policy, nan, jax.random.key(0), 1, max_steps=3)
    r = evaluation.evaluate(env, const_policy, nan, jax.random.key(0), 1, max_steps=3, check_finite=False)
    np.testing.assert_array_equal(r.invalid[:, 0], [False, True])
    assert np.isnan(r.returns[1, 0]) and r.lengths[1, 0] == 1


def test_mjx_evaluate_matches_c_mujoco():
    """Real MJX halfcheetah, [P=1, S=2] x E=2 episodes of 10 steps (truncated by the env) with an
    MLP policy; each return vs gymnasium's C env replayed from the same reset state."""
    env = envs.make("halfcheetah", max_episode_steps=10)
    s, e = 2, 2
    params = jax.vmap(lambda k: evaluation.init_tanh_gaussian_mlp(k, 17, 6, (32, 32)))(
        jax.random.split(jax.random.key(3), s)
    )
    key = jax.random.key(7)
    stacked = jax.tree.map(lambda x: x[None], params)
    r = evaluation.evaluate(env, evaluation.tanh_gaussian_mlp_apply, stacked, key, e, batch_ndim=2)
    assert r.returns.shape == (1, s, e)
    np.testing.assert_array_equal(r.lengths, 10)
    import gymnasium as gym

    from cocoa_jax.envs.cpu import v4_is_deliberate

    with v4_is_deliberate():
        g = gym.make("HalfCheetah-v4").unwrapped
    keys = evaluation.reset_keys(key, (1, s), e)
    for i in range(s):
        p_i = jax.tree.map(lambda x: x[i], params)  # noqa: B023
        for j in range(e):
            st = env.reset(keys[0, i, j])
            g.reset(seed=0)
            g.set_state(np.asarray(st.data.qpos, np.float64), np.asarray(st.data.qvel, np.float64))
            obs, ret = np.asarray(st.obs), 0.0
            for _ in range(10):
                a = np.asarray(evaluation.tanh_gaussian_mlp_apply(p_i, jnp.asarray(obs, jnp.float32), None))
                obs, rew, *_ = g.step(a.astype(np.float64))
                ret += rew
            np.testing.assert_allclose(float(r.returns[0, i, j]), ret, rtol=1e-4, atol=1e-3)


def _const_policy(params, obs, key):
    return jnp.tanh(params["a"]) + 0.0 * obs[:3]


def test_evaluate_cpu_matches_a_hand_rolled_gymnasium_loop():
    """The CPU path: same returns as stepping gymnasium's env by hand, in-process or in workers."""
    from cocoa_jax.envs.cpu import make_cpu
    from cocoa_jax.evaluation.cpu import evaluate_cpu

    params = {"a": jnp.array([[0.3, -0.2, 0.5], [-0.4, 0.1, 0.0]])}  # 2 seeds
    key = jax.random.key(3)
    inproc = evaluate_cpu("hopper", _const_policy, params, key, 2, max_steps=40, num_workers=0)
    seeds = np.asarray(jax.random.randint(key, (4,), 0, 2**31 - 1))
    expected = []
    for i, seed in enumerate(seeds):
        env = make_cpu("hopper", max_episode_steps=40)
        env.reset(seed=int(seed))
        action, ret = np.tanh(np.asarray(params["a"][i // 2])), 0.0
        for _ in range(40):
            _, r, term, trunc, _ = env.step(action)
            ret += r
            if term or trunc:
                break
        expected.append(ret)
    np.testing.assert_allclose(inproc["returns"].reshape(-1), expected, rtol=1e-6)
    workers = evaluate_cpu("hopper", _const_policy, params, key, 2, max_steps=40, num_workers=2)
    np.testing.assert_array_equal(workers["returns"], inproc["returns"])
    np.testing.assert_array_equal(workers["lengths"], inproc["lengths"])
    # Workers kept up between calls (a run's evaluator): each call resets their envs with its own seeds.
    from cocoa_jax.evaluation.cpu import EnvWorkers

    other_key = jax.random.key(4)
    fresh = evaluate_cpu("hopper", _const_policy, params, other_key, 2, max_steps=40, num_workers=0)
    assert not np.array_equal(fresh["returns"], inproc["returns"])
    with EnvWorkers(2) as pool:
        for k, want in ((key, inproc), (other_key, fresh), (key, inproc)):
            got = evaluate_cpu("hopper", _const_policy, params, k, 2, max_steps=40, workers=pool)
            np.testing.assert_array_equal(got["returns"], want["returns"])
            np.testing.assert_array_equal(got["lengths"], want["lengths"])
        assert pool.size == 2
    assert pool.size == 0  # closed with the block


def test_per_policy_keys_make_each_policy_independent_of_its_batch():
    """Keys of the params' lead shape: a policy's episodes depend only on its own key (the trainer's
    (epoch, seed) keys), in MJX's evaluate and in the CPU evaluator, for resets and sampled actions."""
    from cocoa_jax.evaluation.cpu import evaluate_cpu

    env = WalkEnv(goal=1e9)
    speeds = jnp.arange(6.0).reshape(2, 3, 1) / 10
    keys = jax.vmap(lambda i: jax.random.fold_in(jax.random.key(7), i))(jnp.arange(6)).reshape(2, 3)
    both = evaluation.evaluate(
        env, noisy_policy, {"a": speeds}, keys, 4, max_steps=6, batch_ndim=2, deterministic=False
    )
    alone = evaluation.evaluate(
        env, noisy_policy, {"a": speeds[1, 2][None]}, keys[1, 2][None], 4, max_steps=6, deterministic=False
    )
    np.testing.assert_array_equal(both.returns[1, 2], alone.returns[0])
    assert len(np.unique(np.asarray(both.returns))) == 24  # still a fresh key per (policy, episode)
    raw = jax.random.key_data(keys)  # raw uint32 keys work the same way
    np.testing.assert_array_equal(
        evaluation.evaluate(
            env, noisy_policy, {"a": speeds}, raw, 4, max_steps=6, batch_ndim=2, deterministic=False
        ).returns,
        both.returns,
    )
    r_all, r_one = evaluation.reset_keys(keys, (2, 3), 4), evaluation.reset_keys(keys[1, 2][None], (1,), 4)
    np.testing.assert_array_equal(jax.random.key_data(r_all[1, 2]), jax.random.key_data(r_one[0]))
    with pytest.raises(ValueError, match=r"one per policy with shape \(2, 3\), got keys of shape \(3,\)"):
        evaluation.evaluate(env, noisy_policy, {"a": speeds}, keys[0], 1, max_steps=2, batch_ndim=2)

    # CPU evaluator: the reset seeds (initial-state noise) and action keys follow the policy's key
    params = {"a": jnp.array([[[0.3, -0.2, 0.5], [-0.4, 0.1, 0.0]], [[0.1, 0.1, 0.1], [0.0, 0.2, -0.3]]])}
    ck = keys[:, :2]
    c_both = evaluate_cpu("hopper", _const_policy, params, ck, 2, max_steps=25, batch_ndim=2, num_workers=0)
    c_one = evaluate_cpu(
        "hopper",
        _const_policy,
        jax.tree.map(lambda x: x[1, 0][None], params),
        ck[1, 0][None],
        2,
        max_steps=25,
        num_workers=0,
    )
    np.testing.assert_array_equal(c_both["returns"][1, 0], c_one["returns"][0])
    assert len(np.unique(c_both["returns"])) == 8


def test_the_background_evaluator_refuses_a_bf16_policy_on_the_host_without_the_cpu_fix(monkeypatch):
    """The C-MuJoCo evaluator runs the policy on the host's CPU even where training runs on a GPU: a bf16
    policy there needs XLA:CPU's fix (without it, NaN actions), whatever JAX's default backend."""
    from cocoa_jax import networks as N
    from cocoa_jax.data import parse_task
    from cocoa_jax.train import TrainConfig
    from cocoa_jax.train.curve import Evaluator

    cfg = TrainConfig(algo="bc", task="hopper-medium-v2", compute_dtype="bfloat16", eval_backend="cpu", async_eval=True)
    monkeypatch.setenv("XLA_FLAGS", "")  # read when the check runs
    with pytest.raises(ValueError, match=r"host CPU.*xla_cpu_experimental_ynn_fusion_type"):
        Evaluator(cfg, parse_task(cfg.task), None)
    monkeypatch.setenv("XLA_FLAGS", N.CPU_BF16_XLA_FLAG)
    Evaluator(cfg, parse_task(cfg.task), None).close()
