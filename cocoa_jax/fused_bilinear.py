"""Fused head of the bilinear block: last f/g Linear, LayerNorm over its N = T·d outputs, segment product.

Per net (f, g) and row: y = h W + b (h K-wide, W K×N), ŷ = γ∘(y − μ)ρ + β with ρ = (var + ε)^-½, and
z_t = Σ_{k<d} f̂_{t·d+k} ĝ_{t·d+k}. The LayerNorm statistics come from the K-wide input through the identity

    μ = h·w̄ + b̄,   var = hᵀGh + 2hᵀc + s,

with w̄ = W1/N, b̄ = mean(b), W_c = W − w̄1ᵀ, b_c = b − b̄, G = W_cW_cᵀ/N, c = W_cb_c/N, s = |b_c|²/N. Centring W
first keeps the variance free of the E[y²] − μ² cancellation. The custom VJP keeps only per-row quantities
(h, μ, ρ) and the parameters as residuals and recomputes y in the backward, so no [rows, N] tensor is stored
between the passes. The backward is the closed form of LayerNorm's VJP composed with the segment product,
dŷ_f = dz_N∘ĝ, dx̂ = γ∘dŷ, dy = ρ(dx̂ − mean(dx̂) − x̂·mean(dx̂∘x̂)), dh = dy Wᵀ, dW = hᵀdy, db = Σ_r dy,
rearranged so that the sums over the rows come out of GEMMs (:func:`_bwd`): reductions of [rows, N]
tensors were most of the profiled update's time, and a GEMM sums over the rows on the tensor cores.

Arrays are stacked over the two nets (axis 0: 0 = f, 1 = g), as the block stores its parameters.

With bfloat16 activations (``compute_dtype=bfloat16``) the [rows, N] GEMMs (y, and in the backward y again,
[ρh | ρ | 1]ᵀ e and e (W∘γ)ᵀ) take bf16 operands: the kernel is rounded to bf16 once, y and e are bf16, the
backward's GEMMs accumulate into float32; the statistics, LayerNorm, product and the parameter gradients
are float32, with G, c, w̄ built from the same bf16-rounded kernel the GEMM uses, so that μ and var are
those of the y it computes.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp

Array = jax.Array

SUPPORTED_DTYPES = (jnp.dtype(jnp.float32), jnp.dtype(jnp.float64))


def head_dtype(*arrays: Array) -> jnp.dtype:
    """The math dtype of the head's parameters and statistics; float32 or float64 only."""
    dt = jnp.dtype(jnp.result_type(*arrays))
    if dt not in SUPPORTED_DTYPES:
        raise ValueError(f"NetConfig.fused_head=True keeps its parameters in float32 (or float64), got dtype {dt}")
    return dt


def _centred(kernel: Array, bias: Array):
    """w̄ [2, K], W_c = W − w̄1ᵀ [2, K, N], b_c = b − b̄ [2, N], G = W_cW_cᵀ/N [2, K, K], c = W_cb_c/N [2, K] and
    s = |b_c|²/N [2]: with them y − μ = hW_c + b_c and var = hᵀGh + 2hᵀc + s, row by row."""
    n = kernel.shape[-1]
    w_bar = kernel.mean(-1)
    w_c = kernel - w_bar[..., None]
    b_c = bias - bias.mean(-1)[..., None]
    gram = jnp.einsum("skn,sjn->skj", w_c, w_c) / n
    c = jnp.einsum("skn,sn->sk", w_c, b_c) / n
    s = jnp.sum(b_c * b_c, axis=-1) / n
    return w_bar, w_c, b_c, gram, c, s


def ln_stats(h: Array, kernel: Array, bias: Array, eps: float) -> tuple[Array, Array]:
    """(μ, ρ) of LayerNorm over y = h W + b, from h [2, R, K], W [2, K, N], b [2, N]; each [2, R]."""
    w_bar, _, _, gram, c, s = _centred(kernel, bias)
    mu = jnp.einsum("srk,sk->sr", h, w_bar) + bias.mean(-1)[:, None]
    quad = jnp.sum(jnp.einsum("srk,skj->srj", h, gram) * h, axis=-1)
    var = quad + 2.0 * jnp.einsum("srk,sk->sr", h, c) + s[:, None]
    # The form is PSD ([h, 1] against [W_c; b_c]); the clamp only guards against rounding below zero.
    rho = jax.lax.rsqrt(jnp.maximum(var, 0.0) + eps)
    return mu, rho


def _normalised(h, kernel, bias, mu, rho, d):
    """x̂ = (h W + b − μ)ρ as [2, R, T, d] (the N-wide columns as T segments of d): the one N-wide quantity
    both passes form (never a residual). The GEMM runs in h's dtype (``kernel`` already in it); the rest
    in the statistics' dtype."""
    y = jnp.matmul(h, kernel).astype(mu.dtype) + bias[:, None, :]
    xhat = (y - mu[..., None]) * rho[..., None]
    return xhat.reshape(*xhat.shape[:-1], -1, d)


def _segments(v: Array, d: int) -> Array:
    """[..., T·d] -> [..., T, d]."""
    return v.reshape(*v.shape[:-1], -1, d)


def _linear_in_xhat(h, kernel, bias, mu, rho, c, d):
    """Σ_{n∈t} c_n x̂_{r,n} for each row r and segment t, [2, R, T], without forming x̂: with x̂ = (hW + b − μ)ρ
    it is ρ(h·(W S_c) + b S_c − μ 1 S_c), where S_c sums the c-weighted columns of each segment; one
    [R, K] × [K, T] GEMM per net. ``c`` [2, N] (row s weights net s's x̂)."""
    w_c = _segments(kernel.astype(mu.dtype) * c[:, None, :], d).sum(-1)  # [2, K, T]
    b_c = _segments(bias * c, d).sum(-1)  # [2, T]
    one_c = _segments(c, d).sum(-1)  # [2, T]
    hw = jnp.einsum("srk,skt->srt", h.astype(mu.dtype), w_c)
    return rho[..., None] * (hw + b_c[:, None, :] - mu[..., None] * one_c[:, None, :])


def _fwd(h, kernel, bias, scale, beta, d, eps):
    k_gemm = kernel.astype(h.dtype)  # rounded once; the statistics use the same values
    mu, rho = ln_stats(h.astype(bias.dtype), k_gemm.astype(bias.dtype), bias, eps)
    xhat = _normalised(h, k_gemm, bias, mu, rho, d)
    fg = _segments(scale, d)[:, None] * xhat + _segments(beta, d)[:, None]
    z = jnp.sum(fg[0] * fg[1], axis=-1)
    return z, (h, kernel, bias, scale, beta, mu, rho, z)


def _row_terms(h, k_gemm, bias, scale, beta, mu, rho, z, dz, d):
    """LayerNorm's per-row backward terms a1 = mean_n(dx̂), a2 = mean_n(dx̂∘x̂) of both nets, [2, R, 1, 1],
    from [R, T] quantities only (no pass over the N-wide tensors). With dx̂_f = γ_f∘dz_N∘ĝ:
    N·a1_f = Σ_t dz_t P_f,t, P_f,t = Σ_{n∈t} γ_f ĝ = Σ_{n∈t} γ_fγ_g x̂_g + Σ_{n∈t} γ_fβ_g, and
    N·a2_f = Σ_t dz_t Q_f,t, Q_f,t = Σ_{n∈t} γ_f x̂_f ĝ = z_t − Σ_{n∈t} β_fγ_g x̂_g − Σ_{n∈t} β_fβ_g
    (z = Σ f̂ĝ with f̂ = γ_f x̂_f + β_f); the g-net's by symmetry."""
    n = scale.shape[-1]
    other = lambda v: v[::-1]  # noqa: E731  # row s of the result weights the other net's x̂
    # Σ_{n∈t} c x̂ of the *other* net: the f row needs g's x̂ and the g row f's, so the weights are built for
    # the other net and the result flipped back.
    lin_other = lambda c: other(_linear_in_xhat(h, k_gemm, bias, mu, rho, other(c), d))  # noqa: E731
    seg = lambda v: _segments(v, d).sum(-1)[:, None, :]  # noqa: E731  # [2, 1, T]
    p = lin_other(scale * other(scale)) + seg(scale * other(beta))
    q = z[None] - lin_other(beta * other(scale)) - seg(beta * other(beta))
    a1 = jnp.sum(dz[None] * p, axis=-1) / n
    a2 = jnp.sum(dz[None] * q, axis=-1) / n
    return a1[..., None, None], a2[..., None, None]


def segment_cotangent(h, k_gemm, bias, scale, beta, mu, rho, dz, d) -> Array:
    """e [2, R, N] in h's dtype: e_f = dz_N∘ĝ and e_g = dz_N∘f̂ (the cotangents of f̂ and ĝ; dz_N is dz [R, T]
    spread over each segment), from y recomputed (``k_gemm``: the kernel in h's dtype). The backward's one
    elementwise pass over the N-wide tensors."""
    fg = _segments(scale, d)[:, None] * _normalised(h, k_gemm, bias, mu, rho, d) + _segments(beta, d)[:, None]
    return (dz[None, ..., None] * fg[::-1]).reshape(*h.shape[:2], -1).astype(h.dtype)


def _bwd(d, eps, res, dz):
    del eps  # only through ρ, which is saved
    h, kernel, bias, scale, beta, mu, rho, _ = res
    return grads_from_cotangent(
        d, res, dz, segment_cotangent(h, kernel.astype(h.dtype), bias, scale, beta, mu, rho, dz, d)
    )


def grads_from_cotangent(d, res, dz, e):
    """The gradients of (h, kernel, bias, scale, beta) from the forward's residuals ``res``, dz and e =
    :func:`segment_cotangent`: three GEMMs per net, with no reduction over an N-wide tensor. With
    x̂ = ρ(hW_c + b_c) and dy = ρ(γ∘e − a1 − a2 x̂) (a1, a2 from :func:`_row_terms`), every gradient follows
    from E = [ρh | ρ | 1]ᵀ e ([K + 2, N], one GEMM) and the GEMM e (W∘γ)ᵀ:

        dβ = 1ᵀe,   dγ = Σ_k W_c∘(ρh)ᵀe + b_c∘ρᵀe,   dW = γ∘(ρh)ᵀe − hᵀ(ρa1)1ᵀ − (hᵀDh)W_c − (hᵀD1)b_cᵀ,
        db = γ∘ρᵀe − Σρa1 − (1ᵀDh)W_c − (1ᵀD1)b_c,   dh = ρ∘(e(W∘γ)ᵀ) − ρa1(Nw̄)ᵀ − Dh·NG − D·Nc,

    D = diag(ρ²a2); the rest are [R, K] and [K, K] products."""
    h, kernel, bias, scale, beta, mu, rho, z = res
    dt, n = mu.dtype, kernel.shape[-1]
    k_gemm = kernel.astype(h.dtype)
    a1, a2 = _row_terms(h, k_gemm, bias, scale, beta, mu, rho, z, dz, d)
    hf = h.astype(dt)
    aug = jnp.concatenate([rho[..., None] * hf, rho[..., None], jnp.ones_like(rho)[..., None]], -1)
    big = jnp.matmul(jnp.swapaxes(aug.astype(h.dtype), -1, -2), e, preferred_element_type=dt)
    e_h, e_rho, e_one = big[:, :-2], big[:, -2], big[:, -1]
    w_bar, w_c, b_c, gram, c, _ = _centred(k_gemm.astype(dt), bias)
    pa1, da = rho * a1[..., 0, 0], rho * rho * a2[..., 0, 0]  # [2, R]
    hdh = jnp.einsum("srk,sr,srj->skj", hf, da, hf)
    h_a1, h_d1 = jnp.einsum("srk,sr->sk", hf, pa1), jnp.einsum("srk,sr->sk", hf, da)
    d_scale = jnp.sum(w_c * e_h, axis=1) + b_c * e_rho
    d_kernel = scale[:, None] * e_h - h_a1[..., None] - jnp.matmul(hdh, w_c) - h_d1[..., None] * b_c[:, None]
    d_bias = scale * e_rho - pa1.sum(-1)[:, None] - jnp.einsum("sk,skn->sn", h_d1, w_c) - da.sum(-1)[:, None] * b_c
    w_scaled = (k_gemm.astype(dt) * scale[:, None]).astype(h.dtype)
    dh = rho[..., None] * jnp.matmul(e, jnp.swapaxes(w_scaled, -1, -2), preferred_element_type=dt)
    dh = (
        dh
        - pa1[..., None] * (n * w_bar)[:, None]
        - da[..., None] * n * (jnp.einsum("srk,skj->srj", hf, gram) + c[:, None])
    )
    grads = (dh, d_kernel, d_bias, d_scale, e_one)
    return tuple(g.astype(p.dtype) for g, p in zip(grads, (h, kernel, bias, scale, beta), strict=True))


def _head_primal(h, kernel, bias, scale, beta, d, eps) -> Array:
    return _fwd(h, kernel, bias, scale, beta, d, eps)[0]


_head = jax.custom_vjp(_head_primal, nondiff_argnums=(5, 6))
_head.defvjp(_fwd, _bwd)


def fused_bilinear_head(h: Array, kernel: Array, bias: Array, scale: Array, beta: Array, d: int, eps: float) -> Array:
    """z [*batch, T] from stacked last hidden activations h [2, *batch, K] and the stacked parameters of the
    last Linear (kernel [2, K, N], bias [2, N]) and its LayerNorm (scale, beta [2, N]); N = T·d.

    Equals the unfused Linear -> LayerNorm(ε) -> Σ_k f̂_{t,k} ĝ_{t,k}. The parameters' common dtype (float32
    or float64; ValueError otherwise) is the math dtype and z's; the GEMMs run in h's, which may also be
    bfloat16 (mixed precision, see the module docstring).
    """
    return apply_head(_head, "fused_bilinear_head", h, kernel, bias, scale, beta, d, eps)


def apply_head(head, name: str, h: Array, kernel: Array, bias: Array, scale: Array, beta: Array, d: int, eps: float):
    """``head`` (a custom-VJP head on rows: h [2, R, K] in the GEMM dtype, parameters in the math dtype) on
    :func:`fused_bilinear_head`'s arguments: checks their shapes (ValueError naming ``name``), flattens the
    batch to rows, casts, and gives z back as [*batch, T]."""
    n = kernel.shape[-1]
    if h.shape[0] != 2 or kernel.shape[0] != 2 or n % d:
        raise ValueError(
            f"{name} needs stacked f/g operands and N % d == 0, got h {h.shape}, kernel {kernel.shape}, d={d}"
        )
    dt = head_dtype(kernel, bias, scale, beta)
    gemm = jnp.dtype(h.dtype) if jnp.dtype(h.dtype) == jnp.bfloat16 else dt
    batch = h.shape[1:-1]
    rows = h.reshape(2, math.prod(batch), h.shape[-1]).astype(gemm)
    z = head(rows, kernel.astype(dt), bias.astype(dt), scale.astype(dt), beta.astype(dt), d, float(eps))
    return z.reshape(*batch, n // d)
