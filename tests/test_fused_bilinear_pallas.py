"""The Mosaic GPU kernel of the fused bilinear head (cocoa_jax/fused_bilinear_pallas.py: z forward, e in the
backward) against the jnp head.

On the CPU the kernel runs in Pallas's GPU interpret mode: warpgroups as threads, SMEM, TMA copies and
barriers simulated, wgmma as a float32 matmul. That checks the tiling, the indexing of every copy, the
epilogue's arithmetic and (``detect_races``) the barrier protocol between the TMA and the compute
warpgroups. It does not check what only the device shows: TF32 rounding of float32 wgmma, the asynchrony
of wgmma (``wgmma_wait`` is a no-op there), register allocation, ptxas. The CUDA lowering test runs the
Pallas -> Mosaic GPU lowering, layout inference and the SMEM-size check at the full widths without a GPU.
"""

from __future__ import annotations

import jax
import jax.experimental.pallas.mosaic_gpu as plgpu
import jax.numpy as jnp
import numpy as np
import pytest
from jax._src.pallas.mosaic_gpu.interpret import interpret_pallas_call

from cocoa_jax import fused_bilinear as fb
from cocoa_jax import fused_bilinear_pallas as fbp
from cocoa_jax.networks import LN_EPS

ARGNUMS = tuple(range(5))


def _head_operands(key, batch, k, t, d, dtype=jnp.float32):
    """h [2, *batch, K] (ReLU'd, as the block's), kernel [2, K, N] ~ 1/√K, bias, scale, beta [2, N] away
    from 0 and 1, so that every parameter matters."""
    n = t * d
    ks = jax.random.split(key, 5)
    h = jax.nn.relu(jax.random.normal(ks[0], (2, *batch, k), dtype))
    kernel = jax.random.normal(ks[1], (2, k, n), dtype) / np.sqrt(k)
    bias = 0.3 * jax.random.normal(ks[2], (2, n), dtype)
    scale = 1.0 + 0.5 * jax.random.normal(ks[3], (2, n), dtype)
    beta = 0.2 * jax.random.normal(ks[4], (2, n), dtype)
    return h, kernel, bias, scale, beta


def _rel(x, ref) -> float:
    """max |x − ref| over max |ref|."""
    x, ref = np.asarray(x, np.float64), np.asarray(ref, np.float64)
    return float(np.max(np.abs(x - ref)) / np.max(np.abs(ref)))


def _interpret(fn, *args, **params):
    with plgpu.force_gpu_interpret_mode(plgpu.InterpretGPUParams(**params)):
        return jax.tree.map(np.asarray, jax.jit(fn)(*args))


# R = 128 and 100 (padded to the 128-row block), K = 64 and 32 (two and one K-chunks), N = 256 and 512
# (split over 2 and 4 CTAs): every index path of the kernel at least once.
CASES = [((128,), 64, 8, 32), ((4, 25), 32, 16, 32)]


@pytest.mark.parametrize("batch, k, t, d", CASES)
def test_forward_matches_jnp_head_float32(batch, k, t, d):
    """float32 throughout (interpret mode's wgmma is an exact-f32 matmul). Both compute y in float32 and the
    same LayerNorm; they differ by summation order only: y sums K terms, z d products, each with a few
    float32 ulps (1.2e-7) times √terms of its largest entry, ~1e-6 of max|z|. 1e-5 leaves a decade of
    margin; a wrong row, column, segment or parameter is an O(1) error."""
    ops = _head_operands(jax.random.key(0), batch, k, t, d)
    z = _interpret(lambda *a: fbp.fused_bilinear_head_pallas(*a, d, LN_EPS), *ops, detect_races=True)
    assert not interpret_pallas_call.get_races().races_found
    z_ref = fb.fused_bilinear_head(*ops, d, LN_EPS)
    assert z.shape == (*batch, t) and z.dtype == np.float32
    assert _rel(z, z_ref) < 1e-5


@pytest.mark.parametrize("k, t, col_tiles, chunks", [(64, 16, 4, 2), (128, 8, 2, 4)])
def test_several_column_tiles_per_cta_float32(k, t, col_tiles, chunks):
    """One CTA per row block walking all column tiles (n_split = 1): 4 tiles (START, STEADY, STEADY, STOP
    pipelines, z stores alternating between two SMEM slots) and 2 tiles with 4 K-chunks over 2 stages.
    Same arithmetic and tolerance as above; races checked."""
    r, d = 128, 32
    h, kernel, bias, scale, beta = _head_operands(jax.random.key(6), (r,), k, t, d)
    tiling = fbp.tiles(r, k, t * d, d, h.dtype, num_sms=1)
    assert (tiling.n_split, t * d // tiling.tn, k // tiling.tk, tiling.stages) == (1, col_tiles, chunks, 2)
    mu, rho = fb.ln_stats(h, kernel, bias, LN_EPS)
    z = _interpret(
        lambda *a: fbp.segment_product(*a, d, tiling), h, kernel, bias, scale, beta, mu, rho, detect_races=True
    )
    assert not interpret_pallas_call.get_races().races_found
    assert _rel(z, fb.fused_bilinear_head(h, kernel, bias, scale, beta, d, LN_EPS)) < 1e-5


def _cotangent_case(key, batch, k, t, d, dtype):
    h, kernel, bias, scale, beta = _head_operands(key, batch, k, t, d)
    h, k_gemm = h.astype(dtype), kernel.astype(dtype)
    mu, rho = fb.ln_stats(h.astype(jnp.float32), k_gemm.astype(jnp.float32), bias, LN_EPS)
    dz = jax.random.normal(jax.random.fold_in(key, 1), (*batch, t))
    return h, k_gemm, bias, scale, beta, mu, rho, dz


@pytest.mark.parametrize("batch, k, t, d", CASES[:1] + [((100,), 32, 16, 32)])
def test_cotangent_matches_jnp_float32(batch, k, t, d):
    """e = (dz_N∘ĝ, dz_N∘f̂) from the kernel's recomputed y against the jnp head's e: float32 summation
    order only (~1e-7 of max|e|, bound 1e-5); padded rows (R = 100) sliced off; races checked."""
    ops = _cotangent_case(jax.random.key(7), batch, k, t, d, jnp.float32)
    e = _interpret(lambda *a: fbp.segment_cotangent(*a, d), *ops, detect_races=True)
    assert not interpret_pallas_call.get_races().races_found
    e_ref = fb.segment_cotangent(*ops, d)
    assert e.shape == (2, batch[0], t * d) and e.dtype == np.float32
    assert _rel(e, e_ref) < 1e-5


def test_cotangent_bf16_is_rounded_once():
    """bfloat16: the kernel keeps y, the LayerNorm and the product in float32 and rounds e once to bf16, so
    every entry is within one bf16 rounding (2⁻⁹ relative, bound 2⁻⁸ with float32 summation) of e in
    float64 from the same bf16 operands; the jnp head, whose GEMM writes y in bf16 first, is not."""
    batch, k, t, d = (128,), 64, 8, 32
    ops = _cotangent_case(jax.random.key(8), batch, k, t, d, jnp.bfloat16)
    e = _interpret(lambda *a: fbp.segment_cotangent(*a, d), *ops)
    assert e.dtype == jnp.bfloat16
    with jax.enable_x64(True):
        e_ref = np.asarray(fb.segment_cotangent(*[x.astype(jnp.float64) for x in ops], d))
    err = np.abs(np.asarray(e, np.float64) - e_ref) / (np.abs(e_ref) + 1e-6 * np.max(np.abs(e_ref)))
    assert np.max(err) <= 2.0**-8, np.max(err)
    e_jnp = np.asarray(fb.segment_cotangent(*ops, d), np.float64)
    err_jnp = np.abs(e_jnp - e_ref) / (np.abs(e_ref) + 1e-6 * np.max(np.abs(e_ref)))
    assert np.max(err_jnp) > 2.0**-8  # the check can tell double rounding from single


def test_gradients_match_jnp_head_float32():
    """The custom VJP (kernel forward, kernel e, jnp GEMMs) against jax.grad of the jnp head. The backward's
    GEMMs are the same code fed the same residuals but z and e, which differ by float32 summation order
    (~1e-6): 1e-5 of each leaf's largest entry."""
    batch, k, t, d = (3, 40), 64, 8, 32
    ops = _head_operands(jax.random.key(1), batch, k, t, d)
    w = jax.random.normal(jax.random.key(2), (*batch, t))

    def loss(head):
        return lambda *a: jnp.sum(w * jnp.sin(head(*a, d, LN_EPS)))

    g = _interpret(jax.grad(loss(fbp.fused_bilinear_head_pallas), ARGNUMS), *ops)
    g_ref = jax.grad(loss(fb.fused_bilinear_head), ARGNUMS)(*ops)
    for name, x, y in zip(("h", "kernel", "bias", "scale", "beta"), g, g_ref, strict=True):
        assert x.shape == y.shape and x.dtype == y.dtype, name
        assert _rel(x, y) < 1e-5, name


def test_bf16_forward_is_at_least_as_exact_as_the_jnp_head():
    """bfloat16 h: the kernel multiplies bf16 operands exactly into a float32 accumulator and keeps y in
    float32, while the jnp head's GEMM writes y in bf16 (relative rounding 2⁻⁹). Against the head in float64
    from the same bf16-rounded h and kernel, the kernel's error is float32 summation (~1e-6 of max|z|,
    bound 1e-5) and no larger than the jnp head's."""
    batch, k, t, d = (128,), 64, 8, 32
    h, kernel, bias, scale, beta = _head_operands(jax.random.key(3), batch, k, t, d)
    h = h.astype(jnp.bfloat16)
    z = _interpret(lambda *a: fbp.fused_bilinear_head_pallas(*a, d, LN_EPS), h, kernel, bias, scale, beta)
    z_jnp = fb.fused_bilinear_head(h, kernel, bias, scale, beta, d, LN_EPS)
    with jax.enable_x64(True):
        ref_ops = [x.astype(jnp.float64) for x in (h, kernel.astype(jnp.bfloat16), bias, scale, beta)]
        z_ref = fb.fused_bilinear_head(*ref_ops, d, LN_EPS)
        err, err_jnp = _rel(z, z_ref), _rel(z_jnp, z_ref)
    assert err < 1e-5 and err <= err_jnp, (err, err_jnp)


def test_vmap_over_seeds():
    """The project vmaps the critics over seeds: a vmapped kernel (one launch with a seed grid axis) gives
    each seed's z."""
    batch, k, t, d = (64,), 32, 8, 32
    ops = _head_operands(jax.random.key(4), batch, k, t, d)
    hs = jnp.stack([ops[0], 2.0 * ops[0][:, ::-1]])
    z = _interpret(jax.vmap(lambda h: fbp.fused_bilinear_head_pallas(h, *ops[1:], d, LN_EPS)), hs)
    for s in range(2):
        assert _rel(z[s], fb.fused_bilinear_head(hs[s], *ops[1:], d, LN_EPS)) < 1e-5, s


FULL = dict(r=7936, k=256, t=256, d=32)  # CQL+COCOA's critic head: 256 states × 31 actions, 256 → 8192


@pytest.mark.parametrize("dtype", [jnp.bfloat16, jnp.float32])
def test_lowers_for_cuda_at_full_size(dtype):
    """Forward and gradient trace and lower for CUDA on the CPU: Pallas -> Mosaic GPU, layout inference and
    the SMEM-size check pass at the real widths, and the forward is one Mosaic GPU kernel."""
    r, k, t, d = FULL.values()
    spec = jax.ShapeDtypeStruct
    params = [spec((2, k, t * d), jnp.float32)] + [spec((2, t * d), jnp.float32)] * 3
    h, w = spec((2, r, k), dtype), spec((r, t), jnp.float32)
    head = lambda *a: fbp.fused_bilinear_head_pallas(*a, d, LN_EPS)  # noqa: E731
    fwd = jax.jit(head).trace(h, *params).lower(lowering_platforms=("cuda",)).as_text()
    assert fwd.count("stablehlo.custom_call @mosaic_gpu_v2(") == 1
    loss = lambda *a: jnp.sum(a[-1] * head(*a[:-1]))  # noqa: E731
    grad = jax.jit(jax.grad(loss, ARGNUMS)).trace(h, *params, w).lower(lowering_platforms=("cuda",)).as_text()
    assert grad.count("stablehlo.custom_call @mosaic_gpu_v2(") == 2  # z forward, e backward


def test_tiles_at_full_size_fit_the_hardware():
    """bf16: two compute warpgroups (128 rows, each W tile serves both) and N split in two, so the
    62 row blocks make 124 CTAs for 132 SMs; float32 (twice the bytes of h) fits one warpgroup."""
    r, k, t, d = FULL.values()
    bf16 = fbp.tiles(r, k, t * d, d, jnp.bfloat16)
    assert (bf16.compute_wgs, bf16.tn, bf16.tk, bf16.stages, bf16.n_split) == (2, 128, 64, 2, 2)
    f32 = fbp.tiles(r, k, t * d, d, jnp.float32)
    assert (f32.compute_wgs, f32.tn, f32.tk, f32.stages, f32.n_split) == (1, 128, 32, 2, 1)
    # The backward stages e tiles beside h: still 128 rows for bf16, at a narrower column tile if need be.
    for dtype in (jnp.bfloat16, jnp.float32):
        t_e = fbp.tiles(r, k, t * d, d, dtype, cotangent=True)
        item = jnp.dtype(dtype).itemsize
        assert fbp._smem_bytes(k, item, d, t_e.compute_wgs, t_e.tn, t_e.tk, t_e.stages, True) <= fbp.SMEM_BUDGET
    with pytest.raises(ValueError, match="too wide"):
        fbp.tiles(r, 2048, t * d, d, jnp.float32)  # h of 64 rows alone would exceed SMEM
    with pytest.raises(ValueError, match="no Mosaic GPU tiling"):
        fbp.tiles(r, k, 3 * 48, 48, jnp.float32)  # d = 48 divides no admissible column tile


def test_head_impl_and_argument_checks():
    assert fbp.head_impl("jnp") is fb.fused_bilinear_head
    assert fbp.head_impl("pallas") is fbp.fused_bilinear_head_pallas
    with pytest.raises(ValueError, match="unknown fused head implementation 'triton'"):
        fbp.head_impl("triton")
    ops = _head_operands(jax.random.key(5), (8,), 32, 2, 32)
    with jax.enable_x64(True):
        with pytest.raises(ValueError, match="float32"):
            fbp.fused_bilinear_head_pallas(*[x.astype(jnp.float64) for x in ops], 32, LN_EPS)
    with pytest.raises(ValueError, match="N % d"):
        fbp.fused_bilinear_head_pallas(*ops, 24, LN_EPS)


@pytest.mark.slow  # ~20 s; the kernels' forward and gradients against the jnp head stay in the suite
def test_critic_with_the_pallas_head_matches_the_jnp_head():
    """NetConfig.fused_head_impl="pallas" in a CQL-style critic ensemble (two critics vmapped, 9 rows
    padded to a row block): same parameter tree, Q values and gradients as the jnp head, to float32
    summation order."""
    from cocoa_jax.networks import NetConfig, make_critic

    kw = dict(cocoa=True, hidden_dims=(16,), tr_hidden_dims=(32, 8), embedding_dim=32, fused_head=True)
    jnp_net, pallas_net = (make_critic(NetConfig(**kw, fused_head_impl=i), num_critics=2) for i in ("jnp", "pallas"))
    ks = jax.random.split(jax.random.key(9), 4)
    obs, anchor, act = (jax.random.normal(k, (9, n)) for k, n in zip(ks[:3], (4, 4, 3), strict=True))
    params = jnp_net.init(ks[3], obs, act, anchor)
    p_pallas = _interpret(lambda k: pallas_net.init(k, obs, act, anchor), ks[3])
    assert jax.tree.structure(p_pallas) == jax.tree.structure(params)

    def value_and_grad(net):
        loss = lambda p, o: jnp.sum(jnp.sin(net.apply(p, o, act, anchor)))  # noqa: E731
        return lambda p, o: (net.apply(p, o, act, anchor), jax.grad(loss, argnums=(0, 1))(p, o))

    q, g = _interpret(value_and_grad(pallas_net), params, obs)
    q_ref, g_ref = value_and_grad(jnp_net)(params, obs)
    assert q.shape == (2, 9) and _rel(q, q_ref) < 1e-5
    for x, y in zip(jax.tree.leaves(g), jax.tree.leaves(g_ref), strict=True):
        assert _rel(x, y) < 1e-4


def test_netconfig_checks_the_head_impl():
    from cocoa_jax.networks import NetConfig
    from cocoa_jax.train.config import TrainConfig

    # the default is not recorded, so runs begun before the option existed resume as they were
    base = dict(algo="cql", task="hopper-medium-v2", cocoa=True, fused_head=True)
    assert "fused_head_impl" not in TrainConfig(**base).record()
    assert TrainConfig(**base, fused_head_impl="pallas").record()["fused_head_impl"] == "pallas"
    assert TrainConfig(**base, fused_head_impl="pallas").algo_config().net_config().fused_head_impl == "pallas"

    with pytest.raises(ValueError, match="fused_head_impl='triton'"):
        NetConfig(cocoa=True, fused_head=True, fused_head_impl="triton")
    with pytest.raises(ValueError, match="needs fused_head=True"):
        NetConfig(cocoa=True, fused_head_impl="pallas")


@pytest.mark.slow  # ~18 s; the kernels' own full-size lowering tests run in the suite
def test_cql_cocoa_update_with_the_pallas_head_lowers_for_cuda():
    """The whole CQL+COCOA update at the paper's widths (hopper, batch 256 × 31 actions, 2 critics, 2 seeds
    vmapped, precomputed anchors) with ``fused_head_impl="pallas"`` traces and lowers for CUDA on the CPU:
    the kernels' batching over seeds and critics and every call of the block (forward z, backward e)."""
    from cocoa_jax import algos
    from cocoa_jax.cocoa.anchor_seeker import SeekerConfig
    from cocoa_jax.cocoa.anchors import CocoaState, precompute_dataset_anchors
    from cocoa_jax.data.buffer import Batch
    from cocoa_jax.dynamics import forward_config, init_model
    from cocoa_jax.train.epoch import dataset_rows

    obs_dim, act_dim, rows = 11, 3, 10_000
    config = algos.make_config("cql", cocoa=True).with_net(fused_head=True, fused_head_impl="pallas")
    seeker = SeekerConfig().network(act_dim)
    keys = jax.random.split(jax.random.key(0), 2)

    def cocoa_state(k):
        return CocoaState(seeker.init(k, jnp.zeros((1, obs_dim))), init_model(k, forward_config(obs_dim, act_dim)))

    anchor_fn = algos.default_anchor_fn(config, act_dim, seeker=seeker)
    alg = algos.make_algorithm("cql", obs_dim, act_dim, config=config, anchor_fn=anchor_fn)
    cs = jax.eval_shape(jax.vmap(cocoa_state), keys)
    f32 = lambda *s: jax.ShapeDtypeStruct(s, jnp.float32)  # noqa: E731
    data = Batch(f32(rows, obs_dim), f32(rows, act_dim), f32(rows), f32(rows, obs_dim), f32(rows))
    anchors = jax.eval_shape(
        jax.vmap(lambda c, o, o2: precompute_dataset_anchors(anchor_fn, c, o, o2), in_axes=(0, None, None)),
        cs,
        data.observations,
        data.next_observations,
    )
    states = jax.eval_shape(jax.vmap(alg.init), keys, cs)

    def traced(states, data_arrays, anchors, keys):
        def one(state, anc, key):
            k_idx, k_upd = jax.random.split(key)
            return alg.update(state, dataset_rows(alg, state, data_arrays, anc, k_idx, 256), k_upd)

        return jax.vmap(one, in_axes=(0, 0, 0))(states, anchors, keys)

    text = jax.jit(traced).trace(states, data, anchors, keys).lower(lowering_platforms=("cuda",)).as_text()
    # The +COCOA actor has the block too. Actor loss: actor z and e, critics' z and e on (s, π(s)); the
    # actor on [s; s'] (z); the target critics on s' (z); the critic loss on the 256 × 31 rows (z and e).
    assert text.count("stablehlo.custom_call @mosaic_gpu_v2(") == 8
