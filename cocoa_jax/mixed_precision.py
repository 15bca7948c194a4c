"""A matmul whose forward and backward both run on low-precision operands, with float32 weight gradients.

With ``compute_dtype=bfloat16`` a plain ``jnp.matmul(x_bf16, w_bf16, preferred_element_type=float32)``
gives a float32 output, so every cotangent reaching a dot in the backward is float32 and two of a
Linear's three GEMMs (dx = dy·Wᵀ, dW = xᵀ·dy) run as float32 × bfloat16, i.e. at TF32 speed on float32
bytes: about two thirds of CQL+COCOA's FLOPs. :func:`low_precision_matmul` keeps the output, and so the
cotangents, in the compute dtype (the GEMM still accumulates in float32 on the tensor cores) and returns
the kernel's gradient as a float32 GEMM output, so the parameters and the optimiser state never see a
bf16-rounded gradient (Micikevicius et al., "Mixed Precision Training", ICLR 2018, §3.1).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

Array = jax.Array


@functools.partial(jax.custom_vjp, nondiff_argnums=(2,))
def low_precision_matmul(x: Array, kernel: Array, dtype) -> Array:
    """``x @ kernel`` with both operands and the output in ``dtype`` (``x``: [..., K] already in ``dtype``;
    ``kernel``: [K, N] float32 parameters, cast here). Backward: dx = dy·Wᵀ in ``dtype``, dW = xᵀ·dy
    accumulated and returned in float32."""
    return jnp.matmul(x, kernel.astype(dtype))


def _fwd(x, kernel, dtype):
    k = kernel.astype(dtype)
    return jnp.matmul(x, k), (x, k)


def _bwd(dtype, residuals, dy):
    x, k = residuals
    dy = dy.astype(dtype)
    dx = jnp.matmul(dy, k.T)
    rows_x, rows_dy = x.reshape(-1, x.shape[-1]), dy.reshape(-1, dy.shape[-1])
    dk = jax.lax.dot_general(rows_x, rows_dy, (((0,), (0,)), ((), ())), preferred_element_type=jnp.float32)
    return dx.astype(x.dtype), dk


low_precision_matmul.defvjp(_fwd, _bwd)
