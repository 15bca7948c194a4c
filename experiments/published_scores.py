"""Published D4RL v2 normalised scores to set beside ours, each table with its source.

* ``PAPER``: COCOA's Table 1 (Song, Lee and Kim, "Compositional Conservatism: A Transductive Approach in
  Offline Reinforcement Learning", ICLR 2024, Table 1): mean over 4 seeds of the last 10 epochs'
  evaluations, stds not transcribed here. IQL has no random-task entries.
* ``PAPER_ABLATION``: the same paper's Table 2, CQL+COCOA with heuristic anchors instead of anchor
  seeking ("w/o A.S."), on the three medium-expert tasks.
* ``KIT``: OfflineRL-Kit's README, "Benchmark Results (4 seeds)" (yihaosun1124/OfflineRL-Kit ``README.md``,
  as of commit 6e578d1): mean ± std; no random tasks, no BC.
* ``CORL``: CORL's README Gym-MuJoCo table, "last" scores (tinkoff-ai/CORL ``README.md`` at 6afec90):
  mean ± std over 4 seeds of the final evaluation; BC, CQL and IQL on 9 tasks.

Keys: task names without the ``-v2`` suffix; (algorithm, variant) with variant ``"alone"`` or ``"cocoa"``.
"""

from __future__ import annotations

TASKS = tuple(
    f"{env}-{kind}"
    for kind in ("random", "medium", "medium-replay", "medium-expert")
    for env in ("halfcheetah", "hopper", "walker2d")
)  # the paper's row order

COLUMNS = (
    ("bc", "alone"),
    ("cql", "alone"),
    ("cql", "cocoa"),
    ("iql", "alone"),
    ("iql", "cocoa"),
    ("mopo", "alone"),
    ("mopo", "cocoa"),
    ("mobile", "alone"),
    ("mobile", "cocoa"),
)  # the paper's column order

_TABLE1 = {  # task: the nine columns of COLUMNS, None where the paper has no entry
    "halfcheetah-random": (2.2, 31.3, 23.8, None, None, 37.3, 33.9, 40.9, 29.5),
    "hopper-random": (3.7, 5.3, 8.8, None, None, 31.7, 32.3, 17.4, 11.5),
    "walker2d-random": (1.3, 5.4, 5.5, None, None, 4.1, 23.7, 9.9, 21.4),
    "halfcheetah-medium": (43.2, 46.9, 49.0, 47.4, 47.1, 72.4, 70.8, 73.5, 69.2),
    "hopper-medium": (54.1, 61.9, 66.0, 66.3, 65.5, 62.8, 39.5, 92.9, 103.7),
    "walker2d-medium": (70.9, 79.5, 83.1, 78.3, 81.9, 84.1, 89.4, 80.8, 84.4),
    "halfcheetah-medium-replay": (37.6, 45.3, 46.4, 44.2, 40.3, 72.1, 67.0, 66.8, 68.6),
    "hopper-medium-replay": (16.6, 86.3, 96.5, 94.7, 88.2, 92.8, 71.4, 87.9, 105.3),
    "walker2d-medium-replay": (20.3, 76.8, 83.9, 73.9, 66.9, 85.2, 93.1, 81.1, 83.5),
    "halfcheetah-medium-expert": (44.0, 95.0, 92.4, 86.7, 91.4, 83.6, 109.1, 86.75, 104.1),
    "hopper-medium-expert": (53.9, 96.9, 103.3, 91.5, 105.3, 74.9, 101.4, 102.3, 109.1),
    "walker2d-medium-expert": (90.1, 109.1, 109.4, 109.6, 109.1, 105.3, 109.1, 107.0, 107.5),
}
PAPER: dict[str, dict[tuple[str, str], float]] = {
    task: {col: v for col, v in zip(COLUMNS, row, strict=True) if v is not None} for task, row in _TABLE1.items()
}
# The paper's "average" row (Table 1), over its 12 tasks (IQL: 9).
PAPER_AVERAGE = dict(zip(COLUMNS, (36.5, 61.6, 64.0, 77.0, 77.3, 67.2, 70.1, 70.6, 74.8), strict=True))
# Tasks Table 1 counts as improved by +COCOA, per algorithm.
PAPER_IMPROVED = {"cql": (10, 12), "iql": (3, 9), "mopo": (7, 12), "mobile": (9, 12)}

PAPER_ABLATION = {  # CQL+COCOA without anchor seeking (Table 2)
    "halfcheetah-medium-expert": 15.8,
    "hopper-medium-expert": 30.4,
    "walker2d-medium-expert": 86.8,
}
PAPER_ABLATION_AVERAGE = 48.4  # over the 12 tasks

KIT: dict[str, dict[str, tuple[float, float]]] = {
    "halfcheetah-medium": {"cql": (49.4, 0.2), "iql": (47.4, 0.5), "mopo": (72.4, 4.2), "mobile": (75.8, 0.8)},
    "hopper-medium": {"cql": (59.1, 4.1), "iql": (65.7, 8.1), "mopo": (62.8, 38.1), "mobile": (103.6, 1.0)},
    "walker2d-medium": {"cql": (83.6, 0.5), "iql": (81.1, 2.6), "mopo": (84.1, 3.2), "mobile": (88.3, 2.5)},
    "halfcheetah-medium-replay": {"cql": (47.0, 0.3), "iql": (44.2, 0.6), "mopo": (72.1, 3.8), "mobile": (71.9, 3.2)},
    "hopper-medium-replay": {"cql": (98.6, 1.5), "iql": (94.8, 6.7), "mopo": (92.7, 20.7), "mobile": (105.1, 1.3)},
    "walker2d-medium-replay": {"cql": (71.3, 17.9), "iql": (77.3, 11.0), "mopo": (85.9, 5.3), "mobile": (90.5, 1.7)},
    "halfcheetah-medium-expert": {
        "cql": (93.0, 2.2),
        "iql": (88.0, 2.8),
        "mopo": (83.6, 12.5),
        "mobile": (100.9, 1.5),
    },
    "hopper-medium-expert": {"cql": (111.4, 0.5), "iql": (106.2, 5.6), "mopo": (74.6, 44.2), "mobile": (112.5, 0.2)},
    "walker2d-medium-expert": {"cql": (109.8, 0.5), "iql": (108.3, 2.6), "mopo": (108.2, 4.3), "mobile": (114.5, 2.2)},
}

CORL: dict[str, dict[str, tuple[float, float]]] = {
    "halfcheetah-medium": {"bc": (42.40, 0.19), "cql": (47.04, 0.22), "iql": (48.31, 0.22)},
    "halfcheetah-medium-replay": {"bc": (35.66, 2.33), "cql": (45.04, 0.27), "iql": (44.46, 0.22)},
    "halfcheetah-medium-expert": {"bc": (55.95, 7.35), "cql": (95.63, 0.42), "iql": (94.74, 0.52)},
    "hopper-medium": {"bc": (53.51, 1.76), "cql": (59.08, 3.77), "iql": (67.53, 3.78)},
    "hopper-medium-replay": {"bc": (29.81, 2.07), "cql": (95.11, 5.27), "iql": (97.43, 6.39)},
    "hopper-medium-expert": {"bc": (52.30, 4.01), "cql": (99.26, 10.91), "iql": (107.42, 7.80)},
    "walker2d-medium": {"bc": (63.23, 16.24), "cql": (80.75, 3.28), "iql": (80.91, 3.17)},
    "walker2d-medium-replay": {"bc": (21.80, 10.15), "cql": (73.09, 13.22), "iql": (82.15, 3.03)},
    "walker2d-medium-expert": {"bc": (98.96, 15.98), "cql": (109.56, 0.39), "iql": (111.72, 0.86)},
}


def task_key(task: str) -> str:
    """``hopper-medium-v2`` -> ``hopper-medium`` (the tables' keys)."""
    return task.removesuffix("-v2")
