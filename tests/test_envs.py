"""MJX locomotion envs vs gymnasium's C MuJoCo envs (float32), termination fns, resets, bad input.

One compiled function per env (``step(reset_to(qpos, qvel, warmstart, steps), action)``, vmapped
over lanes, the env passed as an argument), shared by v4 and v5 and by every test of that env.
"""

from __future__ import annotations

import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cocoa_jax import envs
from cocoa_jax.envs import termination

warnings.filterwarnings("ignore", message=".*out of date.*")

T = 100  # steps per trajectory (float32 stays within tolerance over this horizon, device README)
LANES = 8  # C trajectories per (env, version); first half teacher-forced, second half free-running
# Each env's first case compiles its MJX stepper (20-40 s on a CI core): hopper's run in the fast suite,
# walker2d's and halfcheetah's in the slow one (make test-all).
_SLOW_ENVS = ("walker2d", "halfcheetah")
CASES = [
    pytest.param(n, v, marks=[pytest.mark.slow] if n in _SLOW_ENVS else [])
    for n in envs.ENV_NAMES
    for v in envs.VERSIONS
]
ENV_CASES = [pytest.param(n, marks=[pytest.mark.slow] if n in _SLOW_ENVS else []) for n in envs.ENV_NAMES]
# A start angle near the health limit, so some episodes terminate inside T steps.
TILT = {"hopper": 0.17, "walker2d": 0.9, "halfcheetah": 0.0}
FREE_H = {"hopper": T, "walker2d": 50, "halfcheetah": 10}  # free-running parity horizon


def _stepper_impl(env, qpos, qvel, warm, steps, action):
    return env.step(env.reset_to(qpos, qvel, warm, steps), action)


# XLA's full optimisation, whatever the suite's XLA_FLAGS say (conftest.py): the stepper runs 2 x T steps per
# env (v4 and v5), where level 0 saves ~8 s of compile but costs ~20 s of steps (walker2d: 24 s + 0.12 s a
# step at level 0, 33 s + 0.024 s a step at level 3, on the 2-core CPU).
_FULL_OPT = {"xla_backend_optimization_level": 3}
_stepper_jit = jax.jit(jax.vmap(_stepper_impl, in_axes=(None, 0, 0, 0, 0, 0)), compiler_options=_FULL_OPT)


def _stepper(env, *args):
    # v4 and v5 differ only in sys and params; graft them onto the v4 env so that both versions
    # share one compiled program (`version` is static metadata of the pytree).
    base = envs.make(env.name) if env.version != "v4" else env
    return _stepper_jit(base.replace(sys=env.sys, params=env.params), *args)


def gym_env(name, version):
    import gymnasium as gym

    from cocoa_jax.envs.cpu import v4_is_deliberate

    with v4_is_deliberate():  # the parity reference is v4 where the env under test is
        return gym.make(f"{envs.GYM_IDS[name]}-{version}").unwrapped


def run_case(name, version, seed=0):
    """Roll out LANES C envs with random actions; half of the MJX lanes are reset to the C state
    before every step (one-step parity, any state), half run free (trajectory parity)."""
    env = envs.make(name, version)
    rng = np.random.default_rng(seed)
    half = LANES // 2
    cenvs = [gym_env(name, version) for _ in range(LANES)]
    for i, g in enumerate(cenvs):
        g.reset(seed=seed + i)
        if i in (half - 1, LANES - 1) and TILT[name]:  # tilted start: falls early
            q = g.data.qpos.copy()
            q[2] = TILT[name]
            g.set_state(q, g.data.qvel.copy())

    def c_state():
        return (
            np.stack([g.data.qpos.copy() for g in cenvs]),
            np.stack([g.data.qvel.copy() for g in cenvs]),
            np.stack([g.data.qacc_warmstart.copy() for g in cenvs]),
        )

    q, v, w = c_state()
    steps = np.zeros(LANES, np.int32)
    rec = {k: [] for k in ("c_obs", "c_rew", "c_term", "c_qpos", "m_obs", "m_rew", "m_term", "m_qpos", "m_survive")}
    for _ in range(T):
        a = rng.uniform(-1.0, 1.0, (LANES, env.action_size))
        s = _stepper(env, q, v, w, steps, a)
        outs = [g.step(a[i]) for i, g in enumerate(cenvs)]
        cq, cv, cw = c_state()
        rec["c_obs"].append(np.stack([o[0] for o in outs]))
        rec["c_rew"].append(np.array([o[1] for o in outs]))
        rec["c_term"].append(np.array([o[2] for o in outs]))
        rec["c_qpos"].append(cq)
        rec["m_obs"].append(np.asarray(s.obs))
        rec["m_rew"].append(np.asarray(s.reward))
        rec["m_term"].append(np.asarray(s.terminated))
        rec["m_qpos"].append(np.asarray(s.data.qpos))
        rec["m_survive"].append(np.asarray(s.metrics["reward_survive"]))
        mq, mv, mw = (np.asarray(x) for x in (s.data.qpos, s.data.qvel, s.data.qacc_warmstart))
        # teacher-forced lanes restart from C's state; free lanes continue from MJX's own
        q = np.concatenate([cq[:half], mq[half:]])
        v = np.concatenate([cv[:half], mv[half:]])
        w = np.concatenate([cw[:half], mw[half:]])
        steps = steps + 1
    return env, {k: np.stack(x, axis=1) for k, x in rec.items()}  # [LANES, T, ...]


@pytest.fixture(scope="module")
def cases():
    cache = {}

    def get(name, version):
        if (name, version) not in cache:
            cache[(name, version)] = run_case(name, version)
        return cache[(name, version)]

    return get


@pytest.mark.parametrize("name,version", CASES)
def test_parity_with_gymnasium_float32(cases, name, version):
    env, r = cases(name, version)
    half = LANES // 2
    # one-step parity from C's exact state, over every state the C trajectories visit
    dq1 = np.abs(r["m_qpos"][:half] - r["c_qpos"][:half]).max()
    dobs1 = np.abs(r["m_obs"][:half] - r["c_obs"][:half]).max()
    drew1 = np.abs(r["m_rew"][:half] - r["c_rew"][:half]).max()
    # free-running trajectories: float32 rounding grows chaotically through contact events
    # (halfcheetah under random actions: ~x10 per 5 steps), so compare over FREE_H[name] steps.
    h = FREE_H[name]
    dq_t = np.abs(r["m_qpos"][half:] - r["c_qpos"][half:]).max(axis=(0, 2))  # [T]
    drew = np.abs(r["m_rew"][half:, :h] - r["c_rew"][half:, :h]).max()
    print(
        f"{name}-{version}: one-step dqpos {dq1:.2e} dobs {dobs1:.2e} drew {drew1:.2e}; free-running dqpos "
        + " ".join(f"@{k}={dq_t[:k].max():.1e}" for k in (10, 30, 50, 100))
        + f"; drew@{h}={drew:.1e}"
    )
    assert dq1 < 1e-5 and dobs1 < 1e-3 and drew1 < 1e-3
    assert dq_t[:h].max() < 1e-3 and drew < 1e-2
    assert np.array_equal(r["m_term"][:half], r["c_term"][:half])
    # terminations also agree on the free lanes up to the first one (state still close)
    for lane in range(half, LANES):
        first = np.flatnonzero(r["c_term"][lane])
        upto = first[0] + 1 if first.size else T
        assert np.array_equal(r["m_term"][lane, :upto], r["c_term"][lane, :upto])


@pytest.mark.parametrize("name,version", CASES)
def test_healthy_bonus_on_terminal_step(cases, name, version):
    env, r = cases(name, version)
    if name == "halfcheetah":
        assert not r["c_term"].any() and not r["m_term"].any()
        np.testing.assert_array_equal(r["m_survive"], 0.0)
        return
    term = r["c_term"][: LANES // 2]
    assert term.any(), "no termination happened: the test would not exercise the terminal step"
    survive = r["m_survive"][: LANES // 2]
    np.testing.assert_array_equal(survive[~term], 1.0)
    np.testing.assert_array_equal(survive[term], 1.0 if version == "v4" else 0.0)
    # and the C env agrees on the reward of those terminal steps
    np.testing.assert_allclose(r["m_rew"][: LANES // 2][term], r["c_rew"][: LANES // 2][term], atol=1e-3)


@pytest.mark.parametrize("name", ENV_CASES)
def test_termination_fn_agrees_with_env(cases, name):
    fn = envs.termination_fn(name)
    for version in envs.VERSIONS:
        _, r = cases(name, version)
        done = np.asarray(fn(jnp.asarray(r["m_obs"])))  # batched over [LANES, T]
        np.testing.assert_array_equal(done, r["m_term"])
        np.testing.assert_array_equal(np.asarray(fn(jnp.asarray(r["c_obs"]))), r["c_term"])
        if name != "halfcheetah":
            assert r["m_term"].any() and not r["m_term"].all()


@pytest.mark.parametrize("name", envs.ENV_NAMES)
def test_termination_fn_vs_gymnasium_is_healthy(name):
    """Random (also wild) states: gymnasium's is_healthy vs ours on state and on observation."""
    g = gym_env(name, "v4")
    rng = np.random.default_rng(1)
    n = 400
    qpos = g.init_qpos + rng.normal(size=(n, g.model.nq)) * np.array([1.0, 0.5, 0.5] + [1.0] * (g.model.nq - 3))
    qvel = rng.normal(size=(n, g.model.nv)) * rng.choice([1.0, 20.0, 150.0], size=(n, 1))
    qpos[::17, 1] = np.nan  # non-finite states are unhealthy
    ref = []
    for q, v in zip(qpos, qvel):
        g.set_state(q, v)
        ref.append(bool(getattr(g, "is_healthy", True)))
    ref = np.array(ref)
    ours = np.asarray(termination.is_healthy_from_state(name, jnp.asarray(qpos), jnp.asarray(qvel)))
    np.testing.assert_array_equal(ours, ref)
    obs = np.concatenate([qpos[:, 1:], qvel if name == "halfcheetah" else np.clip(qvel, -10, 10)], axis=1)
    from_obs = ~np.asarray(envs.termination_fn(name)(jnp.asarray(obs)))
    if name == "hopper":
        big_v = np.abs(qvel).max(axis=1) >= 100.0  # the documented clipped-obs difference
        assert big_v.any()
        np.testing.assert_array_equal(from_obs[~big_v], ref[~big_v])
        assert np.all(from_obs[big_v] >= ref[big_v])  # the obs fn can only be more lenient
    else:
        np.testing.assert_array_equal(from_obs, ref)
    if name != "halfcheetah":
        assert ref.any() and not ref.all()


def test_offlinerlkit_compat_termination():
    obs = np.zeros((3, 11))
    obs[:, 0] = 1.0
    obs[1, 5] = -150.0  # OfflineRL-Kit's hopper fn has no lower bound (misplaced np.abs)
    obs[2, 5] = 150.0
    np.testing.assert_array_equal(envs.termination_fn("hopper")(obs), [False, True, True])
    np.testing.assert_array_equal(envs.termination_fn("hopper", offlinerlkit_compat=True)(obs), [False, True, True])
    obs17 = np.zeros((2, 17))
    obs17[:, 0] = 1.2
    obs17[1, 9] = 150.0
    np.testing.assert_array_equal(envs.termination_fn("walker2d")(obs17), [False, False])
    np.testing.assert_array_equal(envs.termination_fn("walker2d", offlinerlkit_compat=True)(obs17), [False, True])
    np.testing.assert_array_equal(envs.termination_fn("halfcheetah", offlinerlkit_compat=True)(obs17), [False, True])


# The time limit and the NaN guard are the stepper's, the same for every env: hopper in the suite, the others
# (an MJX compile each, the heaviest of the suite's tests on a 2-core machine) with -m slow.
@pytest.mark.parametrize(
    "name", [n if n == "hopper" else pytest.param(n, marks=pytest.mark.slow) for n in envs.ENV_NAMES]
)
def test_truncation_at_1000_and_nan_action(name):
    env = envs.make(name)
    lanes = LANES
    q = np.tile(np.asarray(env.init_qpos), (lanes, 1))
    v = np.zeros((lanes, env.sys.nv))
    steps = np.array([998, 999, 0, 500, 999, 0, 0, 0], np.int32)
    a = np.zeros((lanes, env.action_size))
    a[2, 0] = np.nan  # an invalid action inside jit: done + flag, reward NaN
    s = _stepper(env, q, v, np.zeros_like(v), steps, a)
    np.testing.assert_array_equal(np.asarray(s.steps), steps + 1)
    np.testing.assert_array_equal(np.asarray(s.truncated), steps + 1 >= 1000)
    np.testing.assert_array_equal(np.asarray(s.metrics["invalid_action"]), [0, 0, 1, 0, 0, 0, 0, 0])
    np.testing.assert_array_equal(np.asarray(s.done), [0, 1, 1, 0, 1, 0, 0, 0])
    assert np.isnan(np.asarray(s.reward)[2]) and np.all(np.isfinite(np.asarray(s.reward)[[0, 1, 3]]))
    assert np.all(np.isfinite(np.asarray(s.data.qpos)))  # physics ran with a zero action


@pytest.mark.parametrize("name", envs.ENV_NAMES)
def test_reset_noise_distribution(name):
    env = envs.make(name)
    s = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.key(0), 4000))
    dq = np.asarray(s.data.qpos) - np.asarray(env.init_qpos)
    qv = np.asarray(s.data.qvel)
    scale = 0.1 if name == "halfcheetah" else 5e-3
    assert np.abs(dq).max() <= scale and np.abs(dq).max() > 0.99 * scale  # U(-s, s) on qpos
    np.testing.assert_allclose(dq.mean(0), 0.0, atol=0.05 * scale)
    np.testing.assert_allclose(dq.std(0), scale / np.sqrt(3), rtol=0.06)
    if name == "halfcheetah":  # 0.1 * N(0, 1) on qvel
        np.testing.assert_allclose(qv.std(0), scale, rtol=0.06)
        assert np.abs(qv).max() > 3 * scale
    else:  # U(-s, s) on qvel
        assert np.abs(qv).max() <= scale
        np.testing.assert_allclose(qv.std(0), scale / np.sqrt(3), rtol=0.06)
    np.testing.assert_allclose(np.asarray(s.obs), np.concatenate([np.asarray(s.data.qpos)[:, 1:], qv], 1), atol=0)
    assert not np.asarray(s.done).any() and np.all(np.asarray(s.steps) == 0)
    # distinct keys, distinct starts; same key, same start
    assert len(np.unique(dq, axis=0)) == len(dq)
    s2 = jax.jit(env.reset)(jax.random.split(jax.random.key(0), 4000)[7])
    np.testing.assert_array_equal(np.asarray(s2.data.qpos), np.asarray(s.data.qpos)[7])


def test_versions_and_models():
    assert envs.make("hopper-medium-replay-v2").version == "v4"
    assert envs.make("walker2d-expert-v5").version == "v5"
    w4, w5 = envs.make("walker2d"), envs.make("walker2d", "v5")
    # walker2d_v5.xml: both feet friction 1.9; walker2d.xml: right foot 0.9 (Farama-Foundation/Gymnasium #477)
    foot, foot_left = 4, 7  # geom ids of foot_geom, foot_left_geom
    f4, f5 = np.asarray(w4.sys.geom_friction)[:, 0], np.asarray(w5.sys.geom_friction)[:, 0]
    np.testing.assert_allclose([f4[foot], f4[foot_left], f5[foot], f5[foot_left]], [0.9, 1.9, 1.9, 1.9], rtol=1e-6)
    h = envs.make("hopper")
    assert h.sys.opt.iterations == 100 and h.sys.opt.ls_iterations == 50 and h.dt == pytest.approx(0.008)
    hr = envs.make("hopper", solver_iterations=4, ls_iterations=8)
    assert hr.sys.opt.iterations == 4 and hr.sys.opt.ls_iterations == 8
    assert envs.make("halfcheetah").dt == pytest.approx(0.05)
    assert (envs.make("halfcheetah").obs_dim, h.obs_dim, w4.obs_dim) == (17, 11, 17)


def test_bad_input_errors():
    with pytest.raises(ValueError, match="unknown env 'ant'"):
        envs.make("ant")
    with pytest.raises(ValueError, match="unknown version 'v3'"):
        envs.make("hopper", "v3")
    with pytest.raises(ValueError, match="unknown task name"):
        envs.make("hopper-foo-v2")
    with pytest.raises(TypeError, match="unknown option"):
        envs.make("hopper", iterations=4)
    with pytest.raises(ValueError, match="solver_iterations"):
        envs.make("hopper", solver_iterations=0)
    with pytest.raises(ValueError, match="unknown env"):
        envs.termination_fn("ant")
    env = envs.make("hopper")
    state = env.reset_to(env.init_qpos, jnp.zeros(6))
    with pytest.raises(ValueError, match=r"hopper: action must have shape \(3,\)"):
        env.step(state, jnp.zeros(6))
    with pytest.raises(ValueError, match=r"action must have shape \(3,\)"):
        jax.eval_shape(env.step, state, jnp.zeros((2, 3)))  # caught at trace time under jit too
    with pytest.raises(ValueError, match="non-finite"):
        env.step(state, jnp.array([0.0, jnp.nan, 0.0]))


def test_cpu_path_checks_actions():
    e = envs.make_cpu("hopper")
    e.reset(seed=0)
    with pytest.raises(ValueError, match=r"shape \(3,\)"):
        e.step(np.zeros(4))
    with pytest.raises(ValueError, match="non-finite"):
        e.step(np.array([0.0, np.inf, 0.0]))
    _, _, _, trunc, _ = e.step(np.array([2.0, -2.0, 0.5]))  # clipped to [-1, 1] (D4RL)
    assert e.unwrapped.data.ctrl.tolist() == [1.0, -1.0, 0.5]


def test_cpu_env_is_the_bare_gymnasium_env():
    # the dataset collection's env: no time limit, no checks, no clipping (it applies D4RL's rules itself)
    e = envs.make_cpu_env("hopper")
    assert e is e.unwrapped and e.spec.id == "Hopper-v4"
    e.reset(seed=0)
    e.step(np.array([2.0, -2.0, 0.5]))
    assert e.data.ctrl.tolist() == [2.0, -2.0, 0.5]
    e.close()
    assert envs.make_cpu_env("walker2d", "v5").spec.id == "Walker2d-v5"
    with pytest.raises(ValueError, match="unknown env 'ant'"):
        envs.make_cpu_env("ant")
