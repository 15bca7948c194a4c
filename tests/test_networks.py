"""Plain and bilinear (COCOA) networks: block maths, interface, sizes and initialisation."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cocoa_jax import networks as N

KEY = jax.random.PRNGKey(0)


def jinit(module, *args, **kw):
    # jitted: eager init dispatches every op (and nn.vmap's) one at a time, several times slower on CPU
    return jax.jit(module.init)(KEY, *args, **kw)


def japply(module, params, *args, **kw):
    return jax.jit(module.apply)(params, *args, **kw)


def _np_mlp(p, x, hidden, out, ln, eps=N.LN_EPS):
    """Hand-written reference MLP: Linear→ReLU[→LN] per hidden, Linear[→LN] at the output."""
    names = sorted([k for k in p if k.startswith("Linear_")], key=lambda s: int(s.split("_")[1]))
    lns = sorted([k for k in p if k.startswith("LayerNorm_")], key=lambda s: int(s.split("_")[1]))

    def ln_f(x, q):
        m = x.mean(-1, keepdims=True)
        v = ((x - m) ** 2).mean(-1, keepdims=True)
        return (x - m) / np.sqrt(v + eps) * np.asarray(q["scale"]) + np.asarray(q["bias"])

    li = 0
    for i, _ in enumerate(hidden):
        q = p[names[i]]
        x = np.maximum(x @ np.asarray(q["kernel"]) + np.asarray(q["bias"]), 0.0)
        if ln:
            x = ln_f(x, p[lns[li]])
            li += 1
    q = p[names[len(hidden)]]
    x = x @ np.asarray(q["kernel"]) + np.asarray(q["bias"])
    if ln:
        x = ln_f(x, p[lns[li]])
    return x


def _members(fg):
    """f's and g's parameter trees from the block's stacked ``fg`` tree (member axis 0)."""
    return jax.tree.map(lambda x: x[0], fg), jax.tree.map(lambda x: x[1], fg)


def test_bilinear_block_equals_hand_written_einsum():
    T, d, hidden = 5, 3, (7, 5)
    blk = N.BilinearBlock(hidden, d, layernorm=True)
    u = jax.random.normal(jax.random.PRNGKey(1), (4, 6))
    v = jax.random.normal(jax.random.PRNGKey(2), (4, 6))
    params = jinit(blk, u, v)
    # non-trivial LN affine so its placement matters
    params = jax.tree.map(lambda x: x + 0.1 * jax.random.normal(jax.random.PRNGKey(3), x.shape), params)
    z = np.asarray(japply(blk, params, u, v))
    p_f, p_g = _members(params["params"]["fg"])
    f = _np_mlp(p_f, np.asarray(u), hidden, T * d, True).reshape(4, T, d)  # index t·d + k
    g = _np_mlp(p_g, np.asarray(v), hidden, T * d, True).reshape(4, T, d)
    ref = np.einsum("btd,btd->bt", f, g)
    assert z.shape == (4, T)
    np.testing.assert_allclose(z, ref, rtol=1e-5, atol=1e-5)
    # f and g are separate networks
    assert not np.allclose(np.asarray(p_f["Linear_0"]["kernel"]), np.asarray(p_g["Linear_0"]["kernel"]))


class _TwoMLPBlock(N.nn.Module):
    """The block as two separately run MLPs (the straightforward form the stacked block replaces)."""

    hidden: tuple
    d: int

    @N.nn.compact
    def __call__(self, u, v):
        t = self.hidden[-1]
        f = N.MLP(self.hidden, t * self.d, True, name="f")(u).reshape(*u.shape[:-1], t, self.d)
        g = N.MLP(self.hidden, t * self.d, True, name="g")(v).reshape(*v.shape[:-1], t, self.d)
        return (f * g).sum(-1)


def test_stacked_bilinear_block_equals_two_mlps_with_independent_torch_init():
    # f and g are one MLP vmapped over a member axis of 2; each member must be a full MLP of its own
    # (torch-style init drawn independently, fan_in from the input width) and the block must compute
    # exactly what two separate MLPs with those parameters compute, also with two batch axes.
    hidden, d = (7, 5), 3
    u = jax.random.normal(jax.random.PRNGKey(1), (2, 4, 6))
    v = jax.random.normal(jax.random.PRNGKey(2), (2, 4, 6))
    stacked = N.BilinearBlock(hidden, d)
    params = jinit(stacked, u, v)
    p_f, p_g = _members(params["params"]["fg"])
    two = _TwoMLPBlock(hidden, d)
    assert jax.tree.structure(jinit(two, u, v)["params"]["f"]) == jax.tree.structure(p_f)
    np.testing.assert_allclose(
        np.asarray(japply(stacked, params, u, v)),
        np.asarray(japply(two, {"params": {"f": p_f, "g": p_g}}, u, v)),
        rtol=1e-6,
        atol=1e-6,
    )
    for i, fan_in in enumerate((6, 7, 5)):
        k_f, k_g = (np.asarray(p[f"Linear_{i}"]["kernel"]) for p in (p_f, p_g))
        assert np.abs(k_f).max() <= 1 / math.sqrt(fan_in) + 1e-7 and np.abs(k_g).max() <= 1 / math.sqrt(fan_in) + 1e-7
        assert not np.allclose(k_f, k_g)
    with pytest.raises(ValueError, match="one shape"):
        jinit(stacked, u, v[..., :5])


def test_cocoa_critic_feeds_action_to_both_branches_and_delta_to_f():
    cfg = N.NetConfig(cocoa=True, hidden_dims=(8,), tr_hidden_dims=(6, 5), embedding_dim=2)
    crit = N.make_critic(cfg)
    obs = jax.random.normal(jax.random.PRNGKey(1), (3, 4))
    act = jax.random.normal(jax.random.PRNGKey(2), (3, 2))
    anc = jax.random.normal(jax.random.PRNGKey(3), (3, 4))
    params = jinit(crit, obs, act, anc)
    bil = params["params"]["trunk"]["bilinear"]
    assert bil["fg"]["Linear_0"]["kernel"].shape == (2, 4 + 2, 6)  # [f | g, in, out]
    assert bil["fg"]["Linear_2"]["kernel"].shape == (2, 5, 5 * 2)
    q = japply(crit, params, obs, act, anc)
    assert q.shape == (3,)
    # reproduce by hand: bilinear(concat(obs-anc, a), concat(anc, a)) -> MLP -> head
    blk = N.BilinearBlock((6, 5), 2)
    z = japply(blk, {"params": bil}, jnp.concatenate([obs - anc, act], -1), jnp.concatenate([anc, act], -1))
    h = N.MLP((8,)).apply({"params": params["params"]["trunk"]["mlp"]}, z)
    head = params["params"]["out"]
    np.testing.assert_allclose(q, (h @ head["kernel"] + head["bias"])[:, 0], rtol=1e-5, atol=1e-6)
    # the action matters
    assert not np.allclose(q, japply(crit, params, obs, act + 1.0, anc))


def test_plain_ignores_anchor_and_cocoa_requires_it():
    plain = N.make_actor(N.NetConfig(hidden_dims=(8, 8)), act_dim=2)
    obs = jnp.ones((3, 4))
    p = jinit(plain, obs)
    a1 = japply(plain, p, obs).mu
    a2 = japply(plain, p, obs, anchor=jnp.zeros((3, 4)) + 5.0).mu
    np.testing.assert_array_equal(a1, a2)

    cocoa = N.make_actor(N.NetConfig(cocoa=True, hidden_dims=(8,), tr_hidden_dims=(4,), embedding_dim=2), 2)
    with pytest.raises(ValueError, match="anchor"):
        jinit(cocoa, obs)
    pc = jinit(cocoa, obs, anchor=obs)
    # anchor changes the output (both delta and anchor branches)
    assert not np.allclose(japply(cocoa, pc, obs, anchor=obs).mu, japply(cocoa, pc, obs, anchor=obs * 0.5).mu)


def test_network_defaults_match_reference_tables():
    c = N.network_defaults("cql", cocoa=True)
    assert (c.tr_hidden_dims, c.embedding_dim, c.hidden_dims, c.init) == ((256, 256, 256), 32, (256, 256, 256), "torch")
    for algo in ("mopo", "mobile", "iql"):
        c = N.network_defaults(algo, cocoa=True)
        assert (c.tr_hidden_dims, c.embedding_dim, c.hidden_dims) == ((64, 64), 4, (100, 100))
        assert c.tr_layernorm and not c.layernorm
    assert N.network_defaults("iql", True).init == "orthogonal"
    assert N.network_defaults("cql", False).hidden_dims == (256, 256, 256)
    assert N.network_defaults("iql", False).hidden_dims == (256, 256)
    assert N.network_defaults("bc", False).hidden_dims == (256, 256)
    with pytest.raises(ValueError, match="unknown algo 'td3'"):
        N.network_defaults("td3", False)
    with pytest.raises(ValueError, match="no reference COCOA"):
        N.network_defaults("bc", True)
    with pytest.raises(ValueError, match="init"):
        N.NetConfig(init="xavier")
    with pytest.raises(ValueError, match="actor kind"):
        N.make_actor(N.NetConfig(), 2, kind="beta")


def test_cql_cocoa_critic_sizes():
    # f: (n+m) → 256 → 256 → 256 → 8192 (LN after every layer), then 256 → 256 → 256 → 256 → 1
    cfg = N.network_defaults("cql", True)
    crit = N.make_critic(cfg)
    obs, act = jnp.zeros((1, 11)), jnp.zeros((1, 3))
    p = jax.eval_shape(crit.init, KEY, obs, act, obs)["params"]
    fg = p["trunk"]["bilinear"]["fg"]  # f and g stacked on axis 0
    assert fg["Linear_0"]["kernel"].shape == (2, 14, 256)
    assert fg["Linear_3"]["kernel"].shape == (2, 256, 8192)
    assert fg["LayerNorm_3"]["scale"].shape == (2, 8192)
    assert p["trunk"]["mlp"]["Linear_0"]["kernel"].shape == (256, 256)
    assert len(p["trunk"]["mlp"]) == 3 and p["out"]["kernel"].shape == (256, 1)


def test_torch_init_bounds():
    lin = N.Linear(300, "torch")
    p = jinit(lin, jnp.zeros((1, 50)))["params"]
    bound = 1 / math.sqrt(50)
    for name in ("kernel", "bias"):
        x = np.asarray(p[name])
        assert np.abs(x).max() <= bound + 1e-7
        assert np.abs(x).max() > 0.9 * bound  # uniform fills the range, bias not zero
        assert abs(x.std() - bound / math.sqrt(3)) < 0.15 * bound


def test_iql_orthogonal_init():
    cfg = N.network_defaults("iql", cocoa=False)
    actor = N.make_actor(cfg, act_dim=3, kind="gaussian")
    p = jinit(actor, jnp.zeros((1, 11)))["params"]
    w = np.asarray(p["trunk"]["mlp"]["Linear_1"]["kernel"])  # 256 x 256
    np.testing.assert_allclose(w.T @ w, 2.0 * np.eye(256), atol=1e-4)
    head = np.asarray(p["mu"]["kernel"])  # 256 x 3: orthonormal columns · √2
    np.testing.assert_allclose(head.T @ head, 2.0 * np.eye(3), atol=1e-4)
    assert np.all(np.asarray(p["mu"]["bias"]) == 0)
    np.testing.assert_array_equal(p["log_std"], np.zeros(3))
    # the critics (each member on its own) and V: every layer orthogonal · √2, zero biases, members distinct
    qp = jinit(N.make_critic(cfg, 2), jnp.zeros((1, 11)), jnp.zeros((1, 3)))["params"]["critics"]
    vp = jinit(N.make_value(cfg), jnp.zeros((1, 11)))["params"]
    layers = [(qp["trunk"]["mlp"][f"Linear_{j}"], i) for j in range(2) for i in range(2)]
    layers += [(qp["out"], i) for i in range(2)]
    layers += [(vp["trunk"]["mlp"][f"Linear_{j}"], None) for j in range(2)] + [(vp["out"], None)]
    for layer, i in layers:
        w, b = (np.asarray(layer[k] if i is None else layer[k][i]) for k in ("kernel", "bias"))
        gram = w.T @ w if w.shape[0] >= w.shape[1] else w @ w.T  # the shorter side is orthonormal
        np.testing.assert_allclose(gram, 2.0 * np.eye(gram.shape[0]), atol=1e-4)
        assert np.all(b == 0)
    k0 = np.asarray(qp["trunk"]["mlp"]["Linear_0"]["kernel"])
    assert not np.allclose(k0[0], k0[1])


def test_tanh_gaussian_log_prob_and_clamp():
    dist = N.TanhGaussian(mu=jnp.array([[0.3, -1.0]]), log_std=jnp.array([[-0.5, 0.2]]))
    a, logp = dist.sample_and_log_prob(jax.random.PRNGKey(4))
    eps = jax.random.normal(jax.random.PRNGKey(4), (1, 2))
    u = np.asarray(dist.mu + jnp.exp(dist.log_std) * eps)
    ref = (-0.5 * eps**2 - dist.log_std - 0.5 * np.log(2 * np.pi)).sum() - np.log(1 - np.tanh(u) ** 2 + 1e-6).sum()
    np.testing.assert_allclose(a, np.tanh(u), rtol=1e-6)
    np.testing.assert_allclose(logp, [ref], rtol=1e-5)
    np.testing.assert_allclose(dist.log_prob(a), logp, rtol=1e-3)  # arctanh fallback
    np.testing.assert_allclose(dist.mode(), np.tanh(dist.mu), rtol=1e-6)
    # clamp of log_std in the actor
    actor = N.make_actor(N.NetConfig(hidden_dims=(4,)), act_dim=2)
    p = jinit(actor, jnp.zeros((1, 3)))
    p = jax.tree.map(lambda x: x * 100.0, p)
    ls = japply(actor, p, jax.random.normal(KEY, (64, 3))).log_std
    assert float(ls.min()) >= -5.0 and float(ls.max()) <= 2.0
    assert float(ls.min()) == -5.0 or float(ls.max()) == 2.0


def test_gaussian_actor_and_value_and_ensemble():
    cfg = N.NetConfig(cocoa=True, hidden_dims=(8,), tr_hidden_dims=(4,), embedding_dim=2, init="orthogonal")
    obs, anc, act = jnp.ones((5, 3)), jnp.zeros((5, 3)), jnp.ones((5, 2)) * 0.5
    actor = N.make_actor(cfg, 2, kind="gaussian")
    p = jinit(actor, obs, anchor=anc)
    dist = japply(actor, p, obs, anchor=anc)
    assert dist.mean.shape == (5, 2) and np.all(np.abs(dist.mean) <= 1)
    lp = dist.log_prob(act)
    np.testing.assert_allclose(lp, (-0.5 * (act - dist.mean) ** 2 - 0.5 * np.log(2 * np.pi)).sum(-1), rtol=1e-5)
    v = N.make_value(cfg)
    assert japply(v, jinit(v, obs, anchor=anc), obs, anchor=anc).shape == (5,)
    ens = N.make_critic(cfg, num_critics=2)
    pe = jinit(ens, obs, act, anc)
    q = japply(ens, pe, obs, act, anc)
    assert q.shape == (2, 5)
    assert not np.allclose(q[0], q[1])  # members initialised independently
    # CQL-style repeated actions broadcast over the state batch
    assert jax.eval_shape(ens.apply, pe, obs, jnp.ones((10, 5, 2)), anc).shape == (2, 10, 5)
    det = N.make_actor(N.NetConfig(hidden_dims=(4,)), 2, kind="deterministic")
    assert japply(det, jinit(det, obs), obs).shape == (5, 2)


def _shapes(tree):
    return jax.tree.map(lambda x: x.shape, tree)


def _actor_shapes(cfg, kind, obs, anchor):
    return _shapes(jax.eval_shape(N.make_actor(cfg, 3, kind).init, KEY, obs, anchor=anchor))


def test_algorithms_build_their_reference_networks():
    # Each algorithm's networks as cocoa_jax.algos builds them (from its config, inside init): the reference
    # actor head, critics and V per algorithm. Shapes only (eval_shape): the structure is what differs.
    from cocoa_jax import algos

    obs, act = jnp.zeros((1, 5)), jnp.zeros((1, 3))
    expected_kind = {"iql": "gaussian", "cql": "tanh_gaussian", "bc": "deterministic"}
    states = {}
    for name, cocoa in (("iql", True), ("cql", False), ("bc", False)):
        alg = algos.make_algorithm(name, 5, 3, cocoa=cocoa)
        cfg = alg.config.net_config()
        assert cfg.cocoa == cocoa
        state = states[name] = jax.eval_shape(alg.init, KEY)
        anchor = obs if cocoa else None
        got = _shapes(state.actor.params)
        for kind in N.ACTOR_KINDS:  # the actor is that kind's module, and no other kind has its parameters
            assert (got == _actor_shapes(cfg, kind, obs, anchor)) == (kind == expected_kind[name]), (name, kind)
    iql_cfg, cql_cfg = algos.make_config("iql", cocoa=True).net_config(), algos.make_config("cql").net_config()
    assert iql_cfg.init == "orthogonal"
    critics = {name: N.make_critic(cfg, 2) for name, cfg in (("iql", iql_cfg), ("cql", cql_cfg))}
    for name, anchor in (("iql", obs), ("cql", None)):  # a two-member ensemble each
        want = jax.eval_shape(critics[name].init, KEY, obs, act, anchor)
        assert _shapes(states[name].critic.params) == _shapes(want)
    value = N.make_value(iql_cfg)
    assert _shapes(states["iql"].value.params) == _shapes(jax.eval_shape(value.init, KEY, obs, anchor=obs))
    assert not hasattr(states["cql"], "value") and not hasattr(states["bc"], "critic")
    q_params = jax.tree.map(jnp.zeros_like, states["cql"].critic.params)
    assert japply(critics["cql"], q_params, jnp.zeros((4, 5)), jnp.zeros((4, 3))).shape == (2, 4)  # no anchor
    with pytest.raises(ValueError, match="cocoa"):
        algos.make_config("iql", cocoa=True, net=N.NetConfig(cocoa=False))


_BF16_SCRIPT = r"""
import json, jax, jax.numpy as jnp
from cocoa_jax import networks as N
k = jax.random.PRNGKey(0)
obs = jax.random.normal(k, (5, 11)); act = jax.random.uniform(k, (31, 5, 3), minval=-1, maxval=1); anc = 0.9 * obs
out = {}
for dt, fused in (("float32", False), ("bfloat16", False), ("bfloat16", True)):
    cfg = N.NetConfig(cocoa=True, hidden_dims=(32, 32), tr_hidden_dims=(16,), embedding_dim=2, compute_dtype=dt,
                      fused_head=fused)
    c = N.make_critic(cfg, 2)
    p = c.init(k, obs, act[0], anc)
    q = jax.jit(c.apply)(p, obs, act, anc)
    g = jax.jit(jax.grad(lambda p: c.apply(p, obs, act, anc).mean()))(p)
    out[dt + ("_fused" if fused else "")] = {"q": q.tolist(), "q_dtype": str(q.dtype),
               "param_dtypes": sorted({str(x.dtype) for x in jax.tree.leaves(p)}),
               "grad_dtypes": sorted({str(x.dtype) for x in jax.tree.leaves(g)}),
               "grad_finite": all(bool(jnp.isfinite(x).all()) for x in jax.tree.leaves(g))}
print(json.dumps(out))
"""


@pytest.mark.slow  # ~26 s in a subprocess; the bf16 head's own tests (test_fused_bilinear.py) stay in the suite
def test_bfloat16_trunk_matches_float32_and_keeps_float32_params():
    """Mixed precision: same params (float32), outputs within bf16 rounding of the float32 network,
    float32 grads. Runs in a subprocess with the XLA:CPU flag the bf16 path needs."""
    import json
    import os
    import subprocess
    import sys

    env = dict(os.environ, XLA_FLAGS=N.CPU_BF16_XLA_FLAG, JAX_PLATFORMS="cpu")
    res = subprocess.run(
        [sys.executable, "-c", _BF16_SCRIPT],
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
        cwd=os.path.dirname(os.path.dirname(os.path.abspath(__file__))),
    )
    assert res.returncode == 0, res.stderr[-2000:]
    out = json.loads(res.stdout.strip().splitlines()[-1])
    q32 = np.array(out["float32"]["q"])
    for name in ("bfloat16", "bfloat16_fused"):  # the plain bilinear block, and its fused head in bf16
        q16 = np.array(out[name]["q"])
        assert q16.shape == q32.shape == (2, 31, 5)
        assert out[name]["q_dtype"] == "float32"  # heads stay float32
        assert out[name]["param_dtypes"] == ["float32"] and out[name]["grad_dtypes"] == ["float32"]
        assert out[name]["grad_finite"]
        err = np.abs(q16 - q32).max()
        assert 0 < err < 0.02 * max(1.0, np.abs(q32).max()), (name, err)  # bf16 rounding, not another network


def test_bfloat16_on_cpu_without_flag_is_a_clear_error():
    import os

    if N.CPU_BF16_XLA_FLAG in os.environ.get("XLA_FLAGS", "").split() or jax.default_backend() != "cpu":
        pytest.skip("the flag is set (or not on CPU): nothing to refuse")
    cfg = N.NetConfig(cocoa=True, hidden_dims=(8,), tr_hidden_dims=(4,), embedding_dim=2, compute_dtype="bfloat16")
    obs = jnp.zeros((3, 4))
    with pytest.raises(ValueError, match="xla_cpu_experimental_ynn_fusion_type"):
        N.make_critic(cfg, 2).init(KEY, obs, jnp.zeros((3, 2)), obs)
    with pytest.raises(ValueError, match="compute_dtype"):
        N.NetConfig(compute_dtype="float16")
