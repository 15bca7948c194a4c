"""A run's clock (this call's seconds, the run's totals over every call, the time budget) and its bar."""

from __future__ import annotations

import dataclasses
import math
import time
from typing import Any

import numpy as np

# The seconds a run reports, each summed over the calls that made it (a run resumed several times). A call
# counts once it saves a step checkpoint: one that stops between COCOA ensembles does not (config.json's
# "cocoa" record has each ensemble's own seconds).
# eval_s: the evaluations' own seconds; eval_wait_s: the part of them the run waited for (all of them unless
# they ran in the background, beside training). save_s: the step checkpoints' time in the loop (the copy to
# host memory and the wait for the save before; the writing runs beside the next epochs). setup_s: the rest of
# the call's time before its first epoch (loading the data, starting the evaluator, the initial states,
# restoring a checkpoint), less the fit and the anchors.
TIMING_KEYS = (
    "compile_s",
    "train_s",
    "eval_s",
    "eval_wait_s",
    "cocoa_fit_s",
    "anchors_s",
    "save_s",
    "setup_s",
)


def _zero_cost() -> dict:
    return {"timings": dict.fromkeys(TIMING_KEYS, 0.0), "train_epochs": 0, "calls": 0, "wall_s": 0.0}


def _earlier(timings: dict, key: str) -> float:
    """An earlier call's seconds of ``key``; runs saved before eval_wait_s existed waited for every evaluation."""
    return timings.get(key, timings.get("eval_s", 0.0) if key == "eval_wait_s" else 0.0)


@dataclasses.dataclass
class RunClock:
    """This call's seconds by ``TIMING_KEYS``, the earlier calls' totals (restored from the checkpoint),
    and the time budget of this call (``budget_s``; None: none)."""

    budget_s: float | None = None
    start_epoch: int = 0  # the epoch this call resumed from: its next epoch compiles
    t_call: float = dataclasses.field(default_factory=time.perf_counter)
    this_call: dict = dataclasses.field(default_factory=lambda: dict.fromkeys(TIMING_KEYS, 0.0))
    earlier: dict = dataclasses.field(default_factory=_zero_cost)
    slowest_epoch_s: float = 0.0  # of this call's timed (not compiling) epochs, evaluation included
    longest_eval_s: float = 0.0  # of this call's curve-group evaluations

    def add(self, key: str, seconds: float) -> None:
        self.this_call[key] += seconds

    def past_budget(self, next_s: float) -> bool:
        """Whether work taking ``next_s`` seconds, started now, would end past the time budget."""
        return self.budget_s is not None and time.perf_counter() - self.t_call + next_s > self.budget_s

    def run_cost(self, epoch: int) -> dict:
        """The run's totals up to ``epoch``: the earlier calls' and this one's. This call's first epoch
        compiles, so its later ones alone count as timed training epochs."""
        return {
            "timings": {k: _earlier(self.earlier["timings"], k) + self.this_call[k] for k in TIMING_KEYS},
            "train_epochs": self.earlier["train_epochs"] + max(0, epoch - self.start_epoch - 1),
            "calls": self.earlier["calls"] + 1,
            "wall_s": self.earlier["wall_s"] + time.perf_counter() - self.t_call,
        }

    def summary(self, epoch: int, steps_per_epoch: int) -> dict[str, Any]:
        """The summary's timing fields: the run's totals, this call's share, the wall-clock seconds of
        every call (data loading and saving included) and evaluation's share of them, and updates/s per
        seed over every timed epoch of every call."""
        cost = self.run_cost(epoch)
        t = cost["timings"]
        return {
            "timings": t,
            "timings_this_call": dict(self.this_call),
            "calls": cost["calls"],
            "wall_s": cost["wall_s"],
            "eval_share": t["eval_wait_s"] / cost["wall_s"],  # of the wall-clock, waiting for evaluation
            "updates_per_s_per_seed": (
                steps_per_epoch * cost["train_epochs"] / t["train_s"] if t["train_s"] > 0 else None
            ),
        }


def progress_bar(enabled: bool, total: int, initial: int, desc: str, unit: str = "epoch"):
    if not enabled:
        return None
    from tqdm.auto import tqdm

    return tqdm(total=total, initial=initial, desc=desc, unit=unit, dynamic_ncols=True)


def headline(metrics: dict) -> float:
    """The loss shown on the bar: the first of the usual names the algorithm reports."""
    for name in ("critic_loss", "q1_loss", "actor_loss", "bc_loss", "loss"):
        if name in metrics:
            return float(np.mean(metrics[name]))
    return float(np.mean(next(iter(metrics.values())))) if metrics else math.nan
