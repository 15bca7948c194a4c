"""Anchors s̃ and deltas Δ = s − s̃.

Reference: ``runamu/compositional-conservatism`` ``offlinerlkit/utils/anchor_handler.py``
(``AnchorHandler.get_rollout_obs``); Song et al., Compositional Conservatism: A Transductive Approach in Offline
Reinforcement Learning, ICLR 2024, Algorithm 2.

Anchor-seeking rollout (default, ``mode='rollout'``)::

    s̃ = s;  repeat h times:  s̃ ← T̂_det(s̃, π̃(s̃))        (forward ensemble, mean of the elites' means)

It runs under ``lax.scan`` and the result is wrapped in ``stop_gradient``: no gradient reaches π̃ or the
dynamics, and the anchor depends only on s (never on the action being evaluated). Because it is a
deterministic function of s with frozen models, compute it once per distinct batch of states and share it
between actor, critics and target critics; or precompute it for every dataset s and s' once per run
(:func:`precompute_dataset_anchors`), which gives the same anchors (tests/test_cocoa_anchors.py).

Heuristic anchors (``mode='heuristic'``, the ablation "+COCOA (w/o A.S.)", COCOA paper Table 2 / Netanyahu et
al. 2023): draw N candidate anchors s_n from the dataset and N more states s_i to form all pairwise deltas
Δ_ij = s_i − s_j (i ≠ j); pick ñ = argmin_n min_{i≠j} ‖(s − s_n) − Δ_ij‖, N = 30. One draw per call,
shared by the whole batch. ``heuristic_deltas='random_pairs'`` gives the reference code's variant
(``top_10_d``, ``anchor_handler.py`` ``get_top_10pct_closest_delta``: 500 candidates and 500 deltas of random
dataset pairs; set ``num_candidates=500``).

Usage from an algorithm::

    anchor_fn = make_anchor_fn(AnchorConfig(horizon=1), seeker_cfg.network(act_dim))
    cocoa = CocoaState(seeker_params, forward_model)       # frozen; one per seed
    anc, anc_next = anchor_pair(anchor_fn, cocoa, batch.obs, batch.next_obs)   # once per batch, shared
    dist = actor.apply(actor_params, batch.obs, anchor=anc)
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from cocoa_jax.chunks import loop_row_chunks, map_row_chunks, num_row_chunks

Array = jax.Array
# (model, obs, act) -> (next_obs, reward): deterministic elite-mean step.
StepFn = Callable[[Any, Array, Array], tuple[Array, Array]]
MODES = ("rollout", "heuristic")
HEURISTIC_DELTAS = ("pairwise", "random_pairs")
COMPUTE_DTYPES = ("float32", "bfloat16")


@dataclasses.dataclass(frozen=True)
class AnchorConfig:
    horizon: int = 1  # h (paper: 1, or 3 for CQL+COCOA on medium-expert)
    mode: str = "rollout"  # 'rollout' (anchor seeking) | 'heuristic' (w/o A.S. ablation)
    num_candidates: int = 30  # heuristic: N candidate anchors (paper N = 30; reference code 500)
    heuristic_deltas: str = "pairwise"  # 'pairwise' (paper: N states, all i≠j) | 'random_pairs' (reference)
    num_delta_pairs: int = 500  # heuristic 'random_pairs': number of random dataset pairs
    # rollout: the seeker's and the elites' networks in this dtype. "float32" is the reference; "bfloat16"
    # halves the bytes and doubles the GEMM rate of the step that MOBILE+COCOA's penalty runs on every
    # sampled next state (the anchor then differs from float32's at bfloat16's rounding of the predicted
    # change; the state update stays float32).
    compute_dtype: str = "float32"

    def __post_init__(self):
        if self.mode not in MODES:
            raise ValueError(f"AnchorConfig.mode={self.mode!r}: expected one of {MODES}")
        if self.compute_dtype not in COMPUTE_DTYPES:
            raise ValueError(f"AnchorConfig.compute_dtype={self.compute_dtype!r}: expected one of {COMPUTE_DTYPES}")
        if self.mode == "rollout" and self.horizon < 1:
            raise ValueError(f"AnchorConfig.horizon must be >= 1 for mode='rollout', got {self.horizon}")
        if self.heuristic_deltas not in HEURISTIC_DELTAS:
            raise ValueError(f"AnchorConfig.heuristic_deltas={self.heuristic_deltas!r}: expected {HEURISTIC_DELTAS}")
        if self.num_candidates < 1 or self.num_delta_pairs < 1:
            raise ValueError("AnchorConfig.num_candidates and num_delta_pairs must be >= 1")


class CocoaState(struct.PyTreeNode):
    """The frozen COCOA models of one seed: π̃ params and the forward ensemble (``EnsembleModel``)."""

    seeker_params: Any
    model: Any


class HeuristicAnchorState(struct.PyTreeNode):
    """What the heuristic (w/o A.S.) anchors draw from: the dataset states ``[N, obs_dim]``."""

    pool: Array


# --------------------------------------------------------------------------------------------------
# Anchor-seeking rollout
# --------------------------------------------------------------------------------------------------


def anchor_rollout(
    seeker_apply: Callable, seeker_params: Any, model: Any, obs: Array, horizon: int, step_fn: StepFn
) -> Array:
    """h steps of s̃ ← T̂_det(s̃, π̃(s̃)) under ``lax.scan``; returns ``stop_gradient(s̃)``."""

    def step(x, _):
        x_next, _ = step_fn(model, x, seeker_apply(seeker_params, x))
        return x_next, None

    x, _ = jax.lax.scan(step, obs, None, length=horizon)
    return jax.lax.stop_gradient(x)


def make_anchor_fn(cfg: AnchorConfig, seeker: Any = None, step_fn: StepFn | None = None) -> Callable:
    """Return a pure ``anchor_fn(state, obs, key=None) -> anchors`` (same shape as ``obs``).

    ``mode='rollout'``: ``state`` is a :class:`CocoaState`; ``seeker`` the π̃ module (``SeekerConfig.network``);
    ``step_fn`` defaults to ``cocoa_jax.dynamics.elite_mean_step``; ``key`` is ignored.
    ``mode='heuristic'``: ``state`` is a :class:`HeuristicAnchorState`; ``key`` is required.
    Leading batch axes of ``obs`` are flattened and restored.
    """
    if cfg.mode == "heuristic":

        def heuristic_fn(state: HeuristicAnchorState, obs: Array, key: Array | None = None) -> Array:
            if key is None:
                raise ValueError("heuristic anchors (mode='heuristic') need key=, got None")
            return heuristic_anchors(obs, state.pool, key, cfg)

        return heuristic_fn

    if seeker is None:
        raise ValueError("make_anchor_fn(mode='rollout') needs the anchor-seeker module (seeker=)")
    low = None if cfg.compute_dtype == "float32" else jnp.dtype(cfg.compute_dtype)
    if step_fn is None:
        from cocoa_jax.dynamics import elite_mean_step  # lazy: keeps this module importable alone

        step_fn = elite_mean_step if low is None else lambda m, x, a: elite_mean_step(m, x, a, dtype=low)
    seeker_apply = seeker.apply if low is None else _low_precision_apply(seeker.apply, low)

    def rollout_fn(state: CocoaState, obs: Array, key: Array | None = None) -> Array:
        lead = obs.shape[:-1]
        flat = obs.reshape(-1, obs.shape[-1])
        anc = anchor_rollout(seeker_apply, state.seeker_params, state.model, flat, cfg.horizon, step_fn)
        return anc.reshape(*lead, obs.shape[-1])

    return rollout_fn


def _low_precision_apply(apply: Callable, dtype: jnp.dtype) -> Callable:
    """``apply(params, x)`` run in ``dtype`` (params and input cast), its output back in ``x``'s dtype."""

    def run(params: Any, x: Array) -> Array:
        low = jax.tree.map(lambda p: p.astype(dtype) if jnp.issubdtype(p.dtype, jnp.floating) else p, params)
        return apply(low, x.astype(dtype)).astype(x.dtype)

    return run


def anchor_pair(
    anchor_fn: Callable, state: Any, obs: Array, next_obs: Array, key: Array | None = None
) -> tuple[Array, Array]:
    """Anchors of a batch's s and s' in one pass (one rollout over ``concat(obs, next_obs)``)."""
    both = anchor_fn(state, jnp.concatenate([obs, next_obs], axis=0), key)
    return both[: obs.shape[0]], both[obs.shape[0] :]


# --------------------------------------------------------------------------------------------------
# Precomputed (cached) anchors for the dataset
# --------------------------------------------------------------------------------------------------


class DatasetAnchors(struct.PyTreeNode):
    """Anchors of every dataset ``obs`` and ``next_obs`` (``[N, obs_dim]`` each)."""

    obs: Array
    next_obs: Array

    def take(self, idx: Array) -> tuple[Array, Array]:
        """Anchors of the sampled rows ``idx``: ``(anchor(obs[idx]), anchor(next_obs[idx]))``."""
        return self.obs[idx], self.next_obs[idx]


ANCHOR_CHUNK = 65536  # dataset rows per anchor call: bounds peak memory of the [rows, members, ...] rollout


def precompute_dataset_anchors(
    anchor_fn: Callable, state: CocoaState, obs: Array, next_obs: Array, chunk_size: int = ANCHOR_CHUNK
) -> DatasetAnchors:
    """Anchors of all dataset s and s' once per run (pure; vmap over a seed axis of ``state``).

    Only valid for ``mode='rollout'`` (deterministic anchors). Results agree with on-the-fly anchors up to
    float rounding of differently-shaped matmuls (≤ ~1e-6 relative).
    """
    f = lambda x: anchor_fn(state, x)
    return DatasetAnchors(map_row_chunks(f, obs, chunk_size), map_row_chunks(f, next_obs, chunk_size))


def seeds_dataset_anchors_calls(n: int, chunk_size: int = ANCHOR_CHUNK) -> int:
    """How many jitted calls :func:`seeds_dataset_anchors` makes for each of ``obs`` and ``next_obs``."""
    return num_row_chunks(n, chunk_size)


def seeds_dataset_anchors(
    anchor_fn: Callable,
    states: CocoaState,
    obs: Array,
    next_obs: Array,
    chunk_size: int = ANCHOR_CHUNK,
    on_chunk: Callable[[], object] | None = None,
) -> DatasetAnchors:
    """:func:`precompute_dataset_anchors` for a leading seed axis of ``states``, one jitted call per row chunk.

    The host loop is there so that long precomputes (minutes on a small CPU for 1M rows) can report
    progress: ``on_chunk()`` runs after each chunk is done. Same values as the vmapped single call, up to
    float rounding of differently-fused kernels.
    """
    per_chunk = jax.jit(jax.vmap(anchor_fn, in_axes=(0, None)))
    f = lambda x: per_chunk(states, x)  # [S, c, obs_dim]: the rows are on axis 1
    return DatasetAnchors(*(loop_row_chunks(f, rows, chunk_size, on_chunk, row_axis=1) for rows in (obs, next_obs)))


# --------------------------------------------------------------------------------------------------
# Heuristic anchors (w/o anchor seeking)
# --------------------------------------------------------------------------------------------------


def pairwise_deltas(states: Array) -> Array:
    """All Δ_ij = s_i − s_j for i ≠ j: ``[N·(N−1), dim]``."""
    i, j = np.nonzero(~np.eye(states.shape[0], dtype=bool))  # static index pairs
    return states[i] - states[j]


def select_heuristic_anchor(obs: Array, candidates: Array, deltas: Array) -> tuple[Array, Array]:
    """argmin_n min_m ‖(obs − c_n) − Δ_m‖ for every row of ``obs``; returns (anchors, index n)."""
    lead = obs.shape[:-1]
    x = obs.reshape(-1, obs.shape[-1])
    u = x[:, None, :] - candidates[None, :, :]  # [B, N, D]: s − s_n
    # ‖u − Δ‖² = ‖u‖² − 2u·Δ + ‖Δ‖², without materialising [B, N, M, D]
    d2 = (u**2).sum(-1)[..., None] - 2.0 * jnp.einsum("bnd,md->bnm", u, deltas) + (deltas**2).sum(-1)
    n_star = jnp.argmin(d2.min(-1), axis=-1)
    return jax.lax.stop_gradient(candidates[n_star]).reshape(*lead, -1), n_star.reshape(lead)


def heuristic_anchors(obs: Array, pool: Array, key: Array, cfg: AnchorConfig = AnchorConfig(mode="heuristic")) -> Array:
    """Heuristic anchors of ``obs`` drawn from the dataset states ``pool`` (one draw per call)."""
    k_c, k_i, k_j = jax.random.split(key, 3)
    n = pool.shape[0]
    candidates = pool[jax.random.randint(k_c, (cfg.num_candidates,), 0, n)]
    if cfg.heuristic_deltas == "pairwise":
        deltas = pairwise_deltas(pool[jax.random.randint(k_i, (cfg.num_candidates,), 0, n)])
    else:
        a = pool[jax.random.randint(k_i, (cfg.num_delta_pairs,), 0, n)]
        b = pool[jax.random.randint(k_j, (cfg.num_delta_pairs,), 0, n)]
        deltas = a - b
    return select_heuristic_anchor(obs, candidates, deltas)[0]
