"""Compiled, seed-vmapped trainer for the dynamics ensemble (OfflineRL-Kit ``EnsembleDynamics.train``).

One epoch is one jitted call: a ``lax.scan`` over minibatches (members batched through the [E, in, out]
weights), then the holdout check, the per-member best-weights snapshot and the early-stopping counter.
With ``num_seeds=S`` the epoch is ``jax.vmap``-ed over S independent training states sharing one dataset.
The host loops over epochs and stops when every seed has stopped; a seed that stopped earlier is frozen
with ``jnp.where(active, new, old)``, so its result equals training that seed alone.

Per seed (``yihaosun1124/OfflineRL-Kit`` ``offlinerlkit/dynamics/ensemble_dynamics.py``, ``train`` / ``learn`` /
``validate``; as ``runamu/compositional-conservatism`` runs it):
  holdout = min(int(N * holdout_ratio), max_holdout) rows of a per-seed random permutation;
  scaler  = per-dim mean / std of the training inputs (std < 1e-12 -> 1);
  rows[e] = bootstrap of the training rows, drawn independently per member, reshuffled every epoch;
  loss    = sum_e [mean((mu - y)^2 exp(-lv)) + mean(lv)] + sum_l wd_l/2 ||W_l||^2
            + logvar_loss_coef * (sum max_lv - sum min_lv);
  a member improves when (best - holdout_mse) / best > improvement_threshold; its weights are snapshotted;
  stop after max_epochs_since_update epochs with no member improving (or at max_epochs);
  elites = the num_elites members with the lowest best holdout MSE; every member returns its best weights.
"""

from __future__ import annotations

import functools
import time
from collections.abc import Callable, Mapping
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct

from cocoa_jax import optim
from cocoa_jax.dynamics.ensemble import (
    EnsembleConfig,
    EnsembleModel,
    EnsembleParams,
    apply_network,
    init_params,
)
from cocoa_jax.optim import sgd_step
from cocoa_jax.prng import key_batch_shape, seed_keys

Array = jax.Array


# --------------------------------------------------------------------------------------------------
# Data helpers
# --------------------------------------------------------------------------------------------------


def make_forward_data(obs, act, next_obs, rew) -> tuple[np.ndarray, np.ndarray]:
    """Forward-model training pairs: inputs concat(s, a), targets [s' - s, r]."""
    obs, act, next_obs = (np.asarray(x, np.float32) for x in (obs, act, next_obs))
    rew = np.asarray(rew, np.float32).reshape(-1, 1)
    return np.concatenate([obs, act], -1), np.concatenate([next_obs - obs, rew], -1)


def make_reverse_data(obs, act, next_obs) -> tuple[np.ndarray, np.ndarray]:
    """Reverse-model training pairs: inputs concat(s', a), targets s - s' (COCOA's ``reverse_ensemble_dynamics.py``)."""
    obs, act, next_obs = (np.asarray(x, np.float32) for x in (obs, act, next_obs))
    return np.concatenate([next_obs, act], -1), obs - next_obs


def as_inputs_targets(config: EnsembleConfig, data) -> tuple[Array, Array]:
    """Accept (inputs, targets), (obs, act, targets) or a D4RL-style dict; check widths against ``config``."""
    if isinstance(data, Mapping):
        missing = [k for k in ("observations", "actions", "next_observations") if k not in data]
        if config.with_reward and "rewards" not in data:
            missing.append("rewards")
        if missing:
            raise KeyError(f"train_ensemble: data dict lacks key(s) {missing}; has {sorted(data)}")
        if config.with_reward:
            inputs, targets = make_forward_data(
                data["observations"], data["actions"], data["next_observations"], data["rewards"]
            )
        else:
            inputs, targets = make_reverse_data(data["observations"], data["actions"], data["next_observations"])
    elif isinstance(data, (tuple, list)) and len(data) == 2:
        inputs, targets = data
    elif isinstance(data, (tuple, list)) and len(data) == 3:
        inputs, targets = jnp.concatenate([jnp.asarray(data[0]), jnp.asarray(data[1])], -1), data[2]
    else:
        raise TypeError(
            "train_ensemble: data must be (inputs, targets), (obs, act, targets) or a dict with keys "
            f"observations/actions/next_observations[/rewards]; got {type(data).__name__}"
        )
    inputs, targets = jnp.asarray(inputs, jnp.float32), jnp.asarray(targets, jnp.float32)
    if inputs.ndim != 2 or inputs.shape[1] != config.in_dim:
        raise ValueError(
            f"train_ensemble: inputs must be [N, obs_dim + act_dim = {config.in_dim}], got {tuple(inputs.shape)}"
        )
    if targets.shape != (inputs.shape[0], config.out_dim):
        raise ValueError(
            f"train_ensemble: targets must be [N={inputs.shape[0]}, out_dim={config.out_dim}] "
            f"(with_reward={config.with_reward}), got {tuple(targets.shape)}"
        )
    return inputs, targets


def holdout_size(config: EnsembleConfig, n: int) -> int:
    """min(int(N * holdout_ratio), max_holdout), as ``EnsembleDynamics.train``."""
    return min(int(n * config.holdout_ratio), config.max_holdout)


# --------------------------------------------------------------------------------------------------
# State
# --------------------------------------------------------------------------------------------------


class TrainState(struct.PyTreeNode):
    """Per-seed training state (the seed-vmapped trainer adds a leading [S] axis)."""

    params: EnsembleParams
    opt_state: Any
    best_weights: tuple[Array, ...]  # per-member snapshot of the best weights ("saved_weight")
    best_biases: tuple[Array, ...]
    best_loss: Array  # [E] best holdout MSE so far (1e10 before the first epoch)
    epochs_since_update: Array  # int32
    epoch: Array  # int32, epochs run so far
    active: Array  # bool, still training
    rows: Array  # int32 [E, T] bootstrap rows (indices into the full dataset)
    holdout_rows: Array  # int32 [H]
    scaler_mean: Array  # [in_dim]
    scaler_std: Array  # [in_dim]
    key: Array  # per-epoch keys are fold_in(key, epoch)


def make_optimizer(config: EnsembleConfig) -> optax.GradientTransformation:
    # torch Adam defaults (betas 0.9/0.999, eps 1e-8); the decay is an explicit loss term, not AdamW.
    return optax.adam(config.lr)


def init_train_state(config: EnsembleConfig, inputs: Array, targets: Array, key: Array) -> TrainState:
    """Holdout split, scaler fit on the training split, bootstrap and params for one seed."""
    del targets
    n = inputs.shape[0]
    n_hold = holdout_size(config, n)
    n_train = n - n_hold
    k_split, k_init, k_boot, k_epoch = jax.random.split(key, 4)
    perm = jax.random.permutation(k_split, n).astype(jnp.int32)
    holdout_rows, train_rows = perm[:n_hold], perm[n_hold:]
    x_train = inputs[train_rows]
    mean = x_train.mean(0)
    std = x_train.std(0)
    std = jnp.where(std < config.scaler_eps, 1.0, std)
    boot = jax.random.randint(k_boot, (config.num_members, n_train), 0, n_train)
    params = init_params(k_init, config)
    e = config.num_members
    return TrainState(
        params=params,
        opt_state=make_optimizer(config).init(params),
        best_weights=params.weights,
        best_biases=params.biases,
        best_loss=jnp.full((e,), 1e10, jnp.float32),
        epochs_since_update=jnp.zeros((), jnp.int32),
        epoch=jnp.zeros((), jnp.int32),
        active=jnp.ones((), bool),
        rows=train_rows[boot],
        holdout_rows=holdout_rows,
        scaler_mean=mean,
        scaler_std=std,
        key=k_epoch,
    )


# --------------------------------------------------------------------------------------------------
# Loss and epoch
# --------------------------------------------------------------------------------------------------


def ensemble_loss(config: EnsembleConfig, params: EnsembleParams, x: Array, y: Array, mask: Array):
    """Kit's training loss on one minibatch. x [E, b, in] (scaled), y [E, b, out], mask [b] (1 = real row).

    The mask stands in for Kit's shorter last minibatch: means run over the real rows only.
    """
    mean, logvar = apply_network(params, x)
    w = (mask / jnp.maximum(mask.sum(), 1.0))[None, :, None] / config.out_dim
    mse_inv = jnp.sum(jnp.square(mean - y) * jnp.exp(-logvar) * w, axis=(1, 2))  # [E]
    var_loss = jnp.sum(logvar * w, axis=(1, 2))
    decay = sum(wd * 0.5 * jnp.sum(jnp.square(wl)) for wd, wl in zip(config.weight_decays, params.weights))
    bounds = config.logvar_loss_coef * (jnp.sum(params.max_logvar) - jnp.sum(params.min_logvar))
    return jnp.sum(mse_inv) + jnp.sum(var_loss) + decay + bounds


def holdout_mse(params: EnsembleParams, state: TrainState, inputs: Array, targets: Array) -> Array:
    """Per-member MSE of the mean on the holdout rows, raw target units. -> [E]."""
    x = (inputs[state.holdout_rows] - state.scaler_mean) / state.scaler_std
    mean, _ = apply_network(params, x)
    return jnp.mean(jnp.square(mean - targets[state.holdout_rows]), axis=(1, 2))


def run_epoch(
    config: EnsembleConfig, state: TrainState, inputs: Array, targets: Array, scan_unroll: int = 1
) -> tuple[TrainState, dict]:
    """One epoch for one seed; a no-op (state returned unchanged) once ``state.active`` is False."""
    e, n_train = state.rows.shape
    bs = config.batch_size
    n_batches = -(-n_train // bs)
    pad = n_batches * bs - n_train

    # --- reshuffle each member's bootstrap rows (Kit's shuffle_rows; same multiset, new order) ---
    perm_keys = jax.random.split(jax.random.fold_in(state.key, state.epoch), e)
    rows = jax.vmap(jax.random.permutation)(perm_keys, state.rows)
    rows = jnp.pad(rows, ((0, 0), (0, pad)))
    rows = rows.reshape(e, n_batches, bs).transpose(1, 0, 2)  # [n_batches, E, bs]
    mask = (jnp.arange(n_batches * bs) < n_train).astype(jnp.float32).reshape(n_batches, bs)

    optimizer = make_optimizer(config)

    def sgd(ts, batch):
        r, m = batch
        x = (inputs[r] - state.scaler_mean) / state.scaler_std

        def batch_loss(p):
            loss = ensemble_loss(config, p, x, targets[r], m)
            return loss, loss

        return sgd_step(ts, optimizer, batch_loss)

    ts, losses = jax.lax.scan(sgd, optim.TrainState(state.params, state.opt_state), (rows, mask), unroll=scan_unroll)
    params, opt_state = ts.params, ts.opt_state

    # --- holdout, per-member snapshots, early-stopping counter ---
    new_loss = holdout_mse(params, state, inputs, targets)
    improved = (state.best_loss - new_loss) / state.best_loss > config.improvement_threshold
    sel = lambda new, old: jnp.where(improved.reshape((e,) + (1,) * (new.ndim - 1)), new, old)
    best_weights = tuple(map(sel, params.weights, state.best_weights))
    best_biases = tuple(map(sel, params.biases, state.best_biases))
    best_loss = jnp.where(improved, new_loss, state.best_loss)
    since = jnp.where(improved.any(), 0, state.epochs_since_update + 1)
    if config.revert_each_epoch:  # COCOA: load_save() after every epoch; max/min logvar are not snapshotted
        params = params.replace(weights=best_weights, biases=best_biases)
    epoch = state.epoch + 1
    stop = since >= config.max_epochs_since_update
    if config.max_epochs is not None:
        stop = stop | (epoch >= config.max_epochs)

    changed = dict(
        params=params,
        opt_state=opt_state,
        best_weights=best_weights,
        best_biases=best_biases,
        best_loss=best_loss,
        epochs_since_update=since,
        epoch=epoch,
    )
    # Freeze seeds that already stopped: under vmap every seed runs the epoch, only active ones keep it.
    old = {k: getattr(state, k) for k in changed}
    changed = jax.tree.map(lambda a, b: jnp.where(state.active, a, b), changed, old)
    new = state.replace(**changed, active=state.active & ~stop)
    metrics = {
        "train_loss": losses.mean(),
        "holdout_mse": new_loss,  # [E], this epoch (before any revert)
        "improved": improved & state.active,
        "active": state.active,  # whether this epoch counted for the seed
    }
    return new, metrics


def finalize(config: EnsembleConfig, state: TrainState) -> EnsembleModel:
    """Every member takes its best weights (Kit load_save); elites = lowest best holdout MSE (stable order)."""
    params = state.params.replace(weights=state.best_weights, biases=state.best_biases)
    elites = jnp.argsort(state.best_loss, stable=True)[: config.num_elites].astype(jnp.int32)
    return EnsembleModel(
        params=params, scaler_mean=state.scaler_mean, scaler_std=state.scaler_std, elites=elites, config=config
    )


# --------------------------------------------------------------------------------------------------
# Driver
# --------------------------------------------------------------------------------------------------


@functools.lru_cache(maxsize=32)
def _compiled(config: EnsembleConfig, n: int, key_aval: jax.ShapeDtypeStruct, num_seeds: int | None, scan_unroll: int):
    """AOT-compiled (init, epoch, finalize) for one config / dataset size / seed count, cached across calls."""
    init_fn = lambda x, y, k: init_train_state(config, x, y, k)
    epoch_fn = lambda s, x, y: run_epoch(config, s, x, y, scan_unroll)
    fin_fn = lambda s: finalize(config, s)
    if num_seeds is not None:
        init_fn = jax.vmap(init_fn, in_axes=(None, None, 0))
        epoch_fn = jax.vmap(epoch_fn, in_axes=(0, None, None))
        fin_fn = jax.vmap(fin_fn)
    x = jax.ShapeDtypeStruct((n, config.in_dim), jnp.float32)
    y = jax.ShapeDtypeStruct((n, config.out_dim), jnp.float32)
    init_c = jax.jit(init_fn).lower(x, y, key_aval).compile()
    state = jax.eval_shape(init_fn, x, y, key_aval)
    epoch_c = jax.jit(epoch_fn, donate_argnums=0).lower(state, x, y).compile()
    fin_c = jax.jit(fin_fn).lower(state).compile()
    return init_c, epoch_c, fin_c


def train_ensemble(
    config: EnsembleConfig,
    data,
    key: Array,
    *,
    num_seeds: int | None = None,
    progress: bool = False,
    progress_fn: Callable[[int, dict], None] | None = None,
    scan_unroll: int = 1,
    desc: str | None = None,
) -> tuple[EnsembleModel, dict]:
    """Train ``num_seeds`` independent ensembles (one if None) to early stop in one compiled program.

    Args:
      config: the ensemble settings (``forward_config`` / ``reverse_config``).
      data: (inputs, targets), (obs, act, targets), or a dict with observations/actions/next_observations
        [/rewards]; a dict is turned into forward or reverse pairs according to ``config.with_reward``.
      key: PRNG key. With ``num_seeds=S``, seed i uses ``jax.random.split(key, S)[i]`` and its result equals
        ``train_ensemble(config, data, jax.random.split(key, S)[i])``; or ``[S]`` keys, one per seed, used
        as they are (so a seed's ensemble need not depend on S).
      progress: show a tqdm bar over epochs.
      progress_fn: called on the host after every epoch with (epoch, metrics as numpy, leading [S] if seeded).
      scan_unroll: ``lax.scan`` unroll of the minibatch loop (speed only).

    Returns:
      (model, info). ``model`` has a leading [S] axis when ``num_seeds`` is given. ``info`` (numpy; leading
      [S] when seeded): epochs, holdout_losses [E] (best per member), elites, holdout_mse (mean over the
      elites' best losses, Kit's logged "holdout_loss"), holdout_rows, history (per epoch, stacked:
      train_loss, holdout_mse [E], improved [E], active), and timings compile_s (0 if ``compile_cached``:
      the compiled program is reused for the same config, dataset size and seed count), setup_s, train_s.
    """
    inputs, targets = _training_data(config, data)
    keys = _train_keys(key, num_seeds)
    key_aval = jax.ShapeDtypeStruct(keys.shape, keys.dtype)

    t0 = time.perf_counter()
    cached = _compiled.cache_info().hits
    init_c, epoch_c, fin_c = _compiled(config, inputs.shape[0], key_aval, num_seeds, scan_unroll)
    timings = {"compile_s": time.perf_counter() - t0, "compile_cached": _compiled.cache_info().hits > cached}

    t0 = time.perf_counter()
    state = init_c(inputs, targets, keys)
    jax.block_until_ready(state)
    timings["setup_s"] = time.perf_counter() - t0

    bar = _progress_bar(config, desc) if progress else None
    t0 = time.perf_counter()
    state, history = _epochs_to_early_stop(config, epoch_c, state, inputs, targets, progress_fn, bar)
    model = fin_c(state)
    jax.block_until_ready(model)
    timings["train_s"] = time.perf_counter() - t0
    if bar is not None:
        bar.close()
    return model, _train_info(state, model, history, timings)


def _training_data(config: EnsembleConfig, data) -> tuple[Array, Array]:
    """(inputs, targets) with room for a holdout and a training split."""
    inputs, targets = as_inputs_targets(config, data)
    n = inputs.shape[0]
    n_hold = holdout_size(config, n)
    if n_hold < 1 or n - n_hold < 1:
        raise ValueError(
            f"train_ensemble: {n} rows give a holdout of {n_hold} (holdout_ratio={config.holdout_ratio}, "
            f"max_holdout={config.max_holdout}); need at least one holdout and one training row"
        )
    return inputs, targets


def _train_keys(key: Array, num_seeds: int | None) -> Array:
    """Raw key data: ``[S]`` seed keys when seeded, else the one key."""
    if jnp.issubdtype(key.dtype, jax.dtypes.prng_key):  # typed key -> raw key data, one compiled program for both
        key = jax.random.key_data(key)
    if num_seeds is not None:
        return seed_keys(key, num_seeds, "train_ensemble")
    if key_batch_shape(key):
        raise ValueError(f"train_ensemble: key must be one PRNG key, got keys of shape {key_batch_shape(key)}")
    return key


def _progress_bar(config: EnsembleConfig, desc: str | None):
    from tqdm.auto import tqdm

    return tqdm(desc=desc or ("reverse dynamics" if not config.with_reward else "dynamics"), unit="epoch")


def elite_holdout_mse(holdout_mse: np.ndarray, num_elites: int) -> np.ndarray:
    """The mean of the ``num_elites`` lowest members' holdout MSE (last axis: members), as the bar shows it."""
    return np.sort(holdout_mse, axis=-1)[..., :num_elites].mean(-1)


def _epochs_to_early_stop(
    config: EnsembleConfig,
    epoch_c: Callable,
    state: TrainState,
    inputs: Array,
    targets: Array,
    progress_fn: Callable[[int, dict], None] | None,
    bar,
) -> tuple[TrainState, list[dict]]:
    """Run compiled epochs until every seed has stopped; returns the state and each epoch's metrics."""
    history = []
    while True:
        state, metrics = epoch_c(state, inputs, targets)
        metrics = jax.device_get(metrics)  # one small host sync per epoch decides the loop
        history.append(metrics)
        active = np.asarray(jax.device_get(state.active))
        if progress_fn is not None:
            progress_fn(len(history), metrics)
        if bar is not None:
            elite_mse = elite_holdout_mse(metrics["holdout_mse"], config.num_elites)
            bar.set_postfix(holdout=np.array2string(np.atleast_1d(elite_mse), precision=4), training=int(active.sum()))
            bar.update(1)
        if not active.any():
            return state, history


def _train_info(state: TrainState, model: EnsembleModel, history: list[dict], timings: dict) -> dict:
    """``train_ensemble``'s info (numpy): per-member best losses, elites, per-epoch history, timings."""
    best = np.asarray(state.best_loss)
    elites = np.asarray(model.elites)
    return {
        "epochs": np.asarray(state.epoch),
        "holdout_losses": best,
        "elites": elites,
        "holdout_mse": np.take_along_axis(best, elites, axis=-1).mean(-1),
        "holdout_rows": np.asarray(state.holdout_rows),
        "history": {k: np.stack([h[k] for h in history]) for k in history[0]},
        "setup_s": timings["setup_s"],
        "compile_s": timings["compile_s"],
        "compile_cached": timings["compile_cached"],
        "train_s": timings["train_s"],
    }
