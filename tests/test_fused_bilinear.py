"""The fused bilinear head (cocoa_jax/fused_bilinear.py) against the unfused Linear -> LayerNorm -> product."""

from __future__ import annotations

import functools

import flax.linen as nn
import jax
import jax.flatten_util
import jax.numpy as jnp
import numpy as np
import pytest

from cocoa_jax.fused_bilinear import fused_bilinear_head, ln_stats
from cocoa_jax.mixed_precision import low_precision_matmul
from cocoa_jax.networks import LN_EPS, BilinearBlock, NetConfig, make_critic
from tests.helpers import jaxpr_dots, jaxpr_eqns


def _head_operands(key, r, k, t, d, dtype):
    """Random h [2, R, K], kernel [2, K, N], bias, scale, beta [2, N]; scale and beta away from 1 and 0."""
    n = t * d
    ks = jax.random.split(key, 5)
    h = jax.nn.relu(jax.random.normal(ks[0], (2, r, k), dtype))
    kernel = jax.random.normal(ks[1], (2, k, n), dtype) / np.sqrt(k)
    bias = 0.3 * jax.random.normal(ks[2], (2, n), dtype)
    scale = 1.0 + 0.5 * jax.random.normal(ks[3], (2, n), dtype)
    beta = 0.2 * jax.random.normal(ks[4], (2, n), dtype)
    return h, kernel, bias, scale, beta


def _plain_head(h, kernel, bias, scale, beta, d, eps):
    """The unfused computation: y = hW + b, flax's LayerNorm with these scale/bias, segment product."""
    y = jnp.matmul(h, kernel) + bias[:, None, :]
    ln = nn.LayerNorm(epsilon=eps)
    fg = jnp.stack([ln.apply({"params": {"scale": scale[i], "bias": beta[i]}}, y[i]) for i in range(2)])
    prod = fg[0] * fg[1]
    return prod.reshape(*prod.shape[:-1], -1, d).sum(-1)


def _plain_bf16_head(h, kernel, bias, scale, beta, d, eps):
    """What the unfused bf16 block computes: bf16 GEMM output plus bias, LayerNorm in bf16 (float32
    statistics), the product accumulated in float32."""
    gemm = jax.vmap(lambda x, k: low_precision_matmul(x, k, jnp.dtype(jnp.bfloat16)))(h, kernel)
    y = (gemm.astype(jnp.float32) + bias[:, None, :]).astype(jnp.bfloat16)
    ln = nn.LayerNorm(epsilon=eps, dtype=jnp.bfloat16)
    fg = jnp.stack([ln.apply({"params": {"scale": scale[i], "bias": beta[i]}}, y[i]) for i in range(2)])
    prod = fg[0].astype(jnp.float32) * fg[1].astype(jnp.float32)
    return prod.reshape(*prod.shape[:-1], -1, d).sum(-1)


def _loss(fn, w):
    return lambda *a: jnp.sum(fn(*a) * w)


def _perturbed(params, key, dtype):
    """Params in ``dtype`` plus noise, so LN scale/bias and every bias are generic."""
    leaves, tree = jax.tree.flatten(params)
    keys = jax.random.split(key, len(leaves))
    new = [x.astype(dtype) + 0.1 * jax.random.normal(kk, x.shape, dtype) for x, kk in zip(leaves, keys, strict=True)]
    return jax.tree.unflatten(tree, new)


def _max_rel(a, b):
    """Largest |a - b| over the largest |b|, per leaf of two matching trees."""
    la, lb = jax.tree.leaves(a), jax.tree.leaves(b)
    assert len(la) == len(lb)
    return max(float(jnp.max(jnp.abs(x - y)) / jnp.max(jnp.abs(y))) for x, y in zip(la, lb, strict=True))


def test_head_matches_plain_computation_float64():
    with jax.enable_x64(True):
        r, k, t, d = 5, 6, 3, 4
        ops = _head_operands(jax.random.key(0), r, k, t, d, jnp.float64)
        w = jax.random.normal(jax.random.key(1), (r, t), jnp.float64)
        z = fused_bilinear_head(*ops, d, LN_EPS)
        z_ref = _plain_head(*ops, d, LN_EPS)
        assert z.dtype == jnp.float64 and z.shape == (r, t)
        np.testing.assert_allclose(z, z_ref, rtol=0, atol=1e-12)
        argnums = tuple(range(5))
        g = jax.grad(_loss(lambda *a: fused_bilinear_head(*a, d, LN_EPS), w), argnums)(*ops)
        g_ref = jax.grad(_loss(lambda *a: _plain_head(*a, d, LN_EPS), w), argnums)(*ops)
        for name, x, y in zip(("h", "kernel", "bias", "scale", "beta"), g, g_ref, strict=True):
            np.testing.assert_allclose(x, y, rtol=0, atol=1e-10, err_msg=name)
            assert float(jnp.max(jnp.abs(y))) > 1e-3, name  # a vanishing gradient would prove nothing


def test_ln_stats_are_the_layernorm_statistics_float64():
    with jax.enable_x64(True):
        h, kernel, bias, _, _ = _head_operands(jax.random.key(2), 5, 6, 3, 4, jnp.float64)
        mu, rho = ln_stats(h, kernel, bias, LN_EPS)
        y = jnp.matmul(h, kernel) + bias[:, None, :]
        np.testing.assert_allclose(mu, y.mean(-1), rtol=1e-13)
        np.testing.assert_allclose(rho, jax.lax.rsqrt(y.var(-1) + LN_EPS), rtol=1e-13)


def _block_case(key, batch, width, tr_hidden, d, dtype):
    """Params of a BilinearBlock (perturbed, in dtype), inputs u, v, and a random functional's weights."""
    ku, kv, kp, kn, kw = jax.random.split(key, 5)
    u = jax.random.normal(ku, (*batch, width), dtype)
    v = jax.random.normal(kv, (*batch, width), dtype)
    params = BilinearBlock(tr_hidden, d).init(kp, u, v)
    w = jax.random.normal(kw, (*batch, tr_hidden[-1]), dtype)
    return _perturbed(params, kn, dtype), u, v, w


def _block_value_and_grads(params, u, v, w, tr_hidden, d, fused):
    block = BilinearBlock(tr_hidden, d, fused_head=fused)
    z = block.apply(params, u, v)
    grads = jax.grad(lambda p, a, b: jnp.sum(block.apply(p, a, b) * w), argnums=(0, 1, 2))(params, u, v)
    return z, grads


def test_block_fused_equals_plain_float64():
    with jax.enable_x64(True):
        tr_hidden, d = (5, 3), 4  # K = T = 3, N = 12
        params, u, v, w = _block_case(jax.random.key(3), (2, 5), 7, tr_hidden, d, jnp.float64)
        z, g = _block_value_and_grads(params, u, v, w, tr_hidden, d, fused=True)
        z_ref, g_ref = _block_value_and_grads(params, u, v, w, tr_hidden, d, fused=False)
        assert z.dtype == jnp.float64 and z.shape == (2, 5, 3)
        np.testing.assert_allclose(z, z_ref, rtol=0, atol=1e-12)
        assert jax.tree.structure(g) == jax.tree.structure(g_ref)
        for (path, x), y in zip(jax.tree_util.tree_leaves_with_path(g), jax.tree.leaves(g_ref), strict=True):
            np.testing.assert_allclose(x, y, rtol=0, atol=1e-10, err_msg=jax.tree_util.keystr(path))


def test_block_fused_equals_plain_float32_real_widths():
    """K = T = 256, d = 32 (N = 8192), R = 64, float32.

    Tolerance: both paths round differently (the fused statistics come from a K-term quadratic form, the
    plain ones from N-term sums of y and y²; dW sums R rows of N-wide products), each with a relative error
    of a few float32 ulps times √(terms) ~ 1e-6 of the largest entry. 1e-4 of each leaf's largest entry
    leaves two orders of margin and is still far below any real discrepancy (a wrong term is O(1) relative).
    """
    tr_hidden, d = (256,), 32
    params, u, v, w = _block_case(jax.random.key(4), (64,), 20, tr_hidden, d, jnp.float32)
    z, g = jax.jit(lambda *a: _block_value_and_grads(*a, tr_hidden, d, fused=True))(params, u, v, w)
    z_ref, g_ref = jax.jit(lambda *a: _block_value_and_grads(*a, tr_hidden, d, fused=False))(params, u, v, w)
    assert z.dtype == jnp.float32 and z.shape == (64, 256)
    assert _max_rel(z, z_ref) < 1e-4
    assert _max_rel(g, g_ref) < 1e-4


# slow: the opt-in fused head through the whole NetConfig; the block-level tests above pin its math
@pytest.mark.slow
def test_netconfig_fused_head_same_params_outputs_and_grads():
    kw = dict(cocoa=True, hidden_dims=(16,), tr_hidden_dims=(8, 6), embedding_dim=5)
    plain, fused = (make_critic(NetConfig(**kw, fused_head=f), num_critics=2) for f in (False, True))
    ks = jax.random.split(jax.random.key(5), 4)
    obs, anchor = jax.random.normal(ks[0], (9, 4)), jax.random.normal(ks[1], (9, 4))
    act = jax.random.normal(ks[2], (9, 3))
    p_plain = plain.init(ks[3], obs, act, anchor)
    p_fused = fused.init(ks[3], obs, act, anchor)
    # one parameter tree, identically initialised: a checkpoint of either path loads in the other
    assert jax.tree.structure(p_plain) == jax.tree.structure(p_fused)
    for x, y in zip(jax.tree.leaves(p_plain), jax.tree.leaves(p_fused), strict=True):
        np.testing.assert_array_equal(x, y)
    params = _perturbed(p_plain, jax.random.key(6), jnp.float32)

    def loss(net):
        return lambda p, o: jnp.sum(jnp.sin(net.apply(p, o, act, jax.lax.stop_gradient(anchor))))

    q_plain, q_fused = plain.apply(params, obs, act, anchor), fused.apply(params, obs, act, anchor)
    assert q_fused.shape == (2, 9)
    np.testing.assert_allclose(q_fused, q_plain, rtol=1e-5, atol=1e-5)
    g_plain = jax.grad(loss(plain), argnums=(0, 1))(params, obs)
    g_fused = jax.grad(loss(fused), argnums=(0, 1))(params, obs)
    assert _max_rel(g_fused, g_plain) < 1e-4


def _residual_shapes(fn, *args):
    """Shapes of the arrays the VJP of ``fn`` at ``args`` keeps for its backward pass."""
    _, vjp_fn = jax.vjp(fn, *args)
    return [tuple(x.shape) for x in jax.tree.leaves(vjp_fn) if hasattr(x, "shape")]


def test_residuals_hold_no_row_by_n_tensor():
    r, k, t, d = 5, 6, 3, 4  # N = 12, unlike 2, R, K, T and d
    n = t * d
    ops = _head_operands(jax.random.key(7), r, k, t, d, jnp.float32)

    def row_by_n(shapes):
        return [s for s in shapes if n in s and r in s]

    fused = _residual_shapes(lambda *a: fused_bilinear_head(*a, d, LN_EPS), *ops)
    plain = _residual_shapes(lambda *a: _plain_head(*a, d, LN_EPS), *ops)
    assert row_by_n(plain), "the check must see the unfused path's [rows, N] residuals"
    assert not row_by_n(fused), f"fused head keeps a [rows, N] residual: {fused}"
    # what does carry N is the parameters only: kernel [2, K, N] and bias, scale, beta [2, N]
    assert sorted(s for s in fused if n in s) == sorted([(2, k, n), (2, n), (2, n), (2, n)])


def test_gradient_reduces_no_wide_tensor_but_the_forward_segment_product():
    """The only reduction of an [R, N]-sized tensor in the gradient is the forward's segment product (along
    the rows). LayerNorm's per-row backward terms come from [R, T] quantities, and the column sums for dγ,
    dβ and db come out of the GEMM [ρh | ρ | 1]ᵀ e, so no reduction sums a wide tensor over its rows."""
    r, k, t, d = 5, 6, 3, 4
    ops = _head_operands(jax.random.key(3), r, k, t, d, jnp.float32)
    w = jax.random.normal(jax.random.key(4), (r, t))
    grad = jax.make_jaxpr(jax.grad(_loss(lambda *a: fused_bilinear_head(*a, d, LN_EPS), w), argnums=(0, 1, 2, 3, 4)))

    def wide(eqn):
        shape = eqn.invars[0].aval.shape
        return r in shape and (t * d in shape or (t in shape and d in shape))

    reductions = [e for e in jaxpr_eqns(grad(*ops).jaxpr, "reduce_sum") if wide(e)]
    assert len(reductions) == 1, [(e.invars[0].aval.shape, e.params["axes"]) for e in reductions]
    shape, axes = reductions[0].invars[0].aval.shape, reductions[0].params["axes"]
    assert shape.index(r) not in axes  # along the rows: the segment product


def test_fused_head_rejects_no_layernorm_and_bf16_parameters():
    with pytest.raises(ValueError, match="fused_head"):
        NetConfig(cocoa=True, tr_layernorm=False, fused_head=True)
    ops = [x.astype(jnp.bfloat16) for x in _head_operands(jax.random.key(8), 3, 4, 2, 3, jnp.float32)]
    with pytest.raises(ValueError, match="fused_head"):
        fused_bilinear_head(*ops, 3, LN_EPS)  # bf16 activations are fine, bf16 parameters are not
    u = jnp.ones((3, 4))
    with pytest.raises(ValueError, match="fused_head"):
        BilinearBlock((5, 2), 3, layernorm=False, fused_head=True).init(jax.random.key(0), u, u)


def _bf16_dots(fn, *args):
    """(bf16-operand dots, other dots) in the jaxpr of ``jax.grad`` of ``fn`` (custom_vjp bodies included)."""
    dots = jaxpr_dots(jax.make_jaxpr(jax.grad(fn, argnums=tuple(range(len(args)))))(*args).jaxpr)
    low = [e for e in dots if all(v.aval.dtype == jnp.bfloat16 for v in e.invars)]
    return low, [e for e in dots if e not in low]


# slow: the opt-in bf16 head; the float32 and float64 checks of the fused head stay in the suite
@pytest.mark.slow
def test_bf16_head_gemms_take_bf16_operands_and_match_float64():
    """bf16 activations, float32 parameters at K = T = 256, d = 32 (N = 8192), R = 64.

    Known answer: the head in float64 from the same bf16-rounded h and kernel. The GEMMs write y and the
    backward's dy in bf16 (relative rounding 2⁻⁹), which LayerNorm and the sums carry to z and the
    gradients at ~1e-3 of each leaf's largest entry; 2e-2 leaves margin and still catches a wrong term.
    The plain bf16 block (LayerNorm in bf16) is measured the same way: the fused head is no less exact.
    """
    r, k, t, d = 64, 256, 256, 32
    ops = list(_head_operands(jax.random.key(9), r, k, t, d, jnp.float32))
    ops[0] = ops[0].astype(jnp.bfloat16)
    w = jax.random.normal(jax.random.key(10), (r, t), jnp.float32)
    fused = _loss(lambda *a: fused_bilinear_head(*a, d, LN_EPS), w)
    low, other = _bf16_dots(fused, *ops)
    assert len(low) == 4  # y, y again in the backward, [ρh | ρ | 1]ᵀ e and e (W∘γ)ᵀ: the [rows, N] GEMMs
    assert all(max(v.aval.shape[-2] for v in e.invars if v.aval.ndim > 1) <= k for e in other)  # stats only
    errors = {}
    for name, head in (("fused", fused_bilinear_head), ("plain", _plain_bf16_head)):
        apply = functools.partial(lambda head, *a: head(*a, d, LN_EPS), head)
        z = jax.jit(apply)(*ops)
        g = jax.jit(jax.grad(_loss(apply, w), argnums=tuple(range(5))))(*ops)
        assert z.dtype == jnp.float32 and g[0].dtype == jnp.bfloat16 and g[1].dtype == jnp.float32
        with jax.enable_x64(True):
            ref_ops = [x.astype(jnp.float64) for x in (ops[0], ops[1].astype(jnp.bfloat16), *ops[2:])]
            w64 = w.astype(jnp.float64)
            z_ref = _plain_head(*ref_ops, d, LN_EPS)
            g_ref = jax.grad(_loss(lambda *a: _plain_head(*a, d, LN_EPS), w64), argnums=tuple(range(5)))(*ref_ops)
            errors[name] = (
                _max_rel(z.astype(jnp.float64), z_ref),
                _max_rel([x.astype(jnp.float64) for x in g], list(g_ref)),
            )
    (err_z, err_g), (plain_z, plain_g) = errors["fused"], errors["plain"]
    assert err_z < 2e-2 and err_g < 2e-2, errors
    assert err_z <= 1.5 * plain_z and err_g <= 1.5 * plain_g, errors


@pytest.mark.slow  # an option off by default; its compiles are the suite's longest of this file
def test_remat_head_same_values_and_no_row_by_n_residual():
    """remat_head: one parameter tree, the same outputs and gradients, and the backward keeps no
    [rows, T·d] tensor of f or g (it recomputes them)."""
    kw = dict(cocoa=True, hidden_dims=(16,), tr_hidden_dims=(8, 6), embedding_dim=5)  # N = 30, rows 9
    plain, remat = (make_critic(NetConfig(**kw, remat_head=f), num_critics=2) for f in (False, True))
    ks = jax.random.split(jax.random.key(9), 4)
    obs, anchor, act = (
        jax.random.normal(ks[0], (9, 4)),
        jax.random.normal(ks[1], (9, 4)),
        jax.random.normal(ks[2], (9, 3)),
    )
    p_plain, p_remat = plain.init(ks[3], obs, act, anchor), remat.init(ks[3], obs, act, anchor)
    assert jax.tree.structure(p_plain) == jax.tree.structure(p_remat)
    for x, y in zip(jax.tree.leaves(p_plain), jax.tree.leaves(p_remat), strict=True):
        np.testing.assert_array_equal(x, y)
    params = _perturbed(p_plain, jax.random.key(10), jnp.float32)
    np.testing.assert_array_equal(remat.apply(params, obs, act, anchor), plain.apply(params, obs, act, anchor))

    def loss(net):
        return lambda p: jnp.sum(jnp.sin(net.apply(p, obs, act, anchor)))

    np.testing.assert_allclose(
        jax.flatten_util.ravel_pytree(jax.grad(loss(remat))(params))[0],
        jax.flatten_util.ravel_pytree(jax.grad(loss(plain))(params))[0],
        rtol=1e-6,
        atol=1e-7,
    )

    def wide(net):
        return [s for s in _residual_shapes(lambda p: net.apply(p, obs, act, anchor), params) if 30 in s and 9 in s]

    assert wide(plain), "the check must see the plain path's [rows, N] residuals"
    assert not wide(remat), wide(remat)
    with pytest.raises(ValueError, match="remat_head"):
        NetConfig(cocoa=True, fused_head=True, remat_head=True)
