"""GPU-hours of COCOA's Table 1 (5 algorithms × alone/+COCOA × the 12 D4RL Gym tasks × S seeds) from
measured throughput, at the paper's update counts (each algorithm's reference run length).

    python -m experiments.project_table --bench=a.json,b.json [--lanes=lanes.json] [--seeds=4] [--out=p.json]

Rates come from ``experiments.bench_train`` rows at ``--seeds`` seeds (the fastest row per algorithm and
variant; model rollouts added from the row's ``rollout_s_per_1000_updates``) and, with ``--lanes``, from
``experiments.bench_lanes`` rows (per-lane rates of a program of C cells, rollouts included). The cells
are packed as ``sweep.lane_groups`` packs them (same algorithm, variant, env and static settings: MOPO's
tasks of different h_r, or CQL+COCOA's medium-expert horizon, go apart). A group of k cells takes
the lesser of ``updates / r``, with r the per-lane rate measured for the fewest cells ≥ k, and k one-cell
runs in a row: both bound its time from above. IQL has no random-task entries in the paper (9 cells);
evaluation and model fitting are not counted.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

AUTHORS_HOURS = 6900  # the authors' code at its measured updates/s (docs/results.md)


def _rows(paths: list[str]) -> list[tuple[str, dict]]:
    out = []
    for p in paths:
        record = json.loads(Path(p).read_text())
        out += [(p, r) for r in record["rows"]]
    return out


def bench_rates(paths: list[str], seeds: int) -> dict[tuple[str, str], tuple[float, str]]:
    """(algo, variant) -> (updates/s per seed with rollouts, source) of the fastest ``seeds``-seed row."""
    best: dict[tuple[str, str], tuple[float, str]] = {}
    for path, r in _rows(paths):
        if r.get("seeds") != seeds or not r.get("updates_per_s_per_seed"):
            continue
        rate = r["updates_per_s_per_seed"]
        if r.get("rollout_s_per_1000_updates"):
            rate = 1.0 / (1.0 / rate + r["rollout_s_per_1000_updates"] / 1000.0)
        key = (r["algo"], r["variant"])
        source = f"{Path(path).name} ({r.get('precision')}, {r.get('compute_dtype')})"
        if key not in best or rate > best[key][0]:
            best[key] = (rate, source)
    return best


def lane_rates(paths: list[str], seeds: int) -> dict[tuple[str, str, int], tuple[float, str]]:
    """(algo, variant, cells) -> (updates/s per lane, source)."""
    out = {}
    for path, r in _rows(paths):
        if r.get("seeds") == seeds:
            out[(r["algo"], r["variant"], r["cells"])] = (r["updates_per_s_per_lane"], Path(path).name)
    return out


def group_hours(algo, variant, k, updates, one, lanes) -> tuple[float, str]:
    """Hours of a group of ``k`` cells (see the module docstring) and where its rate came from."""
    rate, src = one
    in_a_row = k * updates / rate / 3600.0, src
    measured = sorted(c for (a, v, c) in lanes if (a, v) == (algo, variant) and c >= k)
    if k > 1 and measured:
        # a program of more lanes than the group has is only an upper bound: it may be slower than the
        # group's cells one after another (MOBILE at 2 cells against its 5-cell rate), so take the lesser
        rate, src = lanes[(algo, variant, measured[0])]
        return min((updates / rate / 3600.0, f"{src}: {measured[0]} cells"), in_a_row)
    return in_a_row


def project(bench: list[str], lanes_paths: list[str], seeds: int, algo_names: list[str]) -> list[dict]:
    from cocoa_jax import algos
    from cocoa_jax.train import sweep

    rates, lanes = bench_rates(bench, seeds), lane_rates(lanes_paths, seeds)
    table = []
    for algo in algo_names:
        for variant in ("alone", "cocoa"):
            tasks = [t for t in sweep.D4RL12 if not (algo == "iql" and "random" in t)]
            todo = sweep.cells([algo], [variant], tasks)
            groups = sweep.lane_groups({"num_seeds": seeds}, todo)
            updates = algos.run_defaults(algo).epochs_for(variant == "cocoa") * 1000
            one = rates.get((algo, variant))
            if one is None:
                table.append({"algo": algo, "variant": variant, "cells": len(todo), "hours": None})
                continue
            parts = [group_hours(algo, variant, len(g), updates, one, lanes) for g in groups]
            table.append(
                {
                    "algo": algo,
                    "variant": variant,
                    "cells": len(todo),
                    "groups": [len(g) for g in groups],
                    "updates_per_cell": updates,
                    "one_cell_rate": round(one[0], 1),
                    "sources": sorted({src for _, src in parts}),
                    "hours": sum(h for h, _ in parts),
                }
            )
    return table


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description="GPU-hours of COCOA's Table 1 from measured throughput.")
    p.add_argument("--bench", required=True, help="experiments.bench_train JSON files, comma-separated")
    p.add_argument("--lanes", default="", help="experiments.bench_lanes JSON files, comma-separated")
    p.add_argument("--seeds", type=int, default=4, help="seeds per cell")
    p.add_argument("--algos", default="bc,cql,iql,mopo,mobile", help="algorithms of the table")
    p.add_argument("--target_hours", type=float, default=30.0, help="the target, for the last line")
    p.add_argument("--out", default="", help="write the projection as JSON here")
    a = p.parse_args(argv)
    split = lambda v: [x for x in v.split(",") if x]  # noqa: E731
    table = project(split(a.bench), split(a.lanes), a.seeds, split(a.algos))
    print("| algorithm | variant | cells | lane groups | updates per cell | updates/s per seed, one cell | hours |")
    print("|---|---|---|---|---|---|---|")
    for r in table:
        hours = "not measured" if r["hours"] is None else f"{r['hours']:.1f}"
        groups = " + ".join(map(str, r.get("groups", []))) or "-"
        print(
            f"| {r['algo']} | {r['variant']} | {r['cells']} | {groups} | {r.get('updates_per_cell', '-')} | "
            f"{r.get('one_cell_rate', '-')} | {hours} |"
        )
    for r in table:
        if r.get("sources"):
            print(f"  {r['algo']}-{r['variant']}: rates from {'; '.join(r['sources'])}")
    known = [r["hours"] for r in table if r["hours"] is not None]
    missing = [f"{r['algo']}-{r['variant']}" for r in table if r["hours"] is None]
    total = sum(known)
    print(f"\ntotal: {total:.1f} GPU-hours (target ≤ {a.target_hours:g}; the authors' code ≈ {AUTHORS_HOURS:,})")
    if missing:
        print(f"not counted (no {a.seeds}-seed row): {', '.join(missing)}")
    if a.out:
        from cocoa_jax.run_io import atomic_write_json

        atomic_write_json(a.out, {"seeds": a.seeds, "rows": table, "total_hours": total, "missing": missing})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
