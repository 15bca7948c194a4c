"""Pick and ship the behaviour policies of one SAC run (D4RL's dataset definitions: Fu et al. 2020, and the
D4RL wiki as quoted in ``Farama-Foundation/D4RL`` issue #119).

* Every checkpoint is evaluated in gymnasium's C MuJoCo (the simulator the datasets are collected in),
  with sampled actions (the collection policy) and with the mean action.
* expert, ``expert_rule="final"`` (default): the final checkpoint (D4RL's "trained to completion"), or with
  ``expert_checkpoint`` an earlier one, i.e. the run treated as stopped there (recorded in the card).
  ``"d4rl_target"``: the checkpoint whose data would match D4RL v2's expert statistics (return within ±3
  points, episode length within 20 %), scored as the medium candidates are; for a run whose late
  policies sit above D4RL's expert data (walker2d) or swing between checkpoints.
* medium, ``medium_rule="d4rl_target"`` (default, generator version 2): the checkpoint whose data would
  match D4RL v2's medium statistics (:mod:`cocoa_jax.behavior.target_select`). ``"third_of_expert"``
  (version 1): the checkpoint up to the expert whose stochastic return is closest to one third of the
  expert's, the D4RL wiki's wording (earliest on ties).
* ``keep_expert``: ship only medium and its replay sequence (a run trained for its medium, e.g. at a lower
  UTD so that its buffer reaches D4RL's medium-replay size), leaving the shipped expert in place.
  ``keep_medium``: the converse, ship only the expert (a run trained for its expert), leaving the shipped
  medium, its replay sequence and ``replay.json`` in place.
* medium-replay: the run's replay buffer at the medium checkpoint held ``buffer_histogram`` rows per
  producing checkpoint. The buffer itself is too large to ship, so ``replay_sequence`` checkpoints over
  [0, medium) are shipped (:func:`replay_segments`), each producer's rows are assigned to the nearest
  shipped checkpoint, and ``replay.json`` records the resulting segments (random warm-up first).
"""

from __future__ import annotations

import dataclasses
import json
import multiprocessing
import pathlib

import numpy as np

from cocoa_jax.behavior import policy_io
from cocoa_jax.behavior.returns import numpy_policy_returns
from cocoa_jax.behavior.sac import read_log
from cocoa_jax.behavior.target_select import NoCheckpointInBand, TargetRule, buffer_prediction, pick_by_target
from cocoa_jax.data.tasks import normalized_score

MEDIUM_RULES = ("d4rl_target", "third_of_expert")
EXPERT_RULES = ("final", "d4rl_target")


def _eval_one(args):
    env, path, episodes, seed = args
    policy = policy_io.NumpyPolicy({k: v for k, v in np.load(path).items()})
    sto = numpy_policy_returns(env, policy, episodes, seed=seed)
    det = numpy_policy_returns(env, policy, max(1, episodes // 2), seed=seed, deterministic=True)
    return float(sto.mean()), float(sto.std()), float(det.mean())


def evaluate_checkpoints(
    run_dir: str | pathlib.Path,
    env: str,
    episodes: int = 10,
    seed: int = 1000,
    workers: int | None = None,
    skip: frozenset[int] = frozenset(),
) -> list[dict]:
    """C MuJoCo returns of every ``checkpoints/ckpt_XXXX.npz`` of a run (but those in ``skip``), in
    parallel processes."""
    found = sorted((pathlib.Path(run_dir) / "checkpoints").glob("ckpt_*.npz"))
    if not found:
        raise FileNotFoundError(f"{run_dir}/checkpoints: no ckpt_*.npz (did experiments.train_behavior run?)")
    paths = [p for p in found if int(p.stem.split("_")[1]) not in skip]
    if not paths:
        return []
    jobs = [(env, str(p), episodes, seed) for p in paths]
    workers = workers or min(len(jobs), multiprocessing.cpu_count())
    if workers > 1:
        with multiprocessing.get_context("fork").Pool(workers) as pool:
            results = pool.map(_eval_one, jobs)
    else:
        results = [_eval_one(j) for j in jobs]
    return [
        {"checkpoint": int(p.stem.split("_")[1]), "return_mean": m, "return_std": s, "deterministic_mean": d}
        for p, (m, s, d) in zip(paths, results)
    ]


def pick_medium(returns: np.ndarray, expert_index: int) -> int:
    """Index of the checkpoint (before the expert) whose return is closest to a third of the expert's."""
    target = returns[expert_index] / 3.0
    return int(np.argmin(np.abs(returns[: expert_index + 1] - target)))  # argmin: earliest on ties


REPLAY_POINTS = ("midpoints", "endpoints")


def replay_segments(
    histogram: list[int], medium: int, num_shipped: int, points: str = "midpoints"
) -> tuple[list[int], list[dict]]:
    """Shipped checkpoint indices and ``replay.json`` segments from the buffer histogram at ``medium``.

    ``histogram[0]`` = random warm-up rows, ``histogram[i + 1]`` = rows produced with checkpoint i.
    ``points``: "midpoints" (version 2) ships the middle checkpoint of each of ``num_shipped`` equal
    ranges of [0, medium); "endpoints" (version 1) spaces them evenly from 0 to medium - 1, so checkpoint
    0, barely trained, stood in for the rows of the first range, which made the data too weak.
    """
    if points not in REPLAY_POINTS:
        raise ValueError(f"points={points!r}: expected one of {REPLAY_POINTS}")
    producers = [i for i in range(medium) if i + 1 < len(histogram) and histogram[i + 1] > 0]
    k, last = max(1, num_shipped), max(medium - 1, 0)
    if points == "endpoints":
        picks = np.linspace(0, last, k)
    else:
        picks = np.clip((np.arange(k) + 0.5) * medium / k - 0.5, 0, last)
    shipped = sorted({int(round(x)) for x in picks}) if producers else []
    segments = [{"policy": "random", "steps": int(histogram[0])}] if histogram[0] else []
    counts = {s: 0 for s in shipped}
    for i in producers:
        nearest = min(shipped, key=lambda s: (abs(s - i), s))
        counts[nearest] += int(histogram[i + 1])
    for n, s in enumerate(shipped):
        if counts[s]:
            segments.append({"policy": f"replay_{n:02d}", "checkpoint": s, "steps": counts[s]})
    return shipped, segments


def _checkpoint(run_dir: pathlib.Path, index: int) -> pathlib.Path:
    """A run's saved actor ``index``, without its suffix (``.npz`` weights, ``.json`` card)."""
    return run_dir / "checkpoints" / f"ckpt_{index:04d}"


def _choose_medium(run_dir, env, evals, log, expert, medium_rule, target_rule, workers, fixed=None):
    """``(medium, scored)``: the medium checkpoint by ``medium_rule`` (or ``fixed``, with the full scores a
    previous selection left in ``medium_selection.json``); under d4rl_target, its full score replaces its
    screen in ``evals`` (what the card records) and every candidate's goes to ``medium_selection.json``."""
    if fixed is None and medium_rule == "third_of_expert":
        return pick_medium(np.array([e["return_mean"] for e in evals]), expert), []
    lines = [log[k] for k in sorted(log)]
    candidates = evals[: expert + 1]
    extra = dict(buffers=[buffer_prediction(lines, e["checkpoint"]) for e in candidates])
    return _choose_by_target(run_dir, env, evals, log, candidates, "medium", target_rule, workers, fixed, extra)


def _choose_by_target(run_dir, env, evals, log, candidates, kind, target_rule, workers, fixed, extra=None):
    """``(index, scored)`` by :func:`pick_by_target` for ``kind`` among ``candidates`` (or ``fixed``), with
    every candidate's full score kept in ``<kind>_selection.json`` and the chosen one's in ``evals``."""
    selection = run_dir / f"{kind}_selection.json"
    before = json.loads(selection.read_text()) if selection.is_file() else []
    if fixed is not None:
        index, scored = fixed, before
    else:
        paths = [f"{_checkpoint(run_dir, e['checkpoint'])}.npz" for e in candidates]
        rows = [int(sum(log[e["checkpoint"]]["buffer_histogram"])) for e in candidates]
        rule, workers = target_rule or TargetRule(), workers or multiprocessing.cpu_count()
        try:
            index, scored = pick_by_target(
                env, candidates, paths, rows, rule, workers, known=before, kind=kind, **(extra or {})
            )
        except NoCheckpointInBand as e:
            _keep_scores(selection, before, e.table)  # the scores that took the time are kept
            raise
        _keep_scores(selection, before, scored)
    chosen = next((r for r in scored if r["checkpoint"] == index), None)
    if chosen is not None:
        evals[index] = {
            **evals[index],
            **{k: chosen[k] for k in ("return_mean", "return_std", "episodes")},
            "deterministic_mean": chosen["deterministic_return_mean"],
        }
    return index, scored


def _keep_scores(path: pathlib.Path, before: list[dict], table: list[dict]) -> None:
    """``<kind>_selection.json``: this call's table, then earlier rows of checkpoints it did not score (a
    later call with more candidates or a longer run reuses them)."""
    new = {r["checkpoint"] for r in table}
    rows = sorted(table + [r for r in before if r["checkpoint"] not in new], key=lambda r: r["checkpoint"])
    path.write_text(json.dumps(rows, indent=1))


def _screen(run_dir: pathlib.Path, env: str, episodes: int, workers: int | None, reuse: bool) -> list[dict]:
    """Every checkpoint's screen, written to ``cpu_eval.json`` (``reuse``: keep that file's and screen the rest)."""
    saved = run_dir / "cpu_eval.json"
    evals = json.loads(saved.read_text()) if reuse and saved.is_file() else []
    evals += evaluate_checkpoints(
        run_dir, env, episodes, workers=workers, skip=frozenset(e["checkpoint"] for e in evals)
    )
    evals.sort(key=lambda e: e["checkpoint"])
    saved.write_text(json.dumps(evals, indent=1))
    return evals


def _ship_checkpoint(run_dir, env, index, name, scores, root, episodes, notes) -> dict:
    """Write checkpoint ``index`` as policy ``name`` with its card (``scores``: its evaluation) into ``root``."""
    src = _checkpoint(run_dir, index)
    policy = policy_io.NumpyPolicy(dict(np.load(f"{src}.npz")))
    base = policy_io.PolicyCard.from_json(pathlib.Path(f"{src}.json").read_text())
    card = dataclasses.replace(
        base,
        name=name,
        generator_version=policy_io.GENERATOR_VERSION,  # the version it ships in, not the run's
        eval_return_mean=scores["return_mean"],
        eval_return_std=scores["return_std"],
        eval_episodes=int(scores.get("episodes", episodes)),
        normalized_score=float(normalized_score(env, scores["return_mean"])),
        deterministic_return_mean=scores["deterministic_mean"],
        notes=f"SAC run {run_dir.name}; checkpoint {index} {notes}",
    )
    policy_io.save_policy(policy, card, root)
    return json.loads(card.to_json())


def _stop_note(expert: int, final: int) -> str:
    return "" if expert == final else f" (expert: checkpoint {expert}, the run treated as stopped there)"


def _shipped(root, expert: dict, medium: dict, medium_scored, expert_scored, replay: dict) -> dict:
    """What ``select_and_ship`` returns: the two cards, every scored candidate, the replay manifest, the size."""
    total = policy_io.shipped_policy_bytes(root)
    return {
        "expert": expert,
        "medium": medium,
        "medium_candidates": medium_scored,
        "expert_candidates": expert_scored,
        "replay": replay,
        "shipped_bytes": total,
        "within_limit": total < policy_io.MAX_SHIPPED_BYTES,
    }


def _ship_expert_only(run_dir, env, expert, final, evals, root, episodes, expert_rule, expert_scored, medium) -> dict:
    """``keep_medium``: replace the shipped expert by checkpoint ``expert`` of this run; the medium (``medium``:
    its card), its replay policies and ``replay.json`` (of another run) stay as they are."""
    stop = _stop_note(expert, final)
    notes = f"of {final}{stop}; expert rule {expert_rule}; medium kept; evaluated in gymnasium C MuJoCo"
    for old in (root / env).glob("expert.*"):
        old.unlink()
    card = _ship_checkpoint(run_dir, env, expert, "expert", evals[expert], root, episodes, notes)
    replay = json.loads((root / env / "replay.json").read_text())
    return _shipped(root, card, json.loads(medium.to_json()), [], expert_scored, replay)


def select_and_ship(
    run_dir: str | pathlib.Path,
    env: str,
    *,
    policy_dir=None,
    episodes: int = 10,
    replay_sequence: int = 8,
    workers: int | None = None,
    seed: int = 0,
    expert_checkpoint: int | None = None,
    medium_rule: str = "d4rl_target",
    target_rule: TargetRule | None = None,
    keep_expert: bool = False,
    expert_rule: str = "final",
    expert_target_rule: TargetRule | None = None,
    replay_points: str = "midpoints",
    medium_checkpoint: int | None = None,
    reuse_evals: bool = False,
    keep_medium: bool = False,
) -> dict:
    """Evaluate, pick expert/medium/replay sequence and write them with cards into ``policy_dir``.

    ``expert_checkpoint``: ship this checkpoint as the expert instead of the one ``expert_rule`` picks (a
    run whose last policies fall, e.g. walker2d past 1.9M steps; see DATASETS.md). ``expert_target_rule``:
    how ``expert_rule="d4rl_target"`` scores its candidates (default: ``TargetRule()``).
    ``medium_checkpoint``: ship this one as the medium, e.g. a selection made before, whose full scores
    ``medium_selection.json`` keeps.
    ``reuse_evals``: keep the screen a previous call wrote to ``cpu_eval.json`` and screen only the
    checkpoints it lacks (a run extended since). ``keep_medium``: ship only the expert (module docstring)."""
    if medium_rule not in MEDIUM_RULES:
        raise ValueError(f"medium_rule={medium_rule!r}: expected one of {MEDIUM_RULES}")
    if expert_rule not in EXPERT_RULES:
        raise ValueError(f"expert_rule={expert_rule!r}: expected one of {EXPERT_RULES}")
    if keep_expert and expert_rule != "final":
        raise ValueError(f"keep_expert ships no expert: expert_rule={expert_rule!r} has nothing to choose")
    if keep_medium and (keep_expert or medium_checkpoint is not None):
        raise ValueError("keep_medium ships only the expert: keep_expert and medium_checkpoint are for the medium")
    run_dir = pathlib.Path(run_dir)
    root = pathlib.Path(policy_dir) if policy_dir is not None else policy_io.POLICY_DIR
    kept_medium = policy_io.load_policy(env, "medium", root)[1] if keep_medium else None  # refused if none ships
    log = {line["checkpoint"]: line for line in read_log(run_dir)}
    evals = _screen(run_dir, env, episodes, workers, reuse_evals)
    final = len(evals) - 1
    if expert_checkpoint is not None and not 0 <= expert_checkpoint <= final:
        raise ValueError(f"expert_checkpoint={expert_checkpoint}: {run_dir}/checkpoints holds 0..{final}")
    expert, expert_scored = final if expert_checkpoint is None else expert_checkpoint, []
    if expert_rule == "d4rl_target":
        expert, expert_scored = _choose_by_target(
            run_dir, env, evals, log, evals, "expert", expert_target_rule, workers, expert_checkpoint
        )
    if kept_medium is not None:
        return _ship_expert_only(
            run_dir, env, expert, final, evals, root, episodes, expert_rule, expert_scored, kept_medium
        )
    if medium_checkpoint is not None and not 0 <= medium_checkpoint <= expert:
        raise ValueError(f"medium_checkpoint={medium_checkpoint}: expected 0..{expert} (up to the expert)")
    medium, scored = _choose_medium(
        run_dir, env, evals, log, expert, medium_rule, target_rule, workers, medium_checkpoint
    )
    shipped, segments = replay_segments(log[medium]["buffer_histogram"], medium, replay_sequence, replay_points)

    kept = json.loads(policy_io.load_policy(env, "expert", root)[1].to_json()) if keep_expert else None
    env_dir = root / env
    env_dir.mkdir(parents=True, exist_ok=True)
    for old in env_dir.glob("*"):
        if not (keep_expert and old.stem == "expert"):
            old.unlink()  # a new run replaces the whole set, so replay.json never mixes runs

    stop_note = "" if keep_expert else _stop_note(expert, final)
    # a fixed medium says so: the rule's own pick from the same scores may be another checkpoint
    how = f"medium rule {medium_rule}" if medium_checkpoint is None else f"medium fixed at checkpoint {medium}"
    notes = f"{stop_note}; {how}; expert rule {expert_rule}; evaluated in gymnasium C MuJoCo"

    def ship(index: int, name: str) -> dict:
        return _ship_checkpoint(run_dir, env, index, name, evals[index], root, episodes, f"of {final}{notes}")

    cards = {"medium": ship(medium, "medium"), "expert": kept if kept is not None else ship(expert, "expert")}
    for n, s in enumerate(shipped):
        cards[f"replay_{n:02d}"] = ship(s, f"replay_{n:02d}")
    manifest = {
        "env": env,
        "iteration_steps": 1000,
        "medium_checkpoint": medium,
        "buffer_rows": int(sum(log[medium]["buffer_histogram"])),
        "segments": segments,
        "note": "rows the SAC replay buffer held at the medium checkpoint, per producing checkpoint, "
        "assigned to the nearest shipped checkpoint (see DATASETS.md)",
    }
    (env_dir / "replay.json").write_text(json.dumps(manifest, indent=1, sort_keys=True) + "\n")
    return _shipped(root, cards["expert"], cards["medium"], scored, expert_scored, manifest)
