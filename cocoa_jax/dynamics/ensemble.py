"""Probabilistic dynamics ensemble: config, parameters, scaler, prediction and model steps.

Follows OfflineRL-Kit's ``EnsembleDynamicsModel`` / ``EnsembleDynamics`` as COCOA runs it
(``yihaosun1124/OfflineRL-Kit`` ``offlinerlkit/modules/dynamics_module.py``, ``offlinerlkit/nets/ensemble_linear.py``;
reverse model: ``runamu/compositional-conservatism`` ``offlinerlkit/dynamics/reverse_ensemble_dynamics.py``):

* ``E`` members computed together with weights ``[E, in, out]`` and biases ``[E, out]``; Swish hidden layers;
  one linear head of ``2 * out_dim`` split into mean and log-variance.
* log-variance soft-clamped between learnable per-dimension bounds ``max_logvar`` (init 0.5) and
  ``min_logvar`` (init -10).
* inputs ``concat(obs, act)`` standardised by a scaler fitted on the training split; targets in raw units.
* forward model: targets ``[s' - s, r]``; reverse model: inputs ``concat(s', a)``, targets ``s - s'`` (no reward).

Everything here is a pure function of an ``EnsembleModel`` pytree. A model trained with ``num_seeds=S``
has a leading ``[S]`` axis on every array; ``jax.vmap`` these functions over it (or take one seed with
``select_seed``).
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable

import jax
import jax.numpy as jnp
from flax import struct

Array = jax.Array
TerminationFn = Callable[[Array], Array]  # batched next_obs [B, obs_dim] -> done bool [B]


# --------------------------------------------------------------------------------------------------
# Config
# --------------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class EnsembleConfig:
    """Static settings of one dynamics ensemble (hashable, so it can be a static jit argument)."""

    obs_dim: int
    act_dim: int
    with_reward: bool = True  # forward: predict [ds, r]; reverse: predict ds only
    num_members: int = 7  # n_ensemble
    num_elites: int = 5  # n_elites
    hidden: tuple[int, ...] = (200, 200, 200, 200)  # Swish MLP widths
    weight_decays: tuple[float, ...] = (2.5e-5, 5e-5, 7.5e-5, 7.5e-5, 1e-4)  # per layer, last = output layer
    lr: float = 1e-3  # Adam, torch defaults otherwise
    batch_size: int = 256  # rows per member per minibatch
    holdout_ratio: float = 0.2  # 0.2 forward (Kit default), 0.1 reverse (run_anchor_seeker.py)
    max_holdout: int = 1000  # holdout = min(int(N * holdout_ratio), max_holdout)
    logvar_loss_coef: float = 0.01  # coef * (sum max_logvar - sum min_logvar)
    max_epochs_since_update: int = 5  # early stop after this many epochs without a member improving
    improvement_threshold: float = 0.01  # relative holdout-MSE gain that counts as an improvement
    max_epochs: int | None = None  # None = no cap (MOPO, COCOA); Kit MOBILE uses 30
    # True: COCOA's behaviour -- after every epoch, every member reverts to its best-so-far weights
    # ("load_save" each epoch). False: upstream OfflineRL-Kit -- members keep training from their latest
    # weights and revert once, after the last epoch. Either way the returned model holds the best weights.
    revert_each_epoch: bool = True
    max_logvar_init: float = 0.5
    min_logvar_init: float = -10.0
    scaler_eps: float = 1e-12  # per-dim std below this is replaced by 1 (Kit StandardScaler)

    def __post_init__(self):
        if len(self.weight_decays) != len(self.hidden) + 1:
            raise ValueError(
                f"EnsembleConfig.weight_decays has {len(self.weight_decays)} entries; expected "
                f"len(hidden) + 1 = {len(self.hidden) + 1} (one per hidden layer plus the output layer)"
            )
        if not 0 < self.num_elites <= self.num_members:
            raise ValueError(
                f"EnsembleConfig.num_elites={self.num_elites} must lie in [1, num_members={self.num_members}]"
            )
        if self.obs_dim <= 0 or self.act_dim < 0:
            raise ValueError(f"EnsembleConfig needs obs_dim > 0 and act_dim >= 0, got {self.obs_dim}, {self.act_dim}")

    @property
    def in_dim(self) -> int:
        return self.obs_dim + self.act_dim

    @property
    def out_dim(self) -> int:
        return self.obs_dim + int(self.with_reward)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> EnsembleConfig:
        d = dict(d)
        for k in ("hidden", "weight_decays"):
            if k in d:
                d[k] = tuple(d[k])
        return cls(**d)


def forward_config(obs_dim: int, act_dim: int, **overrides) -> EnsembleConfig:
    """The forward model of MOPO / MOBILE / the COCOA anchor rollout: (s, a) -> [s' - s, r], holdout 20 %."""
    return EnsembleConfig(obs_dim=obs_dim, act_dim=act_dim, **({"with_reward": True, "holdout_ratio": 0.2} | overrides))


def reverse_config(obs_dim: int, act_dim: int, **overrides) -> EnsembleConfig:
    """COCOA's reverse model: (s', a) -> s - s', no reward, holdout 10 % (``run_anchor_seeker.py``)."""
    return EnsembleConfig(
        obs_dim=obs_dim, act_dim=act_dim, **({"with_reward": False, "holdout_ratio": 0.1} | overrides)
    )


# --------------------------------------------------------------------------------------------------
# Pytrees
# --------------------------------------------------------------------------------------------------


class EnsembleParams(struct.PyTreeNode):
    """Trainable parameters. ``weights[l]``: [E, in_l, out_l]; ``biases[l]``: [E, out_l]; bounds: [out_dim]."""

    weights: tuple[Array, ...]
    biases: tuple[Array, ...]
    max_logvar: Array
    min_logvar: Array


class EnsembleModel(struct.PyTreeNode):
    """A trained (or freshly initialised) ensemble: params, input scaler, elite indices and its config.

    A model trained with ``num_seeds=S`` has a leading [S] axis on every array field.
    """

    params: EnsembleParams
    scaler_mean: Array  # [in_dim]
    scaler_std: Array  # [in_dim]
    elites: Array  # int32 [num_elites], member indices
    config: EnsembleConfig = struct.field(pytree_node=False)

    @property
    def num_seeds(self) -> int | None:
        """S for a seed-batched model, None for a single ensemble."""
        return None if self.elites.ndim == 1 else int(self.elites.shape[0])


def select_seed(model: EnsembleModel, i: int) -> EnsembleModel:
    """Seed ``i`` of a seed-batched model (drops the leading [S] axis)."""
    if model.num_seeds is None:
        raise ValueError("select_seed: this EnsembleModel has no seed axis (it was trained with num_seeds=None)")
    return jax.tree.map(lambda x: x[i], model)


def layer_sizes(config: EnsembleConfig) -> list[tuple[int, int]]:
    dims = [config.in_dim, *config.hidden, 2 * config.out_dim]
    return list(zip(dims[:-1], dims[1:]))


def init_params(key: Array, config: EnsembleConfig) -> EnsembleParams:
    """Kit init: weights ~ N(0, (1/(2 sqrt(in)))^2) truncated at +-2 absolute (torch default); biases 0.

    The cut sits at >= 15 std for every layer, so a clipped normal is the same distribution to within
    float precision, and it compiles in a fraction of ``jax.random.truncated_normal``'s time on CPU.
    """
    shapes = [(config.num_members, n_in, n_out) for n_in, n_out in layer_sizes(config)]
    sizes = [e * i * o for e, i, o in shapes]
    z = jax.random.normal(key, (sum(sizes),), jnp.float32)  # one draw for all layers: one RNG kernel to compile
    weights, biases, start = [], [], 0
    for shape, size in zip(shapes, sizes):
        std = 1.0 / (2.0 * float(shape[1]) ** 0.5)
        weights.append(jnp.clip(std * z[start : start + size].reshape(shape), -2.0, 2.0))
        biases.append(jnp.zeros((shape[0], shape[2]), jnp.float32))
        start += size
    return EnsembleParams(
        weights=tuple(weights),
        biases=tuple(biases),
        max_logvar=jnp.full((config.out_dim,), config.max_logvar_init, jnp.float32),
        min_logvar=jnp.full((config.out_dim,), config.min_logvar_init, jnp.float32),
    )


@functools.partial(jax.jit, static_argnums=1)  # one compiled program instead of op-by-op dispatch
def init_model(key: Array, config: EnsembleConfig) -> EnsembleModel:
    """An untrained model: fresh params, identity scaler, elites = the first ``num_elites`` members."""
    return EnsembleModel(
        params=init_params(key, config),
        scaler_mean=jnp.zeros((config.in_dim,), jnp.float32),
        scaler_std=jnp.ones((config.in_dim,), jnp.float32),
        elites=jnp.arange(config.num_elites, dtype=jnp.int32),
        config=config,
    )


# --------------------------------------------------------------------------------------------------
# Network
# --------------------------------------------------------------------------------------------------


def soft_clamp_logvar(logvar: Array, max_logvar: Array, min_logvar: Array) -> Array:
    """Kit's soft bounds: lv <- max - softplus(max - lv); lv <- min + softplus(lv - min)."""
    logvar = max_logvar - jax.nn.softplus(max_logvar - logvar)
    return min_logvar + jax.nn.softplus(logvar - min_logvar)


def apply_network(params: EnsembleParams, x: Array) -> tuple[Array, Array]:
    """Raw network on standardised inputs. x: [B, in] (shared by all members) or [E, B, in] (one batch per member).

    Returns (mean, logvar), each [E, B, out_dim], logvar soft-clamped.
    """
    num_layers = len(params.weights)
    h = x
    for layer, (w, b) in enumerate(zip(params.weights, params.biases)):
        eq = "bi,eio->ebo" if h.ndim == 2 else "ebi,eio->ebo"
        h = jnp.einsum(eq, h, w) + b[:, None, :]
        if layer < num_layers - 1:
            h = jax.nn.swish(h)
    mean, logvar = jnp.split(h, 2, axis=-1)
    return mean, soft_clamp_logvar(logvar, params.max_logvar, params.min_logvar)


def scale_inputs(model: EnsembleModel, inputs: Array) -> Array:
    return (inputs - model.scaler_mean) / model.scaler_std


def predict(
    model: EnsembleModel, obs: Array, act: Array, members: Array | None = None, dtype: jnp.dtype | None = None
) -> tuple[Array, Array]:
    """Per-member Gaussian over the targets. obs [B, obs_dim], act [B, act_dim] -> (mean, logvar) [E, B, out_dim].

    Any leading batch shape works: obs [..., obs_dim] gives [E, ..., out_dim].
    Forward model: targets are [s' - s, r]. Reverse model (obs = s'): targets are s - s'.
    ``members``: compute only these members (e.g. ``model.elites``), in that order: [len(members), ...].
    ``dtype``: run the network in it (e.g. bfloat16: its GEMMs, Swish passes and outputs; the inputs are
    standardised in float32 first). None: the parameters' float32, the reference.
    """
    _check_step_inputs(model, obs, act)
    lead = obs.shape[:-1]
    x = scale_inputs(model, jnp.concatenate([obs, act], axis=-1)).reshape(-1, model.config.in_dim)
    params = model.params
    if members is not None:  # each member is its own network: skipping the others changes none of them
        params = params.replace(
            weights=tuple(w[members] for w in params.weights), biases=tuple(b[members] for b in params.biases)
        )
    if dtype is not None:
        x, params = x.astype(dtype), jax.tree.map(lambda a: a.astype(dtype), params)
    mean, logvar = apply_network(params, x)
    shape = (mean.shape[0], *lead, model.config.out_dim)
    return mean.reshape(shape), logvar.reshape(shape)


# --------------------------------------------------------------------------------------------------
# Steps
# --------------------------------------------------------------------------------------------------


def _split_outputs(model: EnsembleModel, obs: Array, out: Array) -> tuple[Array, Array]:
    """[..., out_dim] prediction -> (obs + delta, reward or zeros)."""
    od = model.config.obs_dim
    next_obs = obs + out[..., :od]
    reward = out[..., od] if model.config.with_reward else jnp.zeros(out.shape[:-1], out.dtype)
    return next_obs, reward


def _done(termination_fn: TerminationFn | None, next_obs: Array) -> Array:
    if termination_fn is None:
        return jnp.zeros(next_obs.shape[:-1], bool)
    return jnp.asarray(termination_fn(next_obs), bool).reshape(next_obs.shape[:-1])


def elite_mean_step(
    model: EnsembleModel, obs: Array, act: Array, dtype: jnp.dtype | None = None
) -> tuple[Array, Array]:
    """Deterministic step (COCOA anchors): next_obs = obs + mean over elites of the means; reward likewise.

    Returns (next_obs [B, obs_dim], reward [B]); reward is zeros for a model without reward. For the reverse
    model the returned "next_obs" is the previous state s = s' + predicted (s - s'). ``dtype``: the
    elites' network in it (``predict``); their mean and the state update stay in ``obs``'s float32, so
    only the predicted change carries the lower precision.
    """
    mean, _ = predict(model, obs, act, members=model.elites, dtype=dtype)  # the elites only: 5 of 7 members' work
    return _split_outputs(model, obs, mean.astype(obs.dtype).mean(axis=0))


def deterministic_step(
    model: EnsembleModel, obs: Array, act: Array, termination_fn: TerminationFn | None = None
) -> tuple[Array, Array, dict]:
    """``elite_mean_step`` plus ``info = {"done": bool [B]}`` from ``termination_fn(next_obs)`` (False if None)."""
    next_obs, reward = elite_mean_step(model, obs, act)
    return next_obs, reward, {"done": _done(termination_fn, next_obs)}


def mopo_penalty_from_logvar(logvar: Array) -> Array:
    """MOPO aleatoric penalty: max over ALL members of the L2 norm of the std over every output dim. [E,B,out]->[B]."""
    return jnp.max(jnp.linalg.norm(jnp.exp(0.5 * logvar), axis=-1), axis=0)


def mopo_penalty(model: EnsembleModel, obs: Array, act: Array) -> Array:
    """MOPO's uncertainty u(s, a) = max_e ||sigma_e(s, a)||_2 over all members (reward std included). -> [B]."""
    _, logvar = predict(model, obs, act)
    return mopo_penalty_from_logvar(logvar)


def sample_step(
    model: EnsembleModel,
    obs: Array,
    act: Array,
    key: Array,
    termination_fn: TerminationFn | None = None,
    penalty_coef: float | Array = 0.0,
) -> tuple[Array, Array, dict]:
    """Stochastic step (MOPO / MOBILE rollouts, reverse anchor trajectories).

    Each row draws one elite uniformly and samples [delta, r] ~ N(mu_e, sigma_e^2) (the reward is sampled too).
    The returned reward is ``r - penalty_coef * u`` with u the MOPO penalty (penalty_coef=0: unpenalised).

    Returns (next_obs [B, obs_dim], reward [B], info) with info:
      done [B] bool (termination_fn(next_obs), False if None), penalty [B] (u), raw_reward [B], elite [B] int32.
    """
    k_elite, k_noise = jax.random.split(key)
    mean, logvar = predict(model, obs, act)  # [E, *lead, out]
    lead = obs.shape[:-1]
    member = model.elites[jax.random.randint(k_elite, lead, 0, model.config.num_elites)]
    pick = lambda x: jnp.take_along_axis(x, member[None, ..., None], axis=0)[0]  # row-wise member choice
    mu, std = pick(mean), jnp.exp(0.5 * pick(logvar))  # [*lead, out]
    sample = mu + std * jax.random.normal(k_noise, mu.shape, mu.dtype)
    next_obs, raw_reward = _split_outputs(model, obs, sample)
    penalty = mopo_penalty_from_logvar(logvar)
    reward = raw_reward - penalty_coef * penalty
    info = {"done": _done(termination_fn, next_obs), "penalty": penalty, "raw_reward": raw_reward, "elite": member}
    return next_obs, reward, info


def sample_next_obs(model: EnsembleModel, obs: Array, act: Array, num_samples: int, key: Array) -> Array:
    """MOBILE's ``sample_next_obss``: ``num_samples`` Gaussian draws from every elite, reward dim dropped.

    Returns [num_samples, num_elites, B, obs_dim] next states (s + delta sample).
    """
    mean, logvar = predict(model, obs, act, members=model.elites)
    od = model.config.obs_dim
    mu = mean[..., :od] + obs  # [K, B, od]
    std = jnp.exp(0.5 * logvar[..., :od])
    noise = jax.random.normal(key, (num_samples, *mu.shape), mu.dtype)
    return mu + std * noise


def _check_step_inputs(model: EnsembleModel, obs: Array, act: Array) -> None:
    c = model.config
    if model.num_seeds is not None:
        raise ValueError(
            f"this EnsembleModel has a seed axis [S={model.num_seeds}]: jax.vmap the step over it "
            "(in_axes=(0, ...)) or take one seed with select_seed(model, i)"
        )
    if obs.shape[-1] != c.obs_dim or act.shape[-1] != c.act_dim or obs.shape[:-1] != act.shape[:-1]:
        raise ValueError(
            f"dynamics inputs: expected obs [..., {c.obs_dim}] and act [..., {c.act_dim}] with the same batch shape, "
            f"got obs {tuple(obs.shape)} and act {tuple(act.shape)}"
        )
