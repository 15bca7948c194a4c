"""Pick the medium (or expert) checkpoint of a SAC run so that its datasets reproduce D4RL v2's statistics.

D4RL describes its medium policy as stopped early at "about a third of the expert"; its files say
otherwise (medium raw return / expert raw return: halfcheetah 0.45, hopper 0.40, walker2d 0.58), and no
finer rule was published. This rule targets the files themselves, from :mod:`cocoa_jax.data.d4rl_targets`:

1. every checkpoint is screened on a few episodes (``select.evaluate_checkpoints``);
2. the ``candidates`` checkpoints nearest to D4RL's dataset-mean normalised return are scored on at
   least ``min_episodes`` episodes, more until the standard error is under ``max_standard_error``
   points (C MuJoCo, sampled actions, as the data are collected), and on ``deterministic_episodes``
   with the mean action;
3. a candidate is *in band* when its mean is within the task's tolerance (±3 points) and its mean
   episode length within 20 % of D4RL's. Among those, the choice prefers a replay buffer (its env steps)
   within 20 % of D4RL's medium-replay size, then one whose training log previews D4RL's medium-replay
   episode count and return (:func:`buffer_prediction`), then a deterministic return at least the sampled
   one (D4RL's signature: a deterministic BC beats its medium data), then a deterministic return for which
   a BC lands within ``BC_TOLERANCE`` of the score a BC reaches on D4RL's file (``bc_level_band``: a BC
   clones the mean action, so it lands near that return, within the offsets we measured), then a spread of
   returns within
   ``SPREAD_TOLERANCE`` of D4RL's (a medium that often falls and often runs far gives data that
   advantage-weighted learners exploit beyond D4RL's), then the mean nearest the target.

The expert rule (``kind="expert"``) is the same with D4RL's expert statistics: in band by return and
episode length, then the mean nearest the target (a replay buffer and D4RL's BC signature are medium facts).

No candidate in band raises :class:`NoCheckpointInBand`, which says whether denser checkpoints (the
curve crosses the band between two saved ones) or another run is needed. A candidate scored before (the
same policy file, by its sha256, under the same scoring settings) keeps its score: scoring is
deterministic, and it is what takes the time when a run is extended or more candidates are asked for.
"""

from __future__ import annotations

import dataclasses
import hashlib
import math
import multiprocessing
import pathlib

import numpy as np

from cocoa_jax.behavior import policy_io
from cocoa_jax.behavior.returns import numpy_policy_episodes
from cocoa_jax.data.d4rl_targets import (
    RELATIVE_TOLERANCE,
    bc_level_band,
    get_target,
    within_absolute,
    within_relative,
)
from cocoa_jax.data.tasks import normalized_score

CHUNK = 50  # episodes per evaluation job (one process steps them together)
SPREAD_TOLERANCE = 0.5  # relative, of the normalised return's std: a preference, not a band


@dataclasses.dataclass(frozen=True)
class TargetRule:
    """How candidates are scored (defaults: the issue's SE < 1 point on 100+ episodes)."""

    candidates: int = 6
    min_episodes: int = 100
    max_episodes: int = 1000
    max_standard_error: float = 1.0  # normalised points
    deterministic_episodes: int = 20
    seed: int = 2000  # evaluation noise; the screen uses another stream
    # medium: candidates only among the checkpoints whose buffer is of D4RL's medium-replay size (±20 %),
    # so that no full score is spent on a medium whose medium-replay file cannot pass
    replay_window: bool = False


KINDS = ("medium", "expert")


class NoCheckpointInBand(RuntimeError):
    """No scored checkpoint meets the target; ``table`` holds every candidate's scores."""

    def __init__(self, message: str, table: list[dict]):
        super().__init__(message)
        self.table = table


def scoring_settings(rule: TargetRule) -> dict:
    """The fields that determine a candidate's score (not which candidates are scored)."""
    return {k: v for k, v in dataclasses.asdict(rule).items() if k not in ("candidates", "replay_window")}


def file_sha256(path: str) -> str:
    return hashlib.sha256(pathlib.Path(path).read_bytes()).hexdigest()


def _episodes(args) -> tuple[np.ndarray, np.ndarray]:
    env, path, episodes, seed, deterministic = args
    policy = policy_io.NumpyPolicy(dict(np.load(path)))
    return numpy_policy_episodes(env, policy, episodes, seed=seed, deterministic=deterministic)


def _run(jobs: list, workers: int) -> list:
    if workers > 1 and len(jobs) > 1:
        with multiprocessing.get_context("fork").Pool(min(workers, len(jobs))) as pool:
            return pool.map(_episodes, jobs)
    return [_episodes(j) for j in jobs]


def score_policy(env: str, path: str, rule: TargetRule, workers: int = 1) -> dict:
    """Sampled-action returns until SE < ``rule.max_standard_error`` (normalised), and deterministic ones."""
    returns, lengths, chunk = np.zeros(0), np.zeros(0, np.int64), 0
    while True:
        need = rule.min_episodes if not len(returns) else _episodes_needed(returns, env, rule) - len(returns)
        if need <= 0 or len(returns) >= rule.max_episodes:
            break
        n_chunks = math.ceil(min(need, rule.max_episodes - len(returns)) / CHUNK)
        jobs = [(env, path, CHUNK, rule.seed + chunk + i, False) for i in range(n_chunks)]
        for r, ln in _run(jobs, workers):
            returns, lengths = np.concatenate([returns, r]), np.concatenate([lengths, ln])
        chunk += n_chunks
    det, _ = _episodes((env, path, rule.deterministic_episodes, rule.seed + 10_000, True))
    norm = normalized_score(env, returns)
    return {
        "episodes": int(len(returns)),
        "return_mean": float(returns.mean()),
        "return_std": float(returns.std()),
        "normalized_mean": float(norm.mean()),
        "normalized_std": float(norm.std()),
        "standard_error": float(norm.std(ddof=1) / math.sqrt(len(norm))),
        "mean_episode_length": float(lengths.mean()),
        "deterministic_return_mean": float(det.mean()),
        "deterministic_normalized": float(normalized_score(env, det.mean())),
    }


SCORE_KEYS = (
    "episodes",
    "return_mean",
    "return_std",
    "normalized_mean",
    "normalized_std",
    "standard_error",
    "mean_episode_length",
    "deterministic_return_mean",
    "deterministic_normalized",
)


def _episodes_needed(returns: np.ndarray, env: str, rule: TargetRule) -> int:
    sd = float(np.std(normalized_score(env, returns), ddof=1))
    return max(rule.min_episodes, math.ceil((sd / rule.max_standard_error) ** 2) + 1)


def judge(score: dict, env: str, env_steps: int, kind: str = "medium") -> dict:
    """The target checks of one scored checkpoint (``env_steps``: its replay buffer's size; medium only)."""
    target = get_target(f"{env}-{kind}-v2")
    # the dataset report's own checks (data.d4rl_targets), so a chosen checkpoint is judged as its data will be
    checks = {
        "gap": score["normalized_mean"] - target.normalized_mean,
        "return_ok": within_absolute(score["normalized_mean"], target.normalized_mean, target.return_tolerance),
        "length_ok": within_relative(score["mean_episode_length"], target.mean_episode_length, RELATIVE_TOLERANCE),
    }
    if kind == "expert":
        return checks
    replay = get_target(f"{env}-medium-replay-v2")
    bc_low, bc_high = bc_level_band(target.task)
    return checks | {
        "replay_ok": within_relative(env_steps, replay.transitions, RELATIVE_TOLERANCE),
        "deterministic_ok": score["deterministic_return_mean"] >= score["return_mean"],
        "bc_level_ok": bc_low <= score["deterministic_normalized"] <= bc_high,
        "spread_ok": within_relative(score["normalized_std"], target.normalized_std, SPREAD_TOLERANCE),
    }


def buffer_prediction(log: list[dict], index: int) -> dict:
    """What the run's buffer held at checkpoint ``index``, from its training log: the training episodes
    that ended up to then and their mean return (MJX, sampled actions; the medium-replay data's preview)."""
    lines = log[: index + 1]
    episodes = sum(int(ln.get("train_episodes", 0)) for ln in lines)
    total = sum(ln["train_episodes"] * ln["train_return"] for ln in lines if ln.get("train_episodes"))
    return {"buffer_episodes": episodes, "buffer_return_mean": total / episodes if episodes else math.nan}


def judge_buffer(buffer: dict, env: str) -> dict:
    """The medium-replay checks the training log can preview: D4RL's episode count (±20 %) and return."""
    replay = get_target(f"{env}-medium-replay-v2")
    norm = float(normalized_score(env, buffer["buffer_return_mean"]))
    return {
        "buffer_normalized": norm,
        "buffer_ok": within_relative(buffer["buffer_episodes"], replay.complete_episodes, RELATIVE_TOLERANCE)
        and within_absolute(norm, replay.normalized_mean, replay.return_tolerance),
    }


def pick_by_target(
    env: str,
    screen: list[dict],
    paths: list[str],
    env_steps: list[int],
    rule: TargetRule,
    workers: int = 1,
    score_fn=None,
    buffers: list[dict] | None = None,
    known: list[dict] | None = None,
    kind: str = "medium",
) -> tuple[int, list[dict]]:
    """``(chosen checkpoint index, table of every scored candidate)`` among ``screen``'s checkpoints, for
    D4RL's ``kind`` (medium or expert) dataset (``score_fn(env, path, rule, workers)``: :func:`score_policy`'s
    dict; ``buffers``: each checkpoint's :func:`buffer_prediction`, whose checks rank after the replay size;
    ``known``: rows of an earlier table, reused for a candidate with the same policy sha256 and
    :func:`scoring_settings`)."""
    if kind not in KINDS:
        raise ValueError(f"kind={kind!r}: expected one of {KINDS}")
    target = get_target(f"{env}-{kind}-v2").normalized_mean
    screened = np.array([normalized_score(env, e["return_mean"]) for e in screen])
    distance = np.abs(screened - target)
    if rule.replay_window and kind == "medium":
        size = get_target(f"{env}-medium-replay-v2").transitions
        fits = np.array([within_relative(s, size, RELATIVE_TOLERANCE) for s in env_steps])
        if not fits.any():
            raise NoCheckpointInBand(f"{env}: no checkpoint's buffer is within 20 % of D4RL's {size:,} rows", [])
        distance = np.where(fits, distance, np.inf)
    order = [j for j in np.argsort(distance, kind="stable")[: rule.candidates] if np.isfinite(distance[j])]
    settings = scoring_settings(rule)
    table = []
    for i in sorted(int(j) for j in order):
        sha = file_sha256(paths[i]) if pathlib.Path(paths[i]).is_file() else None
        before = next(
            (r for r in known or [] if sha and r.get("policy_sha256") == sha and r.get("scoring") == settings), None
        )
        s = before if before is not None else (score_fn or score_policy)(env, paths[i], rule, workers)
        s = {k: s[k] for k in SCORE_KEYS}
        row = {"checkpoint": i, "env_steps": env_steps[i], **s, **judge(s, env, env_steps[i], kind)}
        if buffers is not None and kind == "medium":
            row |= {**buffers[i], **judge_buffer(buffers[i], env)}
        table.append(row | {"policy_sha256": sha, "scoring": settings})
    in_band = [r for r in table if r["return_ok"] and r["length_ok"]]
    if not in_band:
        raise NoCheckpointInBand(_advice(env, table, target, kind), table)
    best = min(
        in_band,
        key=lambda r: (
            not r.get("replay_ok", True),
            not r.get("buffer_ok", True),
            not r.get("deterministic_ok", True),
            not r.get("bc_level_ok", True),
            not r.get("spread_ok", True),
            abs(r["gap"]),
        ),
    )
    return best["checkpoint"], table


def _advice(env: str, table: list[dict], target: float, kind: str) -> str:
    rows = "; ".join(
        f"checkpoint {r['checkpoint']}: {r['normalized_mean']:.1f} (length {r['mean_episode_length']:.0f})"
        for r in table
    )
    below = [r["checkpoint"] for r in table if r["gap"] < 0]
    above = [r["checkpoint"] for r in table if r["gap"] > 0]
    crossing = any(b + 1 == a or a + 1 == b for b in below for a in above)
    if crossing:
        fix = "the curve crosses the band between neighbouring checkpoints: rerun with a smaller --checkpoint_every"
    elif not above:
        fix = "the scored checkpoints stay below the band: train longer (a larger --total_steps continues the run)"
    else:
        fix = "the scored checkpoints never cross the band: train another seed or UTD"
    return f"{env}: no {kind} candidate within the target {target:.1f} (±tolerance, length ±20 %): {rows}. {fix}"
