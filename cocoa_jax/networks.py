"""Networks for every algorithm, each in a plain and a COCOA (bilinear transduction) variant.

Interface (the one thing the algorithms need to know)
----------------------------------------------------
Every actor / critic / value module is called as::

    module.apply(params, obs, action=None, anchor=None)

* ``NetConfig.cocoa == False`` ("alone"): a plain MLP on ``obs`` (critics: on ``concat(obs, action)``);
  ``anchor`` is ignored, so the algorithms can always pass it.
* ``NetConfig.cocoa == True`` ("+COCOA"): ``anchor`` is required (ValueError otherwise). The module forms
  ``delta = obs - anchor`` itself and runs the bilinear block
  ``z_t = <f(delta[, a])_t, g(anchor[, a])_t>``, t = 1..T, then the post-bilinear MLP and the head
  (``runamu/compositional-conservatism`` ``offlinerlkit/modules/actor_module.py`` ``TransdActorProb``,
  ``critic_module.py`` ``TransdCritic``). Anchors come from :mod:`cocoa_jax.cocoa.anchors` and are already
  wrapped in ``stop_gradient``.

Any number of leading batch axes is supported; the feature axis is last.

Outputs
* ``TanhGaussianActor`` (CQL/MOPO/MOBILE) -> :class:`TanhGaussian` (mu, log_std), log_std hard-clamped to
  [-5, 2]; ``.sample_and_log_prob(key)`` uses the Kit's exact log-prob (1e-6 inside the log).
* ``GaussianActor`` (IQL) -> :class:`DiagGaussian` (mean = max_a·tanh(Linear), state-independent, unclamped
  log_std parameter initialised to 0).
* ``DeterministicActor`` (BC) -> action = max_a·tanh(Linear).
* ``Critic`` -> Q of shape ``batch`` (``num_critics > 1``: ``[num_critics, *batch]``, an ``nn.vmap``
  ensemble with independently initialised members).
* ``ValueNet`` (IQL V) -> V of shape ``batch``.

Build them with :func:`make_actor`, :func:`make_critic`, :func:`make_value`, from a :class:`NetConfig`
(``network_defaults(algo, cocoa)`` gives the reference sizes and initialisation per algorithm; each
algorithm in :mod:`cocoa_jax.algos` picks its actor kind and critics). "Alone" vs "+COCOA" is that one flag.

Parameters of a ``CriticEnsemble`` carry a leading member axis (``params['params']['critics']``).
The bilinear block's f and g are stacked the same way: ``...['bilinear']['fg']``, member 0 = f, 1 = g.
"""

from __future__ import annotations

import dataclasses
import math
import os
from collections.abc import Callable, Sequence
from typing import Any, Protocol

import flax.linen as nn
import jax
import jax.numpy as jnp
from flax import struct

from cocoa_jax.fused_bilinear_pallas import HEAD_IMPLS, head_impl
from cocoa_jax.mixed_precision import low_precision_matmul

Array = jax.Array

LN_EPS = 1e-5  # torch nn.LayerNorm default; flax's default is 1e-6
LOG_STD_MIN, LOG_STD_MAX = -5.0, 2.0  # Kit TanhDiagGaussian hard clamp
INITS = ("torch", "orthogonal", "flax")
ACTOR_KINDS = ("tanh_gaussian", "gaussian", "deterministic")
COMPUTE_DTYPES = ("float32", "bfloat16")


# --------------------------------------------------------------------------------------------------
# Initialisation
# --------------------------------------------------------------------------------------------------


def _uniform_fan_in(fan_in: int) -> Callable:
    bound = 1.0 / math.sqrt(fan_in) if fan_in > 0 else 0.0

    def init(key, shape, dtype=jnp.float32):
        return jax.random.uniform(key, shape, dtype, -bound, bound)

    return init


def _inits(init: str, fan_in: int) -> tuple[Callable, Callable]:
    """(kernel_init, bias_init) for one Linear layer with ``fan_in`` inputs."""
    if init == "torch":
        # torch nn.Linear: kaiming_uniform(a=√5) == U(±1/√fan_in) for weights, and U(±1/√fan_in) bias.
        return _uniform_fan_in(fan_in), _uniform_fan_in(fan_in)
    if init == "orthogonal":
        # run_iql.py re-initialises every Linear: orthogonal(gain=√2), zero bias.
        return nn.initializers.orthogonal(scale=math.sqrt(2.0)), nn.initializers.zeros
    if init == "flax":
        return nn.initializers.lecun_normal(), nn.initializers.zeros
    raise ValueError(f"unknown init {init!r}: expected one of {INITS}")


class Linear(nn.Module):
    """Dense layer whose bias init may depend on fan_in (needed for torch-style init).

    ``dtype``: compute dtype (None: the input's). Parameters stay float32 either way; with bfloat16 the
    input and weights are cast, the matmul accumulates in float32 on the tensor cores and writes bf16, and
    its backward runs on bf16 cotangents with a float32 weight gradient
    (:func:`cocoa_jax.mixed_precision.low_precision_matmul`); the bias is added in float32.
    """

    features: int
    init_scheme: str = "torch"
    dtype: Any = None

    @nn.compact
    def __call__(self, x: Array) -> Array:
        kernel, bias = _linear_params(self, x.shape[-1], self.features, self.init_scheme)
        if self.dtype is None:
            return x @ kernel + bias
        y: Array = low_precision_matmul(x.astype(self.dtype), kernel, jnp.dtype(self.dtype))  # pyright: ignore[reportAssignmentType]  # custom_vjp's return type is opaque
        return (y.astype(jnp.float32) + bias).astype(self.dtype)


def _linear_params(mdl: nn.Module, fan_in: int, features: int, init_scheme: str) -> tuple[Array, Array]:
    k_init, b_init = _inits(init_scheme, fan_in)
    return mdl.param("kernel", k_init, (fan_in, features)), mdl.param("bias", b_init, (features,))


class LinearParams(nn.Module):
    """A ``Linear``'s parameters (same names, shapes and init), returned unapplied for a fused head."""

    features: int
    init_scheme: str = "torch"

    @nn.compact
    def __call__(self, fan_in: int) -> tuple[Array, Array]:
        return _linear_params(self, fan_in, self.features, self.init_scheme)


class LayerNormParams(nn.Module):
    """``nn.LayerNorm``'s parameters (scale ones, bias zeros, float32), returned unapplied for a fused head."""

    @nn.compact
    def __call__(self, features: int) -> tuple[Array, Array]:
        scale = self.param("scale", nn.initializers.ones, (features,), jnp.float32)
        return scale, self.param("bias", nn.initializers.zeros, (features,), jnp.float32)


# --------------------------------------------------------------------------------------------------
# MLP and the bilinear block
# --------------------------------------------------------------------------------------------------


def _hidden_layers(x: Array, hidden_dims: Sequence[int], layernorm: bool, init_scheme: str, dtype: Any) -> Array:
    """Linear -> ReLU [-> LayerNorm] per hidden layer, as submodules of the calling module."""
    for h in hidden_dims:
        x = nn.relu(Linear(h, init_scheme, dtype)(x))
        if layernorm:
            x = nn.LayerNorm(epsilon=LN_EPS, dtype=dtype)(x)
    return x


class MLP(nn.Module):
    """Linear -> ReLU [-> LayerNorm] per hidden layer; optional output Linear [-> LayerNorm].

    Mirrors the reference ``MLP``: ``layernorm`` puts a LayerNorm after every ReLU *and* after the output
    Linear (if ``output_dim`` is set). With ``output_dim=None`` there is no output layer (Kit backbone).
    """

    hidden_dims: Sequence[int]
    output_dim: int | None = None
    layernorm: bool = False
    init_scheme: str = "torch"
    dtype: Any = None  # compute dtype of every layer (None: the input's); LayerNorm statistics stay float32

    @nn.compact
    def __call__(self, x: Array) -> Array:
        x = _hidden_layers(x, self.hidden_dims, self.layernorm, self.init_scheme, self.dtype)
        if self.output_dim is not None:
            x = Linear(self.output_dim, self.init_scheme, self.dtype)(x)
            if self.layernorm:
                x = nn.LayerNorm(epsilon=LN_EPS, dtype=self.dtype)(x)
        return x


class MLPHeadParams(nn.Module):
    """An ``MLP`` with ``output_dim`` and ``layernorm`` whose output Linear and LayerNorm are not applied.

    Returns (last hidden activation, kernel, bias, LN scale, LN bias) under the names ``MLP`` gives them, so
    the parameter tree is the MLP's and a fused head can apply the last layer itself.
    """

    hidden_dims: Sequence[int]
    output_dim: int
    init_scheme: str = "torch"
    dtype: Any = None

    @nn.compact
    def __call__(self, x: Array) -> tuple[Array, Array, Array, Array, Array]:
        x = _hidden_layers(x, self.hidden_dims, True, self.init_scheme, self.dtype)
        n = len(self.hidden_dims)
        kernel, bias = LinearParams(self.output_dim, self.init_scheme, name=f"Linear_{n}")(x.shape[-1])
        scale, beta = LayerNormParams(name=f"LayerNorm_{n}")(self.output_dim)
        return x, kernel, bias, scale, beta


def _fg_product(fg: nn.Module, uv: Array, t: int, d: int) -> Array:
    """z_t = Σ_k f_{t,k} g_{t,k} of the stacked f/g MLPs ``fg`` applied to ``uv`` [2, ..., in]."""
    out = fg(uv)
    f = out[0].reshape(*uv.shape[1:-1], t, d)
    g = out[1].reshape(*uv.shape[1:-1], t, d)
    # Multiply-and-reduce, accumulated in float32 (a d-wide contraction is no matmul worth the name;
    # this is one fused elementwise pass over f and g, also for bf16 inputs; float64 stays float64).
    acc = jnp.promote_types(f.dtype, jnp.float32)
    return jnp.sum(f.astype(acc) * g.astype(acc), axis=-1)


class BilinearBlock(nn.Module):
    """z_t = Σ_k f(u)_{t,k} · g(v)_{t,k}: two MLPs in -> tr_hidden_dims -> T·d, T = tr_hidden_dims[-1].

    LayerNorm after every hidden ReLU and over the whole T·d output of f and g (COCOA's ``actor_module.py`` /
    ``critic_module.py``, flag ``asp_layernorm`` default True). Output index = t·d + k (row-major reshape to
    [T, d]). No bias, no scale.

    u and v have the same width (obs[+action] for both), so f and g are one MLP vmapped over a stacked
    axis of 2 (``params['fg']``, member 0 = f, 1 = g, independently initialised): every layer is one
    batched matmul and one LayerNorm instead of two each, which cuts the kernels this block launches (the
    per-update kernel count bounds IQL+COCOA, BENCHMARKS.md). Storing the parameters stacked, rather than
    stacking two trees in every call, keeps the stack and its gradient's split out of the update.

    ``fused_head``: the last f/g Linear, its LayerNorm and the product run as one custom-VJP function
    (:func:`cocoa_jax.fused_bilinear.fused_bilinear_head`: LN statistics from the K-wide input, y recomputed
    in the backward), with the same parameter tree; its GEMMs run in the compute dtype. Needs ``layernorm``;
    ValueError otherwise. ``head_impl`` names its implementation (``fused_bilinear_pallas.head_impl``: "jnp",
    XLA on any backend, the reference; "pallas", Mosaic GPU kernels, Hopper GPUs only). ``remat_head`` (the
    plain path): f, g and their product under ``nn.remat``, so the backward recomputes the T·d-wide tensors
    instead of keeping them (one more forward of f and g).
    """

    tr_hidden_dims: Sequence[int]
    embedding_dim: int
    layernorm: bool = True
    init_scheme: str = "torch"
    dtype: Any = None
    fused_head: bool = False
    remat_head: bool = False
    head_impl: str = "jnp"

    @nn.compact
    def __call__(self, u: Array, v: Array) -> Array:
        if u.shape != v.shape:
            raise ValueError(f"BilinearBlock needs f and g inputs of one shape, got {u.shape} and {v.shape}")
        t = self.tr_hidden_dims[-1]
        d = self.embedding_dim
        if self.fused_head:
            return self._fused(jnp.stack([u, v]), t * d)
        fg = nn.vmap(MLP, variable_axes={"params": 0}, split_rngs={"params": True}, in_axes=0, out_axes=0, axis_size=2)(
            self.tr_hidden_dims, t * d, self.layernorm, self.init_scheme, self.dtype, name="fg"
        )
        # remat_head: the backward recomputes f and g from the block's input instead of keeping their
        # [rows, T·d] outputs (and the LayerNorm's) from the forward; same parameter tree, same values.
        apply = nn.remat(_fg_product, static_argnums=(2, 3)) if self.remat_head else _fg_product
        return apply(fg, jnp.stack([u, v]), t, d)

    def _fused(self, uv: Array, n: int) -> Array:
        if not self.layernorm:
            raise ValueError("NetConfig.fused_head=True needs tr_layernorm=True (it fuses the LayerNorm)")
        heads = nn.vmap(
            MLPHeadParams, variable_axes={"params": 0}, split_rngs={"params": True}, in_axes=0, out_axes=0, axis_size=2
        )(self.tr_hidden_dims, n, self.init_scheme, self.dtype, name="fg")
        h, kernel, bias, scale, beta = heads(uv)
        return head_impl(self.head_impl)(h, kernel, bias, scale, beta, self.embedding_dim, LN_EPS)


# --------------------------------------------------------------------------------------------------
# Config
# --------------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class NetConfig:
    """Sizes and init of one algorithm's actor/critic/value (all share one config, as in the reference)."""

    cocoa: bool = False  # False: plain MLP ("alone"); True: bilinear transduction ("+COCOA")
    hidden_dims: tuple[int, ...] = (256, 256)  # plain MLP, or the post-bilinear MLP when cocoa
    tr_hidden_dims: tuple[int, ...] = (64, 64)  # f/g hidden layers (cocoa only); T = last entry
    embedding_dim: int = 4  # d (cocoa only)
    tr_layernorm: bool = True  # LN inside f/g (reference --asp_layernorm, default True)
    layernorm: bool = False  # LN after each ReLU of the plain/post-bilinear MLP (reference --layernorm, default False)
    init: str = "torch"  # 'torch' U(±1/√fan_in) | 'orthogonal' (IQL, gain √2, zero bias) | 'flax'
    # Compute dtype of the trunk (MLP and bilinear block): 'float32' (default, the reference's) or
    # 'bfloat16' (mixed precision: float32 parameters, optimiser and heads; bf16 activations and
    # matmuls with float32 accumulation; halves the memory traffic of CQL+COCOA's 8192-wide layers).
    compute_dtype: str = "float32"
    # cocoa only: fuse the last f/g layer, its LayerNorm and the product (fused_bilinear.py); needs tr_layernorm
    fused_head: bool = False
    # cocoa only, fused: the head's implementation, "jnp" (XLA, any backend; the default) or "pallas" (its z
    # forward and e backward in one Mosaic GPU kernel each, Hopper GPUs only; fused_bilinear_pallas.py)
    fused_head_impl: str = "jnp"
    # cocoa only, unfused: recompute f/g's T·d-wide outputs in the backward instead of storing them (memory)
    remat_head: bool = False

    def __post_init__(self):
        if self.init not in INITS:
            raise ValueError(f"NetConfig.init={self.init!r}: expected one of {INITS}")
        if self.compute_dtype not in COMPUTE_DTYPES:
            raise ValueError(f"NetConfig.compute_dtype={self.compute_dtype!r}: expected one of {COMPUTE_DTYPES}")
        if self.cocoa and (not self.tr_hidden_dims or self.embedding_dim < 1):
            raise ValueError(
                "NetConfig with cocoa=True needs non-empty tr_hidden_dims and embedding_dim >= 1, got "
                f"tr_hidden_dims={self.tr_hidden_dims}, embedding_dim={self.embedding_dim}"
            )
        if self.fused_head and not self.tr_layernorm:
            raise ValueError("NetConfig.fused_head=True needs tr_layernorm=True (it fuses the LayerNorm)")
        if self.fused_head_impl not in HEAD_IMPLS:
            raise ValueError(
                f"NetConfig.fused_head_impl={self.fused_head_impl!r}: expected one of {sorted(HEAD_IMPLS)}"
            )
        if self.fused_head_impl != "jnp" and not self.fused_head:
            raise ValueError(f"NetConfig.fused_head_impl={self.fused_head_impl!r} needs fused_head=True")
        if self.fused_head and self.remat_head:
            raise ValueError("NetConfig.remat_head=True is for the unfused head (fused_head keeps no wide tensor)")


CPU_BF16_XLA_FLAG = "--xla_cpu_experimental_ynn_fusion_type="


def check_compute_dtype_backend(
    compute_dtype: str, platform: str | None = None, where: str = "the CPU backend"
) -> None:
    """bf16 trunks on XLA:CPU need ``XLA_FLAGS=--xla_cpu_experimental_ynn_fusion_type=``.

    With jax 0.11.2, XLA:CPU's YNNPACK fusions miscompile chains of bf16 matmuls inside the vmapped
    critic ensemble (outputs ~1e38, NaN losses; measured 2026-12-12), and CQL+COCOA's bilinear actor
    (NaN actions). Disabling those fusions gives correct results; the GPU backend is unaffected. Raise
    instead of running on garbage. ``platform``: where the network runs (default: JAX's default backend;
    a GPU process also runs networks on its host CPU, e.g. the C-MuJoCo evaluator's policy).
    """
    if compute_dtype == "float32" or (platform or jax.default_backend()) != "cpu":
        return
    if CPU_BF16_XLA_FLAG not in os.environ.get("XLA_FLAGS", "").split():
        raise ValueError(
            f"NetConfig.compute_dtype={compute_dtype!r} on {where} needs XLA_FLAGS={CPU_BF16_XLA_FLAG} "
            "(set before jax starts): XLA:CPU's YNNPACK fusions miscompile bf16 matmul chains in jax 0.11.2. "
            "Use compute_dtype='float32' on CPU, or set the flag."
        )


# Reference sizes: plain, the defaults of yihaosun1124/OfflineRL-Kit run_example/run_<algo>.py; COCOA
# (tr_hidden, d, post-MLP), the defaults of runamu/compositional-conservatism run_example/run_<algo>.py.
_PLAIN = {"bc": (256, 256), "cql": (256, 256, 256), "iql": (256, 256), "mopo": (256, 256), "mobile": (256, 256)}
_COCOA = {
    "cql": ((256, 256, 256), 32, (256, 256, 256)),
    "iql": ((64, 64), 4, (100, 100)),
    "mopo": ((64, 64), 4, (100, 100)),
    "mobile": ((64, 64), 4, (100, 100)),
}
_INIT = {"bc": "torch", "cql": "torch", "iql": "orthogonal", "mopo": "torch", "mobile": "torch"}


def network_defaults(algo: str, cocoa: bool) -> NetConfig:
    """Reference default sizes/init for ``algo`` in {'bc','cql','iql','mopo','mobile'}.

    BC+COCOA has no reference sizes (the authors report BC alone only), so it raises; build a
    ``NetConfig`` by hand if you want it.
    """
    algo_l = algo.lower()
    if algo_l not in _PLAIN:
        raise ValueError(f"unknown algo {algo!r}: expected one of {sorted(_PLAIN)}")
    if not cocoa:
        return NetConfig(cocoa=False, hidden_dims=_PLAIN[algo_l], init=_INIT[algo_l])
    if algo_l not in _COCOA:
        raise ValueError(
            f"no reference COCOA network sizes for algo {algo!r} (have {sorted(_COCOA)}); "
            "construct NetConfig(cocoa=True, ...) explicitly"
        )
    tr, d, hidden = _COCOA[algo_l]
    return NetConfig(cocoa=True, hidden_dims=hidden, tr_hidden_dims=tr, embedding_dim=d, init=_INIT[algo_l])


# --------------------------------------------------------------------------------------------------
# Trunk: plain MLP or bilinear block + post-bilinear MLP
# --------------------------------------------------------------------------------------------------


def _cat(x: Array, action: Array | None) -> Array:
    if action is None:
        return x
    # allow e.g. obs [B, n] with action [R, B, m] (CQL repeats) by broadcasting leading axes
    lead = jnp.broadcast_shapes(x.shape[:-1], action.shape[:-1])
    x = jnp.broadcast_to(x, (*lead, x.shape[-1]))
    action = jnp.broadcast_to(action, (*lead, action.shape[-1]))
    return jnp.concatenate([x, action], axis=-1)


class Trunk(nn.Module):
    """Features before the head. Plain: MLP(concat(obs[, a])). COCOA: MLP(bilinear(Δ[, a], s̃[, a]))."""

    cfg: NetConfig

    @nn.compact
    def __call__(self, obs: Array, action: Array | None = None, anchor: Array | None = None) -> Array:
        c = self.cfg
        check_compute_dtype_backend(c.compute_dtype)
        dt = None if c.compute_dtype == "float32" else jnp.dtype(c.compute_dtype)
        if not c.cocoa:
            h = MLP(c.hidden_dims, None, c.layernorm, c.init, dt, name="mlp")(_cat(obs, action))
            return h.astype(jnp.float32)  # heads (and so losses) in float32
        if anchor is None:
            raise ValueError(f"{self.__class__.__name__} built with cocoa=True needs anchor=, got None")
        if anchor.shape[-1] != obs.shape[-1]:
            raise ValueError(f"anchor feature size {anchor.shape[-1]} != obs feature size {obs.shape[-1]}")
        delta = obs - anchor
        block = BilinearBlock(
            c.tr_hidden_dims,
            c.embedding_dim,
            c.tr_layernorm,
            c.init,
            dt,
            c.fused_head,
            c.remat_head,
            c.fused_head_impl,
            name="bilinear",
        )
        z = block(_cat(delta, action), _cat(jnp.broadcast_to(anchor, delta.shape), action))
        return MLP(c.hidden_dims, None, c.layernorm, c.init, dt, name="mlp")(z).astype(jnp.float32)


# --------------------------------------------------------------------------------------------------
# Distributions (pure pytrees)
# --------------------------------------------------------------------------------------------------


class TanhGaussian(struct.PyTreeNode):
    """a = max_a·tanh(u), u ~ N(mu, exp(log_std)²)  (Kit TanhDiagGaussian)."""

    mu: Array
    log_std: Array
    max_action: float = struct.field(pytree_node=False, default=1.0)

    def sample_and_log_prob(self, key: Array) -> tuple[Array, Array]:
        """Reparameterised sample and its log-prob, evaluated at the pre-tanh sample (no arctanh)."""
        std = jnp.exp(self.log_std)
        u = self.mu + std * jax.random.normal(key, self.mu.shape, self.mu.dtype)
        a = self.max_action * jnp.tanh(u)
        return a, self._log_prob_pre_tanh(u, a)

    def _log_prob_pre_tanh(self, u: Array, a: Array) -> Array:
        logp_u = _normal_log_prob(u, self.mu, self.log_std).sum(-1)
        # Kit: 1e-6 inside the log, not the softplus identity.
        m = self.max_action
        return logp_u - jnp.log(m * (1.0 - (a / m) ** 2) + 1e-6).sum(-1)

    def log_prob(self, a: Array) -> Array:
        """Log-prob of a given action (Kit's arctanh fallback, with (1±x) clamped at ≥ 1e-6)."""
        x = a / self.max_action
        u = 0.5 * (jnp.log(jnp.maximum(1.0 + x, 1e-6)) - jnp.log(jnp.maximum(1.0 - x, 1e-6)))
        return self._log_prob_pre_tanh(u, a)

    def mode(self) -> Array:
        return self.max_action * jnp.tanh(self.mu)


class DiagGaussian(struct.PyTreeNode):
    """N(mean, exp(log_std)²) without squashing (Kit DiagGaussian, used by IQL)."""

    mean: Array
    log_std: Array
    max_action: float = struct.field(pytree_node=False, default=1.0)

    def log_prob(self, a: Array) -> Array:
        return _normal_log_prob(a, self.mean, jnp.broadcast_to(self.log_std, self.mean.shape)).sum(-1)

    def sample(self, key: Array) -> Array:
        return self.mean + jnp.exp(self.log_std) * jax.random.normal(key, self.mean.shape, self.mean.dtype)

    def mode(self) -> Array:
        # eval action = mean, clipped to the action bounds (Kit IQL select_action)
        return jnp.clip(self.mean, -self.max_action, self.max_action)


def _normal_log_prob(x: Array, mu: Array, log_std: Array) -> Array:
    return -0.5 * ((x - mu) / jnp.exp(log_std)) ** 2 - log_std - 0.5 * math.log(2.0 * math.pi)


# --------------------------------------------------------------------------------------------------
# Actors, critic, value
# --------------------------------------------------------------------------------------------------


class TanhGaussianActor(nn.Module):
    cfg: NetConfig
    act_dim: int
    max_action: float = 1.0

    @nn.compact
    def __call__(self, obs: Array, action: Array | None = None, anchor: Array | None = None) -> TanhGaussian:
        h = Trunk(self.cfg, name="trunk")(obs, None, anchor)  # actor never sees an action input
        mu = Linear(self.act_dim, self.cfg.init, name="mu")(h)
        log_std = jnp.clip(Linear(self.act_dim, self.cfg.init, name="log_std")(h), LOG_STD_MIN, LOG_STD_MAX)
        return TanhGaussian(mu, log_std, self.max_action)


class GaussianActor(nn.Module):
    cfg: NetConfig
    act_dim: int
    max_action: float = 1.0

    @nn.compact
    def __call__(self, obs: Array, action: Array | None = None, anchor: Array | None = None) -> DiagGaussian:
        h = Trunk(self.cfg, name="trunk")(obs, None, anchor)
        mean = self.max_action * jnp.tanh(Linear(self.act_dim, self.cfg.init, name="mu")(h))
        log_std = self.param("log_std", nn.initializers.zeros, (self.act_dim,))
        return DiagGaussian(mean, log_std, self.max_action)


class DeterministicActor(nn.Module):
    cfg: NetConfig
    act_dim: int
    max_action: float = 1.0

    @nn.compact
    def __call__(self, obs: Array, action: Array | None = None, anchor: Array | None = None) -> Array:
        h = Trunk(self.cfg, name="trunk")(obs, None, anchor)
        return self.max_action * jnp.tanh(Linear(self.act_dim, self.cfg.init, name="out")(h))


class Critic(nn.Module):
    """Q(s, a). COCOA: the action is concatenated to both Δ and s̃."""

    cfg: NetConfig

    @nn.compact
    def __call__(self, obs: Array, action: Array | None = None, anchor: Array | None = None) -> Array:
        if action is None:
            raise ValueError("Critic needs action=, got None")
        h = Trunk(self.cfg, name="trunk")(obs, action, anchor)
        return Linear(1, self.cfg.init, name="out")(h)[..., 0]


class CriticEnsemble(nn.Module):
    """``num_critics`` independent critics; output ``[num_critics, *batch]``."""

    cfg: NetConfig
    num_critics: int = 2

    @nn.compact
    def __call__(self, obs: Array, action: Array | None = None, anchor: Array | None = None) -> Array:
        vm = nn.vmap(
            Critic,
            variable_axes={"params": 0},
            split_rngs={"params": True},
            in_axes=None,  # pyright: ignore[reportArgumentType]
            out_axes=0,
            axis_size=self.num_critics,
        )
        return vm(self.cfg, name="critics")(obs, action, anchor)


class ValueNet(nn.Module):
    """V(s) (IQL)."""

    cfg: NetConfig

    @nn.compact
    def __call__(self, obs: Array, action: Array | None = None, anchor: Array | None = None) -> Array:
        h = Trunk(self.cfg, name="trunk")(obs, None, anchor)
        return Linear(1, self.cfg.init, name="out")(h)[..., 0]


class Net(Protocol):
    """What the algorithms use of a built network (a ``flax.linen`` module): ``init`` and ``apply``.

    For type checkers only: flax types ``Module.apply`` as returning ``output | (output, variables)``, the
    pair being what ``mutable=...`` returns, which no caller passes; here ``apply`` returns the output."""

    def init(self, rngs: Any, *args: Any, **kwargs: Any) -> Any: ...

    def apply(self, variables: Any, *args: Any, **kwargs: Any) -> Any: ...


def make_actor(cfg: NetConfig, act_dim: int, kind: str = "tanh_gaussian", max_action: float = 1.0) -> Net:
    """kind: 'tanh_gaussian' (CQL/MOPO/MOBILE) | 'gaussian' (IQL) | 'deterministic' (BC)."""
    table = {"tanh_gaussian": TanhGaussianActor, "gaussian": GaussianActor, "deterministic": DeterministicActor}
    if kind not in table:
        raise ValueError(f"unknown actor kind {kind!r}: expected one of {ACTOR_KINDS}")
    return table[kind](cfg, act_dim, max_action)


def make_critic(cfg: NetConfig, num_critics: int = 1) -> Net:
    """One critic (output ``batch``) or an ensemble (output ``[num_critics, *batch]``)."""
    if num_critics < 1:
        raise ValueError(f"num_critics must be >= 1, got {num_critics}")
    return Critic(cfg) if num_critics == 1 else CriticEnsemble(cfg, num_critics)


def make_value(cfg: NetConfig) -> Net:
    return ValueNet(cfg)


def count_params(params: Any) -> int:
    return int(sum(x.size for x in jax.tree.leaves(params)))
