"""D4RL v2's published per-dataset statistics, and a comparison of a dataset's own statistics with them.

Numbers: D4RL v2 datasets (Fu et al. 2020; Farama-Foundation/D4RL), statistics over complete episodes.
An episode is complete when it ends on ``terminals OR timeouts``; the trailing segment cut by the end of
the file is dropped, and return std is the population std (``np.std``), as those statistics were computed.
Returns are undiscounted sums over one episode; the normalised ones use :func:`cocoa_jax.data.normalized_score`.

Tolerances: the dataset-mean normalised return within ±3 points for random, medium and expert
and ±5 for medium-replay and medium-expert (their returns spread widest); the complete-episode count and
the mean episode length within 20 %; and for medium-replay, whose size is set by how long SAC trained
rather than by a fixed budget, the number of transitions within 20 %. A file of another size than D4RL's
(a small generated one) is held to D4RL's episode count scaled by the ratio of the sizes.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from cocoa_jax.data.d4rl import RawDataset
from cocoa_jax.data.errors import DatasetError
from cocoa_jax.data.tasks import normalized_score, parse_task

RELATIVE_TOLERANCE = 0.2  # episode count, mean episode length, medium-replay size
WIDE_KINDS = ("medium-replay", "medium-expert")  # ±5 normalised points instead of ±3
_EDGE = 1e-9  # a value exactly at the tolerance passes despite float rounding


@dataclasses.dataclass(frozen=True)
class D4RLTarget:
    """D4RL v2's statistics for one task.

    ``approximate`` marks a task where at least one of these values was derived rather than printed by a
    source (an episode count or mean length from a sample count, the pooled medium-expert returns, the
    random-set episode counts); ``approximate_fields`` names them.
    """

    task: str  # e.g. "hopper-medium-v2"
    transitions: int  # rows in the file
    complete_episodes: int
    mean_episode_length: float
    return_mean: float  # raw, over complete episodes
    return_std: float  # raw, population std
    return_min: float  # raw, the worst complete episode
    return_max: float  # raw, the best complete episode
    approximate: bool = False
    approximate_fields: tuple[str, ...] = ()

    @property
    def env(self) -> str:
        return parse_task(self.task).env.name

    @property
    def kind(self) -> str:
        return parse_task(self.task).kind

    @property
    def normalized_mean(self) -> float:
        return float(normalized_score(self.env, self.return_mean))

    @property
    def normalized_std(self) -> float:
        # a std scales by the normaliser's slope only; its offset cancels
        return float(normalized_score(self.env, self.return_std) - normalized_score(self.env, 0.0))

    @property
    def return_tolerance(self) -> float:
        """Allowed |ours − D4RL| of the dataset-mean normalised return, in points."""
        return 5.0 if self.kind in WIDE_KINDS else 3.0

    @property
    def checks_transitions(self) -> bool:
        return self.kind == "medium-replay"


def _t(
    task: str,
    n: int,
    eps: int,
    length: float,
    mean: float,
    std: float,
    extremes: tuple[float, float],
    approx: tuple[str, ...] = (),
) -> D4RLTarget:
    return D4RLTarget(
        f"{task}-v2", n, eps, length, mean, std, *extremes, approximate=bool(approx), approximate_fields=approx
    )


_EPS_LEN = ("complete_episodes", "mean_episode_length")
# medium-expert: pooled medium+expert statistics (the extremes: medium's worst, expert's best episode)
_POOLED = ("transitions", "return_mean", "return_std", "return_min", "return_max")
_POOLED_LEN = _POOLED + ("mean_episode_length",)  # and the mean length derived (hopper, walker2d)

TARGETS: dict[str, D4RLTarget] = {
    t.task: t
    for t in (
        _t("halfcheetah-random", 1_000_000, 1000, 1000.0, -288.8, 80.4, (-526.0, -85.4), _EPS_LEN),
        _t("halfcheetah-medium", 1_000_000, 1000, 1000.0, 4770.3, 355.8, (-310.2, 5309.4)),
        _t("halfcheetah-medium-replay", 202_000, 202, 1000.0, 3093.3, 1680.7, (-638.5, 4985.1)),
        _t("halfcheetah-expert", 1_000_000, 1000, 1000.0, 10656.4, 441.7, (2045.8, 11252.0)),
        _t("halfcheetah-medium-expert", 2_000_000, 2000, 1000.0, 7713.4, 2970.2, (-310.2, 11252.0), _POOLED),
        _t("hopper-random", 1_000_000, 45_239, 22.1, 18.4, 17.5, (2.9, 292.6), _EPS_LEN),
        _t("hopper-medium", 1_000_000, 2186, 457.4, 1422.1, 379.0, (315.9, 3222.4), _EPS_LEN),
        _t("hopper-medium-replay", 402_000, 2041, 197.0, 467.3, 511.0, (-1.4, 3192.9), ("mean_episode_length",)),
        _t("hopper-expert", 1_000_000, 1027, 973.2, 3511.4, 328.6, (1645.3, 3759.1), _EPS_LEN),
        # transitions: 1,999,906 if the medium file came first when stitching, 1,999,494 if the expert one did
        _t("hopper-medium-expert", 1_999_906, 3213, 622.3, 2089.9, 1040.0, (315.9, 3759.1), _POOLED_LEN),
        _t("walker2d-random", 1_000_000, 48_907, 20.4, 1.87, 5.81, (-17.0, 75.0), _EPS_LEN),
        _t("walker2d-medium", 1_000_000, 1190, 840.3, 2852.1, 1095.4, (-6.6, 4226.9), _EPS_LEN),
        _t("walker2d-medium-replay", 302_000, 1093, 276.3, 682.7, 896.0, (-50.2, 4132.0), ("mean_episode_length",)),
        _t("walker2d-expert", 1_000_000, 1000, 999.2, 4920.5, 136.4, (763.4, 5011.7), _EPS_LEN),
        # transitions: 1,999,995 (medium first) or 1,999,214 (expert first)
        _t("walker2d-medium-expert", 1_999_995, 2190, 912.9, 3796.6, 1312.3, (-6.6, 5011.7), _POOLED_LEN),
    )
}


# A deterministic BC's score on D4RL's medium files (CORL, tinkoff-ai/CORL README, BC column): D4RL's
# signature, since BC clones the behaviour policy's mean action and so scores near its deterministic return.
BC_LEVEL: dict[str, float] = {"halfcheetah-medium-v2": 42.40, "hopper-medium-v2": 53.51, "walker2d-medium-v2": 63.23}
BC_TOLERANCE = 6.0  # normalised points
# A BC's last-10 score minus its medium policy's deterministic return, as our BC-signature runs measured it
# (CORL's protocol, 4 seeds; DATASETS.md, "The BC signature"): -2.6 to +3.3 points over four medium files.
BC_OVER_DETERMINISTIC = (-2.6, 3.3)


def bc_level_band(task: str) -> tuple[float, float]:
    """The deterministic returns of a medium policy whose BC lands within ``BC_TOLERANCE`` of ``BC_LEVEL``
    for every offset in ``BC_OVER_DETERMINISTIC``."""
    low, high = BC_OVER_DETERMINISTIC
    return BC_LEVEL[task] - BC_TOLERANCE - low, BC_LEVEL[task] + BC_TOLERANCE - high


def get_target(task: str) -> D4RLTarget:
    try:
        return TARGETS[task]
    except KeyError:
        raise ValueError(f"no D4RL v2 statistics for task {task!r}: expected one of {sorted(TARGETS)}") from None


def _episode_bounds(raw: RawDataset) -> tuple[np.ndarray, np.ndarray]:
    """(start, end-exclusive) of every complete episode; the tail after the last done flag is dropped."""
    done = np.asarray(raw.terminals, bool) | np.asarray(raw.timeouts, bool)
    ends = np.flatnonzero(done) + 1
    starts = np.concatenate([[0], ends[:-1]]).astype(np.int64)
    return starts, ends


def _env_name(raw: RawDataset, env: str | None) -> str:
    if env is not None:
        return env
    recorded = raw.metadata.get("env_name")
    if recorded is None:
        raise DatasetError(f"{raw.source}: no metadata/env_name to normalise returns with; pass env= explicitly")
    return recorded.decode() if isinstance(recorded, bytes) else str(recorded)


def _mean_std(x: np.ndarray) -> tuple[float, float]:
    # no complete episode: NaN, so every comparison on it fails instead of raising
    return (float(np.mean(x)), float(np.std(x))) if x.size else (math.nan, math.nan)


def dataset_statistics(raw: RawDataset, env: str | None = None) -> dict[str, float | int]:
    """Per-file statistics over complete episodes, in the form D4RL's are published.

    ``env`` names the env whose reference scores normalise the returns (default: the file's
    ``metadata/env_name``).
    """
    env = _env_name(raw, env)
    starts, ends = _episode_bounds(raw)
    lengths = (ends - starts).astype(np.float64)
    csum = np.concatenate([[0.0], np.cumsum(np.asarray(raw.rewards, np.float64))])
    returns = csum[ends] - csum[starts]
    norm = np.asarray(normalized_score(env, returns), np.float64)
    ret_mean, ret_std = _mean_std(returns)
    norm_mean, norm_std = _mean_std(norm)
    len_mean, len_std = _mean_std(lengths)
    return {
        "transitions": len(raw),
        "complete_episodes": int(ends.size),
        "steps_in_complete_episodes": int(lengths.sum()),
        "mean_episode_length": len_mean,
        "episode_length_std": len_std,
        "return_mean": ret_mean,
        "return_std": ret_std,
        "return_min": float(returns.min()) if returns.size else math.nan,
        "return_max": float(returns.max()) if returns.size else math.nan,
        "normalized_mean": norm_mean,
        "normalized_std": norm_std,
    }


@dataclasses.dataclass(frozen=True)
class ComparisonRow:
    statistic: str
    ours: float
    d4rl: float
    tolerance: str  # human-readable, e.g. "±3" or "±20 %"; "" for rows shown for information only
    passed: bool | None  # None: not checked


def within_absolute(ours: float, target: float, tol: float) -> bool:
    return abs(ours - target) <= tol + _EDGE * max(1.0, abs(target))


def within_relative(ours: float, target: float, rel: float) -> bool:
    return abs(ours - target) <= rel * abs(target) + _EDGE * max(1.0, abs(target))


def _relative_row(name: str, ours: float, target: float, checked: bool = True) -> ComparisonRow:
    if not checked:
        return ComparisonRow(name, ours, target, "", None)
    return ComparisonRow(
        name, ours, target, f"±{RELATIVE_TOLERANCE:.0%}", within_relative(ours, target, RELATIVE_TOLERANCE)
    )


def _episodes_row(stats: dict[str, float | int], target: D4RLTarget) -> ComparisonRow:
    """The episode count, against D4RL's scaled to our file's size: a file cut shorter (``--size``) holds
    proportionally fewer episodes. Not for medium-replay, whose size is itself a checked statistic."""
    ours = float(stats["complete_episodes"])
    if target.checks_transitions or int(stats["transitions"]) == target.transitions:
        return _relative_row("complete episodes", ours, target.complete_episodes)
    scale = int(stats["transitions"]) / target.transitions
    row = _relative_row("complete episodes", ours, target.complete_episodes * scale)
    return dataclasses.replace(row, tolerance=f"{row.tolerance} (D4RL's × {scale:.4g}, our size / theirs)")


def compare(stats: dict[str, float | int], target: D4RLTarget) -> list[ComparisonRow]:
    """One row per statistic: ours beside D4RL v2's, with pass/fail where the issue sets a tolerance."""
    missing = [
        k for k in ("transitions", "complete_episodes", "mean_episode_length", "normalized_mean") if k not in stats
    ]
    if missing:
        raise KeyError(f"stats lack {missing}: expected the dict dataset_statistics returns")
    tol = target.return_tolerance
    return [
        _relative_row("transitions", float(stats["transitions"]), target.transitions, target.checks_transitions),
        _episodes_row(stats, target),
        _relative_row("mean episode length", float(stats["mean_episode_length"]), target.mean_episode_length),
        ComparisonRow("return mean", float(stats["return_mean"]), target.return_mean, "", None),
        ComparisonRow("return std", float(stats["return_std"]), target.return_std, "", None),
        ComparisonRow(
            "normalised return mean",
            float(stats["normalized_mean"]),
            target.normalized_mean,
            f"±{tol:g}",
            within_absolute(float(stats["normalized_mean"]), target.normalized_mean, tol),
        ),
        ComparisonRow("normalised return std", float(stats["normalized_std"]), target.normalized_std, "", None),
        *_extreme_rows(stats, target),
    ]


def _extreme_rows(stats: dict[str, float | int], target: D4RLTarget) -> list[ComparisonRow]:
    """The best and worst complete episode in normalised points, for information: a file can match D4RL's
    mean and still hold fewer good episodes (a policy weighted towards the best actions then has less to go on)."""
    if "return_max" not in stats:
        return []
    norm = lambda x: float(normalized_score(target.env, float(x)))
    return [
        ComparisonRow("normalised best episode", norm(stats["return_max"]), norm(target.return_max), "", None),
        ComparisonRow("normalised worst episode", norm(stats["return_min"]), norm(target.return_min), "", None),
    ]
