"""Pieces every algorithm shares: run defaults, train states, one SGD step, the per-epoch cosine LR,
anchored batches, acting, and the :class:`Algorithm` record the trainer runs.

Anchors (COCOA) enter an update one way: in the batch (:class:`AnchoredBatch` ``anchors`` /
``next_anchors``), under ``stop_gradient``. Whoever builds the batch fills them: the trainer takes a
dataset's precomputed anchors (``cocoa_jax.cocoa.anchors.DatasetAnchors.take``), computes them on the fly
with :func:`with_anchors`, or reads the anchors a model rollout stored with its rows. One batch of
anchors of s and s' is shared by the actor, critics, target critics and V. Acting (evaluation) computes
the anchors of the current observation with ``anchor_fn(cocoa_state, obs, key)`` (the pure function that
``cocoa_jax.cocoa.anchors.make_anchor_fn`` returns), with the frozen seeker + dynamics in
``PolicyParams.cocoa``.

"Alone" algorithms pass ``anchor=None`` to the networks, which ignore it.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any

import jax
import optax
from flax import struct

from cocoa_jax.data.buffer import Batch
from cocoa_jax.networks import NetConfig, network_defaults
from cocoa_jax.optim import TrainState, adam, init_train_state, sgd_step  # noqa: F401 (the algorithms' toolkit)

Array = jax.Array
Metrics = dict[str, Array]
# anchor_fn(cocoa_state, obs [..., obs_dim], key) -> anchors [..., obs_dim]
AnchorFn = Callable[[Any, Array, Array | None], Array]


# --------------------------------------------------------------------------------------------------
# Run defaults: what an algorithm's reference run script fixes besides the update
# --------------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class RunDefaults:
    """How the reference trains an algorithm (OfflineRL-Kit ``run_example/run_<algo>.py``): the trainer's defaults."""

    epochs: int = 1000  # of steps_per_epoch updates
    eval_episodes: int = 10  # per seed and evaluation
    convention: str = "d4rl"  # how transitions are read (cocoa_jax.data.qlearning_dataset)
    reward_scaling: str | None = None  # "return_range": r·1000/(R_max − R_min) (IQL's MuJoCo scaling)
    # The config's LR schedule spans the run: its ``num_epochs`` / ``steps_per_epoch`` fields are set
    # from the run's unless given.
    schedule_spans_run: bool = False
    cocoa_epochs: int | None = None  # epochs of the +COCOA variant, if the reference trains it otherwise
    # The update or its rollouts need a forward dynamics ensemble (MOPO, MOBILE): the trainer fits one
    # (alone) or takes COCOA's (+COCOA), and hands it to ``init`` in the frozen models.
    needs_dynamics: bool = False

    def __post_init__(self):
        if self.reward_scaling not in (None, "return_range"):
            raise ValueError(f"RunDefaults.reward_scaling={self.reward_scaling!r}: expected None or 'return_range'")

    def epochs_for(self, cocoa: bool) -> int:
        return self.cocoa_epochs if (cocoa and self.cocoa_epochs is not None) else self.epochs


# --------------------------------------------------------------------------------------------------
# Config base
# --------------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class AlgoConfig:
    """Fields every algorithm config has. Frozen, so hashable (usable as a static jit argument)."""

    cocoa: bool = False  # False: "alone"; True: "+COCOA" (bilinear networks fed with anchors)
    anchor_horizon: int = 1  # h of the anchor-seeking rollout (paper: 1; CQL+COCOA medium-expert: 3)
    anchor_dtype: str = "float32"  # its networks' dtype: "float32" (reference) | "bfloat16" (AnchorConfig)
    net: NetConfig | None = None  # None -> networks.network_defaults(algo, cocoa)
    max_action: float = 1.0  # env.action_space.high[0]; 1 for the D4RL Gym tasks

    algo_name = "base"  # class attribute (not a field): key for network_defaults

    def __post_init__(self):
        if self.anchor_horizon < 1:
            raise ValueError(f"{type(self).__name__}.anchor_horizon must be >= 1, got {self.anchor_horizon}")
        if self.anchor_dtype not in ("float32", "bfloat16"):
            raise ValueError(
                f"{type(self).__name__}.anchor_dtype={self.anchor_dtype!r}: expected 'float32' or 'bfloat16'"
            )
        if self.net is not None and self.net.cocoa != self.cocoa:
            raise ValueError(
                f"{type(self).__name__}: cocoa={self.cocoa} but net.cocoa={self.net.cocoa}; they must agree"
            )

    def net_config(self) -> NetConfig:
        return self.net if self.net is not None else network_defaults(self.algo_name, self.cocoa)

    def with_net(self, **changes: Any) -> AlgoConfig:
        """This config with those ``NetConfig`` fields set, e.g. ``compute_dtype="bfloat16"`` or
        ``fused_head=True`` (the same object if they already have those values; the bilinear-block options are
        no-ops for networks without one)."""
        net = self.net_config()
        if all(getattr(net, k) == v for k, v in changes.items()):
            return self
        return dataclasses.replace(self, net=dataclasses.replace(net, **changes))


# --------------------------------------------------------------------------------------------------
# The per-epoch cosine LR (train states and the SGD step: cocoa_jax.optim)
# --------------------------------------------------------------------------------------------------


def cosine_per_epoch(lr: float, num_epochs: int, steps_per_epoch: int) -> optax.Schedule:
    """torch ``CosineAnnealingLR(T_max=num_epochs, eta_min=0)`` stepped once per epoch, as a function of the
    update count: lr0·½(1 + cos(π·e/E)) with e = count // steps_per_epoch, constant within an epoch.

    optax's count is the number of updates already applied, so updates 0..steps_per_epoch-1 use lr0.
    Past ``num_epochs`` the LR stays 0 (optax clamps; torch's closed form would rise again).
    """
    if num_epochs < 1 or steps_per_epoch < 1:
        raise ValueError(
            f"cosine_per_epoch needs num_epochs, steps_per_epoch >= 1, got {num_epochs}, {steps_per_epoch}"
        )
    per_epoch = optax.cosine_decay_schedule(lr, decay_steps=num_epochs, alpha=0.0)
    return lambda count: per_epoch(count // steps_per_epoch)


# --------------------------------------------------------------------------------------------------
# Batches with anchors
# --------------------------------------------------------------------------------------------------


class AnchoredBatch(Batch):  # a flax struct dataclass, as its base
    """A :class:`cocoa_jax.data.Batch` plus optional anchors of ``observations`` / ``next_observations``."""

    anchors: Array | None = None
    next_anchors: Array | None = None


def with_anchors(
    batch: Batch, anchor_fn: AnchorFn, cocoa_state: Any, key: Array | None = None, next_obs: bool = True
) -> AnchoredBatch:
    """Fill ``anchors`` (and ``next_anchors`` if ``next_obs``) with ``anchor_fn``, under ``stop_gradient``."""
    k_obs, k_next = (None, None) if key is None else jax.random.split(key)
    anc = jax.lax.stop_gradient(anchor_fn(cocoa_state, batch.observations, k_obs))
    nxt = jax.lax.stop_gradient(anchor_fn(cocoa_state, batch.next_observations, k_next)) if next_obs else None
    return AnchoredBatch(
        batch.observations, batch.actions, batch.rewards, batch.next_observations, batch.terminals, anc, nxt
    )


def batch_anchors(batch: Batch, cocoa: bool, need_next: bool = True) -> tuple[Array | None, Array | None]:
    """(anchors of s, anchors of s') from the batch; (None, None) when alone.

    The check is made at trace time from the batch structure (None or not), so it is vmap-safe."""
    if not cocoa:
        return None, None
    anc = getattr(batch, "anchors", None)
    nxt = getattr(batch, "next_anchors", None) if need_next else None
    if anc is None or (need_next and nxt is None):
        raise ValueError(
            "a +COCOA update needs anchors in its batch: an AnchoredBatch with `anchors`"
            + (" and `next_anchors`" if need_next else "")
            + " (precomputed DatasetAnchors.take, or with_anchors on the fly)"
        )
    sg = jax.lax.stop_gradient
    return sg(anc), (sg(nxt) if nxt is not None else None)


def real_rows(batch_size: int, real_ratio: float) -> int:
    """Dataset rows in a mixed batch, ``int(batch_size · real_ratio)`` as the Kit's trainer rounds them
    (12 of 256 at 0.05); they come first, the model rows after."""
    return int(batch_size * real_ratio)


def flat_scalars(batch: Batch) -> tuple[Array, Array]:
    """Rewards and terminals as ``[B]`` (datasets store them as [N] or [N, 1])."""
    lead = batch.observations.shape[:-1]
    return batch.rewards.reshape(lead), batch.terminals.reshape(lead)


# --------------------------------------------------------------------------------------------------
# Acting (evaluation)
# --------------------------------------------------------------------------------------------------


class PolicyParams(struct.PyTreeNode):
    """What evaluation needs: actor params and, for +COCOA, the frozen anchor models (or None)."""

    actor: Any
    cocoa: Any = None


def policy_anchors(
    cocoa: bool, anchor_fn: AnchorFn | None, pp: PolicyParams, obs: Array, key: Array | None
) -> Array | None:
    if not cocoa:
        return None
    if anchor_fn is None:
        raise ValueError("acting with a +COCOA policy needs anchor_fn (build the algorithm with anchor_fn=...)")
    return jax.lax.stop_gradient(anchor_fn(pp.cocoa, obs, key))


@dataclasses.dataclass(frozen=True)
class ModelRollouts:
    """An algorithm's model rollouts (MOPO, MOBILE): the trainer's per-seed model buffer and batch mix.

    Every ``every`` updates, ``rollout(state, data, key) -> (rows, valid)`` makes ``[R]`` rows (a
    ``Batch``, or an ``AnchoredBatch`` whose anchors were computed at rollout time) and a ``[R]`` mask of
    the rows to keep; they go into a ring of ``capacity`` rows per seed. Each batch then holds
    :func:`real_rows` dataset rows first and the rest from that ring.

    ``policy(state)`` and ``with_policy(state, policy)``: the part of the state a rollout reads that
    changes during training (the actor's params; the frozen models do not), taken out and put back. With
    them the trainer can checkpoint the ring as the record of its rollouts (``train.model_buffer``);
    without them, as its rows."""

    every: int
    capacity: int
    real_ratio: float
    rollout: Callable
    policy: Callable | None = None
    with_policy: Callable | None = None


@dataclasses.dataclass(frozen=True)
class Algorithm:
    """One algorithm bound to its config and sizes; every function is pure and vmappable over seeds.

    * ``init(key, cocoa_state=None) -> state``
    * ``update(state, batch, key) -> (state, metrics)``; +COCOA batches carry their anchors
    * ``act(policy_params, obs, key, deterministic=True) -> action``
    * ``policy_params(state) -> PolicyParams``
    * ``anchor_fn(cocoa_state, obs, key) -> anchors``: the anchor function act uses, and the trainer
      fills batches with (+COCOA; None alone)
    * ``defaults``: the reference run's epochs, evaluation episodes, data convention, reward scaling
    * ``collect``: model rollouts between blocks of updates (None: the dataset alone)
    """

    name: str
    config: AlgoConfig
    obs_dim: int
    act_dim: int
    init: Callable
    update: Callable
    act: Callable
    policy_params: Callable
    anchor_fn: Callable | None = None
    defaults: RunDefaults = RunDefaults()
    collect: ModelRollouts | None = None
