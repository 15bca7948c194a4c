"""The vmapped offline-RL trainer: S seeds of one algorithm, one compiled program per epoch.

* ``config``: :class:`TrainConfig`, the typed run configuration (defaults from the algorithm's
  reference run script);
* ``dataset``: the run's transitions under the algorithm's convention, and their fingerprint;
* ``models``: the frozen models (+COCOA: seeker and dynamics; MOPO / MOBILE: the forward ensemble; fit, restore,
  reuse) and the dataset's anchors;
* ``epoch``: one compiled epoch (nested scans over rollout periods and updates, vmapped over seeds);
* ``lanes``: cells as lanes (several tasks / hyperparameter values × seeds in one program);
* ``curve``: learning-curve snapshot groups, their evaluation keys, the evaluator;
* ``resume``: the checkpoint layout and the resume checks;
* ``progress``: the run's clock (compile/train/eval seconds over every call, the time budget);
* ``loop``: :func:`train`, set up → restore → epochs → finish.
"""

from cocoa_jax.train.config import LaneCell, TrainConfig
from cocoa_jax.train.dataset import load_raw, prepare_transitions
from cocoa_jax.train.epoch import Carry, make_epoch_fn, scan_mean_metrics
from cocoa_jax.train.loop import train
from cocoa_jax.train.progress import TIMING_KEYS

__all__ = [
    "Carry",
    "LaneCell",
    "TIMING_KEYS",
    "TrainConfig",
    "load_raw",
    "make_epoch_fn",
    "prepare_transitions",
    "scan_mean_metrics",
    "train",
]
