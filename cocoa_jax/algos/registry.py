"""``make_algorithm(name, ...)``: one entry point for BC / CQL / IQL / MOPO / MOBILE, alone or +COCOA.

Adding an algorithm: a module with a config, ``RUN_DEFAULTS``, ``init``, ``make_update``, ``make_act``,
``policy_params``, optionally ``make_collect`` (model rollouts) and ``task_settings(task, cocoa)``
(per-task hyperparameters), named in ``_MODULES``. A ``make_update`` that takes ``anchor_fn`` gets it
(an update that makes new states itself, as MOBILE's penalty does, anchors them)."""

from __future__ import annotations

import dataclasses
import inspect
from typing import Any

from cocoa_jax.algos import bc, cql, iql, mobile, mopo
from cocoa_jax.algos.common import AlgoConfig, Algorithm, AnchorFn, RunDefaults

_MODULES = {"bc": bc, "cql": cql, "iql": iql, "mopo": mopo, "mobile": mobile}
CONFIGS: dict[str, type[AlgoConfig]] = {
    "bc": bc.BCConfig,
    "cql": cql.CQLConfig,
    "iql": iql.IQLConfig,
    "mopo": mopo.MOPOConfig,
    "mobile": mobile.MOBILEConfig,
}
ALGORITHMS = tuple(sorted(_MODULES))


def register(name: str, module, config_class: type[AlgoConfig]) -> None:
    """Add an algorithm under ``name``: ``module`` holds ``RUN_DEFAULTS``, ``init``, ``make_update``,
    ``make_act``, ``policy_params`` and optionally ``make_collect``; its configs are ``config_class``.
    The trainer, the checkpoints and the evaluation then take it like the built-in ones."""
    missing = [
        a for a in ("RUN_DEFAULTS", "init", "make_update", "make_act", "policy_params") if not hasattr(module, a)
    ]
    if missing:
        raise ValueError(f"register({name!r}): the module lacks {missing}")
    if not (isinstance(config_class, type) and issubclass(config_class, AlgoConfig)):
        raise ValueError(f"register({name!r}): config_class must be an AlgoConfig subclass, got {config_class!r}")
    _MODULES[name] = module
    CONFIGS[name] = config_class


def registered() -> tuple[str, ...]:
    """The names of every algorithm the registry holds (the built-in ``ALGORITHMS`` and registered ones)."""
    return tuple(sorted(_MODULES))


def _module(name: str):
    key = name.lower() if isinstance(name, str) else name
    if key not in _MODULES:
        raise ValueError(f"unknown algorithm {name!r}: expected one of {list(registered())}")
    return key, _MODULES[key]


def run_defaults(name: str) -> RunDefaults:
    """How the reference run script trains ``name`` (epochs, evaluation episodes, data convention, ...)."""
    return _module(name)[1].RUN_DEFAULTS


def lane_fields(name: str) -> tuple[str, ...]:
    """Config fields of ``name`` that may differ between the lanes of one program (the module's
    ``LANE_FIELDS``: numbers used only arithmetically in the update and rollouts); none if it declares none."""
    return tuple(getattr(_module(name)[1], "LANE_FIELDS", ()))


def run_config(name: str, task: str, cocoa: bool, epochs: int, steps_per_epoch: int, **overrides) -> AlgoConfig:
    """``paper_config`` for a run of ``epochs`` × ``steps_per_epoch`` updates: an LR schedule that spans
    the run (``RunDefaults.schedule_spans_run``) gets the run's length unless ``overrides`` set it."""
    if run_defaults(name).schedule_spans_run:
        overrides.setdefault("num_epochs", epochs)
        overrides.setdefault("steps_per_epoch", steps_per_epoch)
    return paper_config(name, task, cocoa=cocoa, **overrides)


def make_config(name: str, **overrides) -> AlgoConfig:
    """The Kit-default config of ``name`` with ``overrides`` (field names are checked)."""
    key, _ = _module(name)
    cls = CONFIGS[key]
    fields = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(overrides) - fields)
    if unknown:
        raise ValueError(f"unknown {cls.__name__} field(s) {unknown}: expected some of {sorted(fields)}")
    return cls(**overrides)


def paper_config(name: str, task: str = "", cocoa: bool = False, **overrides) -> AlgoConfig:
    """The COCOA paper's setting for ``name`` on ``task`` (Song et al., ICLR 2024, appendix): anchor horizon
    h = 1, except CQL+COCOA on the medium-expert datasets (h = 3); IQL+COCOA expectile 0.6 (IQLConfig's default
    when cocoa=True); the module's per-task settings (``task_settings``: MOPO's λ and h_r, ...). ``overrides``
    win."""
    key, mod = _module(name)
    settings: dict[str, Any] = {"cocoa": cocoa}
    if hasattr(mod, "task_settings"):
        settings.update(mod.task_settings(task, cocoa))
    if cocoa:
        settings["anchor_horizon"] = 3 if (key == "cql" and "medium-expert" in task) else 1
    settings.update(overrides)
    return make_config(key, **settings)


def default_anchor_fn(config: AlgoConfig, act_dim: int, seeker=None) -> AnchorFn:
    """The real anchor-seeking rollout (cocoa_jax.cocoa.anchors) with h = ``config.anchor_horizon``.

    ``seeker``: the π̃ module; default ``SeekerConfig().network(act_dim)`` (obs → 100 → 100, LN, tanh).
    Its params and the forward ensemble go in ``state.cocoa`` (``anchors.CocoaState``).
    """
    from cocoa_jax.cocoa.anchor_seeker import SeekerConfig
    from cocoa_jax.cocoa.anchors import AnchorConfig, make_anchor_fn

    seeker = SeekerConfig(max_action=config.max_action).network(act_dim) if seeker is None else seeker
    return make_anchor_fn(AnchorConfig(horizon=config.anchor_horizon, compute_dtype=config.anchor_dtype), seeker)


def make_algorithm(
    name: str,
    obs_dim: int,
    act_dim: int,
    config: AlgoConfig | None = None,
    anchor_fn: AnchorFn | None = None,
    **overrides,
) -> Algorithm:
    """Bind algorithm ``name`` to a config and sizes.

    ``config`` defaults to ``make_config(name, **overrides)``. For +COCOA, ``anchor_fn`` (what acting uses,
    and what batches are filled with) defaults to the real anchor-seeking rollout
    (:func:`default_anchor_fn`); pass your own ``anchor_fn(cocoa_state, obs, key)`` to change it, and give
    the frozen models to ``init(key, cocoa_state)``.
    """
    key, mod = _module(name)
    if config is None:
        config = make_config(key, **overrides)
    elif overrides:
        raise ValueError("make_algorithm: pass either config= or field overrides, not both")
    if not isinstance(config, CONFIGS[key]):
        raise ValueError(f"algorithm {key!r} needs a {CONFIGS[key].__name__}, got {type(config).__name__}")
    if config.cocoa and anchor_fn is None:
        anchor_fn = default_anchor_fn(config, act_dim)

    def init(rng, cocoa_state: Any = None):
        return mod.init(rng, config, obs_dim, act_dim, cocoa_state)

    return Algorithm(
        name=key,
        config=config,
        obs_dim=obs_dim,
        act_dim=act_dim,
        init=init,
        update=(
            mod.make_update(config, act_dim, anchor_fn=anchor_fn)
            if "anchor_fn" in inspect.signature(mod.make_update).parameters
            else mod.make_update(config, act_dim)
        ),
        act=mod.make_act(config, act_dim, anchor_fn),
        policy_params=mod.policy_params,
        anchor_fn=anchor_fn,
        defaults=mod.RUN_DEFAULTS,
        collect=mod.make_collect(config, obs_dim, act_dim, anchor_fn) if hasattr(mod, "make_collect") else None,
    )
