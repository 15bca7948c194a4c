"""Anchors: rollout on a toy system, no gradient leak, cached == on-the-fly, heuristic ablation, plotting.

The real ``cocoa_jax.dynamics`` ensemble is exercised in the no-gradient, cache and reverse-rollout tests;
the toy system uses an exact linear stand-in with the same step signatures.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cocoa_jax import chunks as C
from cocoa_jax import dynamics as dyn
from cocoa_jax import networks as N
from cocoa_jax.cocoa import anchor_seeker as AS
from cocoa_jax.cocoa import anchors as A
from cocoa_jax.cocoa import reverse_rollout as RR

GAIN = 0.25


def toy_forward_step(model, obs, act):
    """Exact forward dynamics s' = s + g·a (deterministic elite-mean signature)."""
    return obs + model["gain"] * act, jnp.zeros(obs.shape[:-1])


def toy_reverse_sample(model, obs, act, key):
    return obs - model["gain"] * act + 0.01 * jax.random.normal(key, obs.shape), jnp.zeros(obs.shape[:-1]), {}


TOY = {"gain": jnp.float32(GAIN)}


def _dist_to_disc(x):
    return np.maximum(np.linalg.norm(np.asarray(x), axis=-1) - 1.0, 0.0)


@pytest.fixture(scope="module")
def toy_seeker():
    """Full pipeline on a 2-D system whose data fill the unit disc: reverse data -> trained seeker."""
    k = jax.random.split(jax.random.PRNGKey(0), 5)
    n = 2000
    r = jnp.sqrt(jax.random.uniform(k[0], (n,)))
    th = jax.random.uniform(k[1], (n,), maxval=2 * jnp.pi)
    data = jnp.stack([r * jnp.cos(th), r * jnp.sin(th)], -1)
    actions = jax.random.uniform(k[2], (n, 2), minval=-1, maxval=1)
    rev = RR.generate_reverse_data(TOY, data, actions, k[3], RR.ReverseRolloutConfig(), toy_reverse_sample)
    cfg = AS.SeekerConfig(hidden_dims=(64, 64), max_epochs=30)
    params, info = AS.train_anchor_seeker(rev, k[4], cfg)
    return data, params, cfg.network(2), info


def test_toy_anchors_move_off_data_states_towards_data(toy_seeker):
    data, params, net, info = toy_seeker
    assert 1 <= info["num_epochs"] <= 30
    th = jnp.linspace(0, 2 * jnp.pi, 64, endpoint=False)
    off = 1.6 * jnp.stack([jnp.cos(th), jnp.sin(th)], -1)  # 0.6 outside the data disc
    anchor_fn = A.make_anchor_fn(A.AnchorConfig(horizon=3), net, toy_forward_step)
    anc = np.asarray(anchor_fn(A.CocoaState(params, TOY), off))
    d_state, d_anchor = _dist_to_disc(off), _dist_to_disc(anc)
    # anchors land closer to the data than the states themselves
    assert (d_anchor < d_state).mean() >= 0.95
    assert d_anchor.mean() < 0.5 * d_state.mean()
    # and the delta s - s̃ is small next to the offset to a typical in-data anchor
    delta = np.linalg.norm(np.asarray(off) - anc, axis=-1)
    to_data = np.linalg.norm(np.asarray(off)[:, None] - np.asarray(data)[None, :500], axis=-1).mean(1)
    assert delta.mean() < 0.5 * to_data.mean()
    # the anchor moves along the way back: more steps get closer (h=1 vs h=3)
    anc1 = A.make_anchor_fn(A.AnchorConfig(horizon=1), net, toy_forward_step)(A.CocoaState(params, TOY), off)
    assert _dist_to_disc(anc).mean() < _dist_to_disc(anc1).mean() < d_state.mean()


@pytest.fixture(scope="module")
def small_models():
    """Real cocoa_jax.dynamics ensembles (tiny), built once: init_model is slow to compile on CPU."""
    obs_dim, act_dim = 3, 2
    kf, kr, ks = jax.random.split(jax.random.PRNGKey(0), 3)
    small = dict(hidden=(16, 16), weight_decays=(2.5e-5, 5e-5, 1e-4))
    fwd = dyn.init_model(kf, dyn.forward_config(obs_dim, act_dim, **small))
    rev = dyn.init_model(kr, dyn.reverse_config(obs_dim, act_dim, **small))
    seeker = AS.SeekerConfig(hidden_dims=(8, 8)).network(act_dim)
    sp = jax.jit(seeker.init)(ks, jnp.zeros((1, obs_dim)))
    return fwd, rev, seeker, sp


def _two_seeds(model):
    """A seed-batched [S=2] model: the given one and a perturbed copy (cheaper than a second init)."""
    params = jax.tree.map(lambda x: jnp.stack([x, 1.1 * x]), model.params)
    rest = jax.tree.map(lambda x: jnp.stack([x, x]), (model.scaler_mean, model.scaler_std, model.elites))
    return model.replace(params=params, scaler_mean=rest[0], scaler_std=rest[1], elites=rest[2])


def test_no_gradient_reaches_seeker_or_dynamics_real_module(small_models):
    fwd, _, seeker, sp = small_models
    cfg = N.NetConfig(cocoa=True, hidden_dims=(8,), tr_hidden_dims=(8,), embedding_dim=2)
    critic, actor = N.make_critic(cfg), N.make_actor(cfg, 2)
    obs = jax.random.normal(jax.random.PRNGKey(1), (6, 3))
    act = jax.random.uniform(jax.random.PRNGKey(2), (6, 2), minval=-1, maxval=1)
    anchor_fn = jax.jit(A.make_anchor_fn(A.AnchorConfig(horizon=3), seeker))  # default: dynamics.elite_mean_step
    anc0 = anchor_fn(A.CocoaState(sp, fwd), obs)
    cp, ap = jax.jit(lambda k: (critic.init(k, obs, act, anc0), actor.init(k, obs, anchor=anc0)))(jax.random.PRNGKey(3))

    def loss(seeker_params, model_floats, critic_params):
        model = fwd.replace(params=model_floats[0], scaler_mean=model_floats[1], scaler_std=model_floats[2])
        anc = anchor_fn(A.CocoaState(seeker_params, model), obs)
        q = critic.apply(critic_params, obs, act, anc)
        mu = actor.apply(ap, obs, anchor=anc).mu
        return jnp.sum(q**2) + jnp.sum(mu**2)

    floats = (fwd.params, fwd.scaler_mean, fwd.scaler_std)  # every float leaf of the ensemble
    g_seeker, g_model, g_critic = jax.jit(jax.grad(loss, argnums=(0, 1, 2)))(sp, floats, cp)
    for g in jax.tree.leaves((g_seeker, g_model)):
        np.testing.assert_array_equal(g, np.zeros_like(g))
    assert sum(float(jnp.abs(g).sum()) for g in jax.tree.leaves(g_critic)) > 0
    # ...although the anchors do depend on both (so the zero above is the stop_gradient, not a no-op)
    sp2 = jax.tree.map(lambda x: x * 1.5, sp)
    assert not np.allclose(anchor_fn(A.CocoaState(sp2, fwd), obs), anc0)
    fwd2 = fwd.replace(params=jax.tree.map(lambda x: x * 1.5, fwd.params))
    assert not np.allclose(anchor_fn(A.CocoaState(sp, fwd2), obs), anc0)

    # h steps of the elite-mean step, by hand
    @jax.jit
    def by_hand(x):
        for _ in range(3):
            x, _ = dyn.elite_mean_step(fwd, x, seeker.apply(sp, x))
        return x

    np.testing.assert_allclose(anc0, by_hand(obs), rtol=1e-5, atol=1e-6)


def test_cached_anchors_match_on_the_fly_real_module(small_models):
    fwd, _, seeker, sp = small_models
    n = 53
    obs = jax.random.normal(jax.random.PRNGKey(5), (n, 3))
    nxt = obs + 0.1 * jax.random.normal(jax.random.PRNGKey(6), (n, 3))
    anchor_fn = A.make_anchor_fn(A.AnchorConfig(horizon=2), seeker)
    state = A.CocoaState(sp, fwd)
    cache = jax.jit(lambda s, o, x: A.precompute_dataset_anchors(anchor_fn, s, o, x, chunk_size=16))(state, obs, nxt)
    idx = jax.random.randint(jax.random.PRNGKey(7), (24,), 0, n)
    c_obs, c_next = cache.take(idx)
    live = jax.jit(anchor_fn)
    np.testing.assert_allclose(c_obs, live(state, obs[idx]), rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(c_next, live(state, nxt[idx]), rtol=1e-6, atol=1e-6)
    # whole-dataset equality too (one batch vs 16-row chunks)
    np.testing.assert_allclose(cache.obs, live(state, obs), rtol=1e-6, atol=1e-6)
    # seed axis: vmapped cache == per-seed cache
    fwd_s = _two_seeds(fwd)
    sp_s = jax.tree.map(lambda x: jnp.stack([x, 0.5 * x]), sp)
    caches = jax.jit(jax.vmap(lambda s: A.precompute_dataset_anchors(anchor_fn, s, obs, nxt, 16)))(
        A.CocoaState(sp_s, fwd_s)
    )
    one = live(A.CocoaState(jax.tree.map(lambda x: x[1], sp_s), dyn.select_seed(fwd_s, 1)), nxt)
    np.testing.assert_allclose(caches.next_obs[1], one, rtol=1e-6, atol=1e-6)
    # the trainer's host loop over 16-row chunks (53 rows: a padded last chunk) gives the same anchors
    ticks = []
    looped = A.seeds_dataset_anchors(
        anchor_fn, A.CocoaState(sp_s, fwd_s), obs, nxt, chunk_size=16, on_chunk=lambda: ticks.append(1)
    )
    assert len(ticks) == 2 * A.seeds_dataset_anchors_calls(n, 16) == 8
    assert looped.obs.shape == caches.obs.shape == (2, n, 3)
    np.testing.assert_allclose(looped.obs, caches.obs, rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(looped.next_obs, caches.next_obs, rtol=1e-6, atol=1e-6)


def test_row_chunks_known_answer():
    """The chunking under the dataset anchors and the reverse rollouts: 5 rows in chunks of 2."""
    x = jnp.arange(10.0).reshape(5, 2)
    assert (C.chunk_rows(5, 2), C.num_row_chunks(5, 2), C.num_row_chunks(5, 99), C.chunk_rows(0, 4)) == (2, 3, 1, 1)
    chunks = C.split_row_chunks({"x": x, "y": x[:, 0]}, 2)
    np.testing.assert_array_equal(chunks["x"], [[[0, 1], [2, 3]], [[4, 5], [6, 7]], [[8, 9], [8, 9]]])  # last row again
    np.testing.assert_array_equal(chunks["y"], [[0, 2], [4, 6], [8, 8]])
    # in one lax.map (under jit): outputs back in row order, the padded row dropped; pytrees in and out
    out = jax.jit(lambda a, b: C.map_row_chunks(lambda c: {"s": c[0].sum(-1), "p": c[0][:, 1] * c[1]}, (a, b), 2))(
        x, x[:, 0]
    )
    np.testing.assert_array_equal(out["s"], [1, 5, 9, 13, 17])
    np.testing.assert_array_equal(out["p"], [0, 6, 20, 42, 72])
    # the host loop: one call of one shape per chunk, a tick after each, rows on axis 1 under a seed axis
    shapes, ticks = [], []
    looped = C.loop_row_chunks(
        lambda c: shapes.append(c.shape) or jnp.stack([c, -c]), x, 2, lambda: ticks.append(1), row_axis=1
    )
    np.testing.assert_array_equal(looped, np.stack([x, -x]))
    assert shapes == [(2, 2)] * 3 and len(ticks) == 3
    with pytest.raises(ValueError, match="one leading row count"):
        C.split_row_chunks((x, x[:4]), 2)


def test_cached_anchors_exact_on_toy():
    net = AS.SeekerConfig(hidden_dims=(8,)).network(2)
    sp = net.init(jax.random.PRNGKey(0), jnp.zeros((1, 2)))
    obs = jax.random.normal(jax.random.PRNGKey(1), (37, 2))
    anchor_fn = A.make_anchor_fn(A.AnchorConfig(horizon=1), net, toy_forward_step)
    st = A.CocoaState(sp, TOY)
    cache = A.precompute_dataset_anchors(anchor_fn, st, obs, obs, chunk_size=10)
    np.testing.assert_allclose(cache.obs, obs + GAIN * net.apply(sp, obs), rtol=1e-6, atol=1e-6)
    # s and s' in one pass == separately
    a_s, a_n = A.anchor_pair(anchor_fn, st, obs[:5], obs[5:12])
    np.testing.assert_allclose(a_s, cache.obs[:5], rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(a_n, cache.next_obs[5:12], rtol=1e-6, atol=1e-6)
    # leading axes (e.g. CQL-style [R, B, obs]) are flattened and restored
    rep = jnp.broadcast_to(obs, (3, 37, 2))
    np.testing.assert_allclose(anchor_fn(st, rep)[2], cache.obs, rtol=1e-6, atol=1e-6)


def test_reverse_rollout_with_real_reverse_model(small_models):
    _, rev, _, _ = small_models
    starts = jax.random.normal(jax.random.PRNGKey(1), (10, 3))
    pool = jax.random.uniform(jax.random.PRNGKey(2), (30, 2), minval=-1, maxval=1)
    cfg = RR.ReverseRolloutConfig(rollout_length=3, chunk_size=10)
    gen = jax.jit(lambda m, k: RR.generate_reverse_data(m, starts, pool, k, cfg))  # default: dynamics.sample_step
    out = gen(rev, jax.random.PRNGKey(3))
    assert out.obs.shape == (30, 3) and out.action.shape == (30, 2)
    o = out.obs.reshape(3, 10, 3)
    nx = out.next_obs.reshape(3, 10, 3)
    np.testing.assert_array_equal(nx[0], starts)  # step 1 starts from the dataset next-states
    np.testing.assert_array_equal(nx[1:], o[:-1])  # trajectories are chained
    assert np.all(np.abs(out.action) <= 1.0)
    # seed-vmapped generation with a seed-batched reverse model
    keys = jax.random.split(jax.random.PRNGKey(5), 2)
    outs = jax.jit(jax.vmap(gen))(_two_seeds(rev), keys)
    assert outs.obs.shape == (2, 30, 3)
    np.testing.assert_allclose(outs.obs[0], gen(rev, keys[0]).obs, rtol=1e-5, atol=1e-5)


# ------------------------------------------------------------------------------------------------
# Heuristic anchors (w/o anchor seeking)
# ------------------------------------------------------------------------------------------------


def test_heuristic_picks_the_argmin_on_a_hand_made_case():
    s = jnp.array([[10.0, 0.0]])
    cands = jnp.array([[0.0, 0.0], [7.0, 0.0], [9.5, 5.0], [10.0, 0.0]])  # deltas s−c: (10,0) (3,0) (.5,−5) (0,0)
    states = jnp.array([[0.0, 0.0], [3.0, 0.1], [20.0, 20.0]])
    deltas = A.pairwise_deltas(states)  # ±(3,.1) ±(20,20) ±(17,19.9); no zero delta (i ≠ j)
    assert deltas.shape == (6, 2) and float(jnp.abs(deltas).sum(-1).min()) > 0
    anc, n = A.select_heuristic_anchor(s, cands, deltas)
    # c1: ‖(3,0) − (3,.1)‖ = 0.1 beats c3 (delta 0 would win only if Δ_ii = 0 were allowed: ‖(0,0)−(3,.1)‖ ≈ 3)
    assert int(n[0]) == 1
    np.testing.assert_array_equal(anc, cands[1:2])
    # if Δ_ii were included the exact-match candidate would win: the exclusion matters
    _, n_bad = A.select_heuristic_anchor(s, cands, jnp.concatenate([deltas, jnp.zeros((1, 2))]))
    assert int(n_bad[0]) == 3


def test_heuristic_matches_brute_force_and_draws_dataset_states():
    k = jax.random.split(jax.random.PRNGKey(0), 4)
    obs = jax.random.normal(k[0], (16, 4))
    cands = jax.random.normal(k[1], (30, 4))
    deltas = jax.jit(A.pairwise_deltas)(jax.random.normal(k[2], (30, 4)))
    assert deltas.shape == (870, 4)
    _, n = jax.jit(A.select_heuristic_anchor)(obs, cands, deltas)
    o, c, d = map(np.asarray, (obs, cands, deltas))
    brute = np.linalg.norm((o[:, None, None] - c[None, :, None]) - d[None, None], axis=-1).min(-1).argmin(-1)
    np.testing.assert_array_equal(n, brute)
    pool = jax.random.normal(k[3], (200, 4))
    fn = A.make_anchor_fn(A.AnchorConfig(mode="heuristic", num_candidates=30))
    anc = np.asarray(jax.jit(fn)(A.HeuristicAnchorState(pool), obs, jax.random.PRNGKey(1)))
    assert anc.shape == obs.shape
    assert np.all(np.abs(anc[:, None] - np.asarray(pool)[None]).sum(-1).min(-1) == 0)  # every anchor is a dataset state
    ref = A.make_anchor_fn(A.AnchorConfig(mode="heuristic", num_candidates=50, heuristic_deltas="random_pairs"))
    assert jax.jit(ref)(A.HeuristicAnchorState(pool), obs, jax.random.PRNGKey(1)).shape == obs.shape
    with pytest.raises(ValueError, match="key"):
        fn(A.HeuristicAnchorState(pool), obs)


def test_anchor_config_errors():
    with pytest.raises(ValueError, match="horizon"):
        A.AnchorConfig(horizon=0)
    with pytest.raises(ValueError, match="mode"):
        A.AnchorConfig(mode="nearest")
    with pytest.raises(ValueError, match="compute_dtype"):
        A.AnchorConfig(compute_dtype="float16")
    with pytest.raises(ValueError, match="seeker"):
        A.make_anchor_fn(A.AnchorConfig())


def test_plot_anchors_writes_png(tmp_path):
    pytest.importorskip("matplotlib")
    from matplotlib.figure import Figure

    from cocoa_jax.cocoa.plotting import plot_anchors

    rng = np.random.default_rng(0)
    data = rng.normal(size=(400, 5))
    s = rng.normal(size=(50, 5)) * 2
    fig = plot_anchors(s, 0.5 * s, data_states=data, path=str(tmp_path / "a.png"))
    assert isinstance(fig, Figure)
    assert (tmp_path / "a.png").stat().st_size > 1000
    with pytest.raises(ValueError, match="same shape|one shape"):
        plot_anchors(s, s[:3])


def test_bfloat16_anchors_run_their_gemms_in_bf16_and_round_only_the_predicted_change(small_models):
    """The bfloat16 option: every GEMM of the step (seeker and elites) takes bf16 operands; the anchor is
    float32's up to bf16 rounding of the change the models predict (the state it is added to stays
    float32), and the elite-mean step with ``dtype`` is the same computation by hand."""
    from tests.helpers import jaxpr_dots

    fwd, _, seeker, sp = small_models
    obs = 3.0 * jax.random.normal(jax.random.PRNGKey(11), (64, 3))
    state = A.CocoaState(sp, fwd)
    ref_fn = A.make_anchor_fn(A.AnchorConfig(horizon=2), seeker)
    low_fn = A.make_anchor_fn(A.AnchorConfig(horizon=2, compute_dtype="bfloat16"), seeker)
    dots = jaxpr_dots(jax.make_jaxpr(low_fn)(state, obs).jaxpr)
    assert len(dots) == 3 + 3  # the scanned step (once for h = 2): the seeker's 3 layers and the elites' 3
    for eqn in dots:
        assert {v.aval.dtype for v in eqn.invars} == {jnp.dtype(jnp.bfloat16)}, eqn
    for eqn in jaxpr_dots(jax.make_jaxpr(ref_fn)(state, obs).jaxpr):
        assert {v.aval.dtype for v in eqn.invars} == {jnp.dtype(jnp.float32)}, eqn

    ref, low = jax.jit(ref_fn)(state, obs), jax.jit(low_fn)(state, obs)
    assert low.dtype == jnp.float32
    change = np.abs(np.asarray(ref - obs)).max()
    err = np.abs(np.asarray(low - ref)).max()
    assert 0 < err < 0.05 * change  # some bf16 rounding, and no more than a few roundings of the change
    assert np.abs(np.asarray(low - ref)).max() < 1e-2 * np.abs(np.asarray(obs)).max()

    @jax.jit
    def by_hand(x):
        cast = lambda t: jax.tree.map(lambda a: a.astype(jnp.bfloat16), t)  # noqa: E731
        for _ in range(2):
            a = seeker.apply(cast(sp), x.astype(jnp.bfloat16)).astype(jnp.float32)
            x, _ = dyn.elite_mean_step(fwd, x, a, dtype=jnp.bfloat16)
        return x

    np.testing.assert_array_equal(low, by_hand(obs))

    # vmapped over a seed axis, as the trainer runs it (XLA:CPU once miscompiled vmapped bf16 GEMM chains
    # in the critic ensemble: these values are checked against float32's, not against themselves)
    two = A.CocoaState(jax.tree.map(lambda x: jnp.stack([x, x]), sp), _two_seeds(fwd))
    ref2, low2 = (jax.jit(jax.vmap(f, in_axes=(0, None)))(two, obs) for f in (ref_fn, low_fn))
    for i in range(2):
        change = np.abs(np.asarray(ref2[i] - obs)).max()
        assert 0 < np.abs(np.asarray(low2[i] - ref2[i])).max() < 0.05 * change


def test_an_algorithm_config_picks_the_anchor_dtype():
    from cocoa_jax import algos

    with pytest.raises(ValueError, match="anchor_dtype"):
        algos.make_config("iql", cocoa=True, anchor_dtype="float16")
    assert algos.make_config("iql", cocoa=True).anchor_dtype == "float32"
    seeker = AS.SeekerConfig(hidden_dims=(8, 8)).network(2)
    fwd = dyn.init_model(jax.random.PRNGKey(0), dyn.forward_config(3, 2, hidden=(16,), weight_decays=(0.0, 0.0)))
    sp = jax.jit(seeker.init)(jax.random.PRNGKey(1), jnp.zeros((1, 3)))
    obs = jax.random.normal(jax.random.PRNGKey(2), (8, 3))
    fn = algos.default_anchor_fn(algos.make_config("iql", cocoa=True, anchor_dtype="bfloat16"), 2, seeker=seeker)
    want = A.make_anchor_fn(A.AnchorConfig(compute_dtype="bfloat16"), seeker)
    np.testing.assert_array_equal(fn(A.CocoaState(sp, fwd), obs), want(A.CocoaState(sp, fwd), obs))
