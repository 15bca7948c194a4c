"""The fused bilinear head's N-wide passes as Pallas Mosaic GPU kernels (Hopper): no [rows, N] y in HBM.

:mod:`cocoa_jax.fused_bilinear` computes z_t = Σ_{n∈t} f̂_n ĝ_n with XLA, which writes y = hW + b ([rows, N]
per net) to HBM and reads it back for the LayerNorm, the product and the segment sums; that traffic bounds
the head. Here one kernel forms y_f and y_g tile by tile on the tensor cores (wgmma, float32 accumulation,
operands in h's dtype: bfloat16, or float32 as TF32), applies the LayerNorm with the per-row (μ, ρ) that
:func:`~cocoa_jax.fused_bilinear.ln_stats` gets from the K-wide input, multiplies f̂∘ĝ and sums each d-wide
segment in registers; only z [rows, T] is stored.

Layout (one CTA = ``compute_wgs`` warpgroups of 64 rows each plus one warpgroup that only issues TMA
copies, ``emit_pipeline_warp_specialized``):

* h of the CTA's rows, both nets, stays in SMEM for the whole kernel in K-chunks of one swizzle width:
  a row block reads h from HBM once.
* The CTA walks the column tiles of its share of N. Per tile a pipeline over the K-chunks streams Wᵀ_f
  and Wᵀ_g chunks ([tn, tk], K-major: float32 wgmma takes only K-major operands, so the kernel gets
  stacked Wᵀ [2, N, K] for every dtype) while the compute warpgroups accumulate [64, tn] tiles of y_f
  and y_g in registers. The tiles' pipelines are chained (START, STEADY…, STOP), so the TMA warpgroup
  fetches the next tile's chunks during the current tile's epilogue.
* After the last chunk: f̂ = (y + b − μ)ρ·γ + β per net, with (μ, ρ) per row and (b, γ, β) per column
  staged in SMEM by TMA (Mosaic GPU loads vectors into the accumulator's layout only from SMEM); then
  the product, the tn/d segment sums, and a TMA store of the [tn/d, 64] block of zᵀ (stored transposed:
  a [64, tn/d] float32 box is narrower than TMA's 16-byte minimum).

Tile sizes (:func:`tiles`) follow the register file and the 227 KiB of SMEM: two [64, tn] float32
accumulators per compute warpgroup (tn = 128: 128 registers a thread), the resident h (2 nets × rows ×
K), and the most W stages that fit and divide the K-chunks (chained pipelines need whole rounds).
bfloat16 at K = 256 gets 2 compute warpgroups (128 rows: each W chunk fetched from L2 serves 128 rows);
float32, twice the bytes of h, fits one. Where the row blocks alone would leave SMs idle, N is split
across CTAs too.

The backward recomputes y in the same kernel (``cotangent``), which writes only e = dz_N∘ĝ and dz_N∘f̂, the
N-wide input of the backward's GEMMs (:func:`cocoa_jax.fused_bilinear.grads_from_cotangent`, XLA), from
the same residuals as the jnp head's.
Mosaic GPU targets NVIDIA Hopper; on the CPU the kernel runs under ``plgpu.force_gpu_interpret_mode()``
(the tests) and lowers for CUDA without a GPU (``jax.jit(f).trace(...).lower(lowering_platforms=("cuda",))``).
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable

import jax
import jax.experimental.pallas as pl
import jax.experimental.pallas.mosaic_gpu as plgpu
import jax.numpy as jnp
from jax import lax

from cocoa_jax import fused_bilinear as fb

Array = jax.Array

ROWS_PER_WG = 64  # wgmma's M granule: one warpgroup owns 64 rows
SMEM_BUDGET = 220 * 1024  # of the 227 KiB a Hopper CTA may use; the rest for barriers and reductions
NUM_SMS = 132  # H100 and H200 SXM: the column split aims to fill them
_MAX_WGS = 2
_TN_CHOICES = (128, 64, 32, 16, 8)  # ≤ 128: two [64, tn] float32 accumulators fit a warpgroup's registers


@dataclasses.dataclass(frozen=True)
class Tiles:
    """Static tiling of the kernel: ``compute_wgs`` × 64 rows by ``tn`` columns per tile, K in ``tk`` chunks
    (one swizzle width) over ``stages`` pipeline buffers, N split over ``n_split`` CTAs."""

    compute_wgs: int
    tn: int
    tk: int
    swizzle: int
    stages: int
    n_split: int

    @property
    def rows(self) -> int:
        return self.compute_wgs * ROWS_PER_WG


def _smem_bytes(k: int, itemsize: int, d: int, wgs: int, tn: int, tk: int, stages: int, cotangent: bool) -> int:
    h = 2 * wgs * ROWS_PER_WG * k * itemsize
    w = stages * 2 * tn * tk * itemsize
    # per warpgroup: μ, ρ rows; b, γ, β columns; then z's two [tn/d, 64] slots, or dz [tn/d, 64] and e [2, 64, tn]
    out = (
        (tn // d) * ROWS_PER_WG * 4 + 2 * ROWS_PER_WG * tn * itemsize if cotangent else 2 * (tn // d) * ROWS_PER_WG * 4
    )
    return h + w + wgs * ((4 * ROWS_PER_WG + 6 * tn) * 4 + out)


def tiles(r: int, k: int, n: int, d: int, dtype, num_sms: int = NUM_SMS, cotangent: bool = False) -> Tiles:
    """Tiles for rows ``r``, width ``k`` → ``n``, segments of ``d``, GEMM dtype ``dtype``: the most compute
    warpgroups (rows per W chunk), then the widest column tile, then the most W stages that fit Hopper's
    SMEM, the stage count dividing the K-chunks (chained pipelines need whole rounds); and the column
    split that brings the CTAs closest to ``num_sms`` without exceeding it. ``cotangent``: the tiles of
    :func:`segment_cotangent`, which stages e tiles in SMEM too. ValueError when nothing fits (K too
    wide for h to stay resident) or d tiles no admissible column width."""
    itemsize = jnp.dtype(dtype).itemsize
    swizzle = plgpu.find_swizzle(k * itemsize * 8)
    tk = swizzle // itemsize
    widths = [t for t in _TN_CHOICES if n % t == 0 and t % d == 0]
    if k % tk or not widths:
        raise ValueError(f"no Mosaic GPU tiling for K={k}, N={n}, d={d} ({jnp.dtype(dtype).name})")
    nk = k // tk
    for wgs in range(_MAX_WGS, 0, -1):
        for tn in widths:
            for stages in (s for s in (4, 3, 2, 1) if nk % s == 0):
                if _smem_bytes(k, itemsize, d, wgs, tn, tk, stages, cotangent) <= SMEM_BUDGET:
                    blocks, col_tiles = -(-r // (wgs * ROWS_PER_WG)), n // tn
                    fits = [s for s in range(1, col_tiles + 1) if col_tiles % s == 0 and blocks * s <= num_sms]
                    return Tiles(wgs, tn, tk, swizzle, stages, max(fits, default=1))
    raise ValueError(f"K={k} is too wide for h to stay in SMEM ({jnp.dtype(dtype).name})")


def _smem_transforms(tile_cols: int, swizzle: int) -> tuple:
    """SMEM layout of a TMA / wgmma operand: (8, tile_cols) tiles, swizzled (pyright reads these classes
    as abstract: jax's stubs leave ``transform_array`` unimplemented on the base)."""
    tiling = plgpu.TilingTransform((8, tile_cols))  # pyright: ignore[reportAbstractUsage]
    return tiling, plgpu.SwizzleTransform(swizzle)  # pyright: ignore[reportAbstractUsage]


def _layer_normed(y_f: Array, y_g: Array, stats_ref, col_ref) -> tuple[Array, Array]:
    """f̂, ĝ of one [64, tn] tile from y_f, y_g, the rows' (μ_f, ρ_f, μ_g, ρ_g) (``stats_ref`` [4, 64]) and
    the columns' (b, γ, β) of f then g (``col_ref`` [6, tn])."""
    tm, tn = y_f.shape
    row = lambda i: lax.broadcast_in_dim(
        plgpu.load(stats_ref.at[i], layout=plgpu.Layout.WGMMA.reduce(1)), (tm, tn), [0]
    )
    col = lambda i: lax.broadcast_in_dim(plgpu.load(col_ref.at[i], layout=plgpu.Layout.WGMMA.reduce(0)), (tm, tn), [1])
    f_hat = (y_f + col(0) - row(0)) * row(1) * col(1) + col(2)
    g_hat = (y_g + col(3) - row(2)) * row(3) * col(4) + col(5)
    return f_hat, g_hat


def _segment_sums(prod: Array, z_ref, d: int) -> None:
    """z_ref[s] = Σ_{c<d} prod[:, s·d + c]: the tile's tn/d segments ([tn/d, 64])."""
    for s in range(prod.shape[1] // d):
        z_ref[s] = jnp.sum(prod[:, s * d : (s + 1) * d], axis=1)


def _segments_spread(dz_ref, shape: tuple[int, ...], d: int) -> Array:
    """dz_N [64, tn]: each row's dz_s (``dz_ref`` [tn/d, 64]) over the d columns of segment s. Selects on
    a column iota: Mosaic GPU has no reshape from the rows' layout to the tile's."""
    col = plgpu.broadcasted_iota(jnp.int32, shape, 1, layout=plgpu.Layout.WGMMA)
    out = jnp.zeros(shape, jnp.float32)
    for s in range(shape[1] // d):
        dz_s = lax.broadcast_in_dim(plgpu.load(dz_ref.at[s], layout=plgpu.Layout.WGMMA.reduce(1)), shape, [0])
        out = jnp.where((col >= s * d) & (col < (s + 1) * d), dz_s, out)
    return out


def _kernel(h_ref, wt_ref, rows_ref, cols_ref, *io_refs, t: Tiles, d: int, cotangent: bool) -> None:
    """One CTA: rows [m·rows, (m+1)·rows) against columns [c·N/n_split, (c+1)·N/n_split). h_ref [2, R, K],
    wt_ref [2, N, K], rows_ref [4, R] (μ_f, ρ_f, μ_g, ρ_g), cols_ref [6, N] (b, γ, β of f, then of g).
    ``io_refs``: zt_ref [T, R] (zᵀ, out); or with ``cotangent`` dzt_ref [T, R] (dzᵀ, in) and e_ref
    [2, R, N] (out)."""
    k, n = h_ref.shape[-1], wt_ref.shape[1]
    nk, n_cta = k // t.tk, n // t.n_split
    n_tiles, ts = n_cta // t.tn, t.tn // d
    m_idx, c_idx, wg = lax.axis_index("m"), lax.axis_index("n"), lax.axis_index("wg")
    rows = pl.ds(m_idx * t.rows + wg * ROWS_PER_WG, ROWS_PER_WG)  # this compute warpgroup's rows
    transforms = _smem_transforms(t.tk, t.swizzle)
    spec = plgpu.BlockSpec((t.tn, t.tk), lambda kk: (0, kk), transforms=transforms)

    def pipeline(body, context, state=None):
        return plgpu.emit_pipeline_warp_specialized(
            body,
            grid=(nk,),
            memory_registers=40,
            in_specs=[spec, spec],
            wg_axis="wg",
            num_compute_wgs=t.compute_wgs,
            max_concurrent_steps=t.stages,
            compute_context=context,
            pipeline_state=state,
        )

    def w_tiles(j):
        cols = pl.ds(c_idx * n_cta + j * t.tn, t.tn)
        return wt_ref.at[0, cols], wt_ref.at[1, cols]

    ignore = lambda *_, **__: None  # the allocations do not depend on the bodies

    @functools.partial(
        pl.run_scoped,
        allocs=pipeline(ignore, ignore).get_allocations(*w_tiles(0)),
        h_smem=plgpu.SMEM((2, t.compute_wgs, nk, ROWS_PER_WG, t.tk), h_ref.dtype, transforms=transforms),
        stats=plgpu.SMEM((t.compute_wgs, 4, ROWS_PER_WG), jnp.float32),
        col=plgpu.SMEM((t.compute_wgs, 6, t.tn), jnp.float32),
        out=_out_scratch(t, ts, h_ref.dtype, cotangent),
        h_bar=plgpu.Barrier(num_arrivals=2 * nk + 1, num_barriers=t.compute_wgs),
        col_bar=plgpu.Barrier(num_arrivals=1 + cotangent, num_barriers=t.compute_wgs),
        collective_axes="wg",
    )
    def _scope(allocs, h_smem, stats, col, out, h_bar, col_bar):

        @pl.when(wg < t.compute_wgs)
        def _load_rows():
            for net in range(2):
                for kk in range(nk):
                    src = h_ref.at[net, rows, pl.ds(kk * t.tk, t.tk)]
                    plgpu.copy_gmem_to_smem(src, h_smem.at[net, wg, kk], h_bar.at[wg])
            plgpu.copy_gmem_to_smem(rows_ref.at[:, rows], stats.at[wg], h_bar.at[wg])
            plgpu.barrier_wait(h_bar.at[wg])

        def body(idx, w_f, w_g, carry):
            acc_f, acc_g = carry
            (kk,) = idx
            plgpu.wgmma(acc_f, h_smem.at[0, wg, kk], w_f.transpose((1, 0)))
            plgpu.wgmma(acc_g, h_smem.at[1, wg, kk], w_g.transpose((1, 0)))
            # The pipeline hands the W slot back to the TMA warpgroup when the body returns: wait for the
            # wgmmas reading it, or the next chunk's copy could overwrite operands still in use.
            plgpu.wgmma_wait(0)
            return carry

        def column_tile(j, state):
            first = c_idx * n_cta + j * t.tn

            def context(eval_pipeline):
                plgpu.copy_gmem_to_smem(cols_ref.at[:, pl.ds(first, t.tn)], col.at[wg], col_bar.at[wg])
                if cotangent:
                    plgpu.copy_gmem_to_smem(io_refs[0].at[pl.ds(first // d, ts), rows], out[0].at[wg], col_bar.at[wg])

                def accumulate(acc_f, acc_g):
                    eval_pipeline((acc_f, acc_g))
                    y_f, y_g = acc_f[...], acc_g[...]
                    plgpu.barrier_wait(col_bar.at[wg])
                    f_hat, g_hat = _layer_normed(y_f, y_g, stats.at[wg], col.at[wg])
                    if cotangent:
                        _store_cotangent(f_hat, g_hat, out[0].at[wg], out[1].at[wg], io_refs[1], rows, first, d)
                    else:
                        _store_z(f_hat * g_hat, out.at[wg, lax.rem(j, 2)], io_refs[0], rows, first, d)

                acc = plgpu.ACC((ROWS_PER_WG, t.tn), jnp.float32)  # pyright: ignore[reportPrivateImportUsage]
                pl.run_scoped(accumulate, acc, acc)

            pipeline(body, context, state)(*w_tiles(j), allocations=allocs)

        # Successive tiles' pipelines as one (START, STEADY…, STOP): the TMA warpgroup fetches the next
        # tile's first chunks while the compute warpgroups finish the current one.
        if n_tiles == 1:
            column_tile(0, None)
        else:
            column_tile(0, plgpu.PipelinePipeline.START)
            pl.loop(1, n_tiles - 1)(lambda j: column_tile(j, plgpu.PipelinePipeline.STEADY))
            column_tile(n_tiles - 1, plgpu.PipelinePipeline.STOP)

        @pl.when(wg < t.compute_wgs)
        def _drain():
            plgpu.wait_smem_to_gmem(0)


def _out_scratch(t: Tiles, ts: int, dtype, cotangent: bool):
    """SMEM of the epilogue: z's two [tn/d, 64] slots per warpgroup (a tile's z is written while the
    previous tile's store may still read the other), or dz [tn/d, 64] and the e tiles [2, 64, tn]."""
    if not cotangent:
        return plgpu.SMEM((t.compute_wgs, 2, ts, ROWS_PER_WG), jnp.float32)
    itemsize = jnp.dtype(dtype).itemsize
    swizzle = plgpu.find_swizzle(t.tn * itemsize * 8)
    e_transforms = _smem_transforms(swizzle // itemsize, swizzle)
    return (
        plgpu.SMEM((t.compute_wgs, ts, ROWS_PER_WG), jnp.float32),
        plgpu.SMEM((t.compute_wgs, 2, ROWS_PER_WG, t.tn), dtype, transforms=e_transforms),
    )


def _store_z(prod: Array, z_smem, zt_ref, rows, first, d: int) -> None:
    """The tile's segment sums of f̂∘ĝ into ``z_smem`` [tn/d, 64], then to zᵀ by TMA."""
    plgpu.wait_smem_to_gmem(1, wait_read_only=True)  # the store from this slot's last use has read it
    _segment_sums(prod, z_smem, d)
    plgpu.commit_smem()
    plgpu.copy_smem_to_gmem(z_smem, zt_ref.at[pl.ds(first // d, z_smem.shape[0]), rows])


def _store_cotangent(f_hat: Array, g_hat: Array, dz_smem, e_smem, e_ref, rows, first, d: int) -> None:
    """e_f = dz_N∘ĝ and e_g = dz_N∘f̂ (the cotangents of f̂ and ĝ) of the tile into ``e_smem`` [2, 64, tn],
    then to e [2, R, N] by TMA."""
    dz_n = _segments_spread(dz_smem, f_hat.shape, d)
    plgpu.wait_smem_to_gmem(0, wait_read_only=True)  # the previous tile's stores have read e_smem
    e_smem[0] = (dz_n * g_hat).astype(e_smem.dtype)
    e_smem[1] = (dz_n * f_hat).astype(e_smem.dtype)
    plgpu.commit_smem()
    cols = pl.ds(first, f_hat.shape[1])
    for net in range(2):
        plgpu.copy_smem_to_gmem(e_smem.at[net], e_ref.at[net, rows, cols], commit_group=False)
    plgpu.commit_smem_to_gmem_group()


def _call(h, k_gemm, bias, scale, beta, mu, rho, d: int, t: Tiles, dz=None):
    """Runs the kernel on rows padded to whole row blocks: z [R, T], or with ``dz`` [R, T] the cotangents
    e [2, R, N]. Padded rows (h = 0, μ = ρ = dz = 0) give finite values that are sliced off."""
    _, r, _ = h.shape
    n = k_gemm.shape[-1]
    pad = -(-r // t.rows) * t.rows - r
    f32 = jnp.float32
    h_pad = jnp.pad(h, ((0, 0), (0, pad), (0, 0)))
    rows = jnp.pad(jnp.stack([mu[0], rho[0], mu[1], rho[1]]).astype(f32), ((0, 0), (0, pad)))
    cols = jnp.stack([bias[0], scale[0], beta[0], bias[1], scale[1], beta[1]]).astype(f32)
    if dz is None:
        extra, out_type = (), jax.ShapeDtypeStruct((n // d, r + pad), f32)
    else:
        extra = (jnp.pad(dz.astype(f32).T, ((0, 0), (0, pad))),)
        out_type = jax.ShapeDtypeStruct((2, r + pad, n), h.dtype)
    call = plgpu.kernel(
        functools.partial(_kernel, t=t, d=d, cotangent=dz is not None),
        out_type=out_type,
        grid=((r + pad) // t.rows, t.n_split),
        grid_names=("m", "n"),
        num_threads=t.compute_wgs + 1,
        thread_name="wg",
    )
    out = call(h_pad, jnp.swapaxes(k_gemm, 1, 2), rows, cols, *extra)
    return out[:, :r].T if dz is None else out[:, :r]


def segment_product(h, k_gemm, bias, scale, beta, mu, rho, d: int, tiling: Tiles | None = None) -> Array:
    """z [R, T] = Σ_{n∈t} f̂_n ĝ_n from h [2, R, K] and the GEMM kernel [2, K, N] (both in the GEMM dtype),
    bias, scale, beta [2, N] and the LayerNorm statistics μ, ρ [2, R] (float32), by the Mosaic GPU kernel;
    ``tiling`` defaults to :func:`tiles`."""
    t = tiling or tiles(h.shape[1], h.shape[2], k_gemm.shape[-1], d, h.dtype)
    return _call(h, k_gemm, bias, scale, beta, mu, rho, d, t)


def segment_cotangent(h, k_gemm, bias, scale, beta, mu, rho, dz, d: int, tiling: Tiles | None = None) -> Array:
    """e [2, R, N] in the GEMM dtype: e_f = dz_N∘ĝ, e_g = dz_N∘f̂ (dz_N: dz [R, T] spread over each
    segment), the N-wide input of :func:`cocoa_jax.fused_bilinear.grads_from_cotangent`, from y recomputed tile by
    tile (arguments as :func:`segment_product`); y never reaches HBM."""
    t = tiling or tiles(h.shape[1], h.shape[2], k_gemm.shape[-1], d, h.dtype, cotangent=True)
    return _call(h, k_gemm, bias, scale, beta, mu, rho, d, t, dz=dz)


def _fwd(h, kernel, bias, scale, beta, d, eps):
    """:func:`cocoa_jax.fused_bilinear._fwd` with z from the kernel: the same statistics and residuals, so
    that the backward's GEMMs are the jnp head's."""
    k_gemm = kernel.astype(h.dtype)  # rounded once; the statistics use the same values
    mu, rho = fb.ln_stats(h.astype(bias.dtype), k_gemm.astype(bias.dtype), bias, eps)
    z = segment_product(h, k_gemm, bias, scale, beta, mu, rho, d)
    return z, (h, kernel, bias, scale, beta, mu, rho, z)


def _head_primal(h: Array, kernel: Array, bias: Array, scale: Array, beta: Array, d: int, eps: float) -> Array:
    """The primal of :func:`cocoa_jax.fused_bilinear._head` (same arguments: h [2, R, K] in the GEMM dtype,
    float32 parameters) with the Mosaic GPU kernel for z [R, T]."""
    return _fwd(h, kernel, bias, scale, beta, d, eps)[0]


def _bwd(d, eps, res, dz):
    """:func:`cocoa_jax.fused_bilinear._bwd` with e from the kernel (y recomputed tile by tile, never in HBM);
    the GEMMs from e on are XLA's."""
    del eps  # only through ρ, which is saved
    h, kernel, bias, scale, beta, mu, rho, _ = res
    e = segment_cotangent(h, kernel.astype(h.dtype), bias, scale, beta, mu, rho, dz, d)
    return fb.grads_from_cotangent(d, res, dz, e)


_head = jax.custom_vjp(_head_primal, nondiff_argnums=(5, 6))
_head.defvjp(_fwd, _bwd)


def fused_bilinear_head_pallas(
    h: Array, kernel: Array, bias: Array, scale: Array, beta: Array, d: int, eps: float
) -> Array:
    """:func:`cocoa_jax.fused_bilinear.fused_bilinear_head` (same arguments, shapes and gradients) with its
    forward and its backward's N-wide pass in the Mosaic GPU kernel; float32 parameters only, h float32 or
    bfloat16 (the GEMM dtype). Runs on Hopper GPUs, or on the CPU under ``plgpu.force_gpu_interpret_mode()``."""
    dt = fb.head_dtype(kernel, bias, scale, beta)
    if dt != jnp.float32:
        raise ValueError(f"the Pallas head computes in float32 (Mosaic GPU has no float64), got {dt}")
    return fb.apply_head(_head, "fused_bilinear_head_pallas", h, kernel, bias, scale, beta, d, eps)


HEAD_IMPLS: dict[str, Callable[..., Array]] = {
    "jnp": fb.fused_bilinear_head,
    "pallas": fused_bilinear_head_pallas,
}


def head_impl(name: str) -> Callable[..., Array]:
    """The fused head ``(h, kernel, bias, scale, beta, d, eps) -> z`` named ``name``: "jnp" (XLA; any
    backend, float64 too) or "pallas" (Mosaic GPU kernels, Hopper only)."""
    try:
        return HEAD_IMPLS[name]
    except KeyError:
        raise ValueError(f"unknown fused head implementation {name!r}; choose one of {sorted(HEAD_IMPLS)}") from None
