"""The low-precision matmul of bf16 trunks: bf16 operands in all three GEMMs of a Linear, float32 weight
gradients, and values equal to the same products computed in float64 from the bf16-rounded operands."""

import jax
import jax.numpy as jnp
import numpy as np

from cocoa_jax import networks as N
from cocoa_jax.mixed_precision import low_precision_matmul
from tests.helpers import jaxpr_dots

BF16 = jnp.dtype(jnp.bfloat16)


def test_all_three_gemms_of_a_bf16_linear_take_bf16_operands():
    layer = N.Linear(64, dtype=jnp.bfloat16)
    x = jax.random.normal(jax.random.key(0), (2, 5, 32), jnp.bfloat16)
    params = layer.init(jax.random.key(1), x)
    loss = lambda p, x: layer.apply(p, x).astype(jnp.float32).sum()
    dots = jaxpr_dots(jax.make_jaxpr(jax.grad(loss, argnums=(0, 1)))(params, x).jaxpr)
    assert len(dots) == 3  # y = xW, dx = dy Wᵀ, dW = xᵀ dy
    for eqn in dots:
        assert [v.aval.dtype for v in eqn.invars] == [BF16, BF16], eqn
    assert sorted(str(eqn.outvars[0].aval.dtype) for eqn in dots) == ["bfloat16", "bfloat16", "float32"]
    g = jax.grad(loss)(params, x)
    assert {x.dtype for x in jax.tree.leaves(g)} == {jnp.dtype(jnp.float32)}


def test_values_are_the_bf16_operands_products():
    """Forward, dx and dW against float64 products of the bf16-rounded operands: within one bf16 rounding
    of the output for y and dx, within float32 accumulation for dW (it is never rounded to bf16)."""
    kx, kw, kd = jax.random.split(jax.random.key(2), 3)
    x = jax.random.normal(kx, (3, 7, 48), jnp.float32).astype(jnp.bfloat16)
    w = jax.random.normal(kw, (48, 40), jnp.float32) / 7
    dy = jax.random.normal(kd, (3, 7, 40), jnp.float32).astype(jnp.bfloat16)
    y, vjp = jax.vjp(lambda x, w: low_precision_matmul(x, w, BF16), x, w)
    dx, dw = vjp(dy)
    assert y.dtype == BF16 and dx.dtype == BF16 and dw.dtype == jnp.float32
    x64, w64, dy64 = (np.asarray(a, np.float64) for a in (x, w.astype(jnp.bfloat16), dy))
    ref_y, ref_dx = x64 @ w64, dy64 @ w64.T
    ref_dw = np.einsum("rtk,rtn->kn", x64, dy64)
    np.testing.assert_allclose(np.asarray(y, np.float64), ref_y, rtol=2**-8, atol=2**-8 * np.abs(ref_y).max())
    np.testing.assert_allclose(np.asarray(dx, np.float64), ref_dx, rtol=2**-8, atol=2**-8 * np.abs(ref_dx).max())
    np.testing.assert_allclose(np.asarray(dw), ref_dw, rtol=1e-5, atol=1e-5 * np.abs(ref_dw).max())


def test_float32_linear_is_untouched():
    layer = N.Linear(8)
    x = jax.random.normal(jax.random.key(3), (4, 6))
    params = layer.init(jax.random.key(4), x)
    p = params["params"]
    np.testing.assert_array_equal(layer.apply(params, x), x @ p["kernel"] + p["bias"])
