"""GPU-hours of COCOA's Table 1 (5 algorithms × alone/+COCOA × the 12 D4RL Gym tasks × S seeds) from
measured throughput, at the paper's update counts (each algorithm's reference run length).

    python -m experiments.project_table --bench=a.json,b.json [--lanes=lanes.json] [--seeds=4] [--out=p.json]

Rates come from ``experiments.bench_train`` rows at ``--seeds`` seeds (the fastest row per algorithm and
variant; model rollouts added from the row's ``rollout_s_per_1000_updates``) and, with ``--lanes``, from
``experiments.bench_lanes`` rows (per-lane rates of a program of C cells, rollouts included). The cells
are packed as ``sweep.lane_groups`` packs them (same algorithm, variant, env and static settings: MOPO's
tasks of different h_r, or CQL+COCOA's medium-expert horizon, go apart). A group of k cells takes
the lesser of ``updates / r``, with r the per-lane rate measured for the fewest cells ≥ k, and k one-cell
runs in a row: both bound its time from above. IQL has no random-task entries in the paper (9 cells).
These hours are training only. ``--measured=DIR`` (e.g. ``benchmarks/table1``) adds, per algorithm and
variant, the factor that complete GPU runs of DIR took over their training time (wall-clock / train_s,
one value per run or lane group: evaluation, compiling, model fitting and checkpoints; only the runs
that evaluated in the background where there are some), and the hours with it where it was measured.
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


def _provenance(run_dir: Path) -> dict:
    path = run_dir / "provenance.json"
    return json.loads(path.read_text()) if path.is_file() else {}


def _background(timings: dict) -> bool:
    """Whether a run's curve evaluations ran beside its training (it waited less than they took)."""
    return "eval_wait_s" in timings and timings["eval_wait_s"] < timings.get("eval_s", 0.0)


def measured_overhead(results_dir: str) -> dict[tuple[str, str], tuple[float, int]]:
    """(algo, variant) -> (mean wall-clock / training time, runs) over the complete GPU runs of the cells
    under ``results_dir`` (each ``*/summary.json``); the cells of one lane group count once. Where some
    runs evaluated in the background (``--async_eval``, the default on accelerators), only those count:
    they are what the current trainer costs, and the runs that waited for every evaluation are not."""
    ratios: dict[tuple[str, str], dict[str, float]] = {}
    background: dict[tuple[str, str], dict[str, float]] = {}
    for path in sorted(Path(results_dir).glob("*/summary.json")):
        s = json.loads(path.read_text())
        timings = s.get("timings", {})
        train_s = timings.get("train_s") or 0.0
        card = s.get("card") or _provenance(path.parent).get("card")  # a single run's card: its provenance.json
        if not s.get("complete") or card in (None, "CPU") or train_s <= 0:
            continue  # a CPU run's evaluation share says nothing of a GPU run's
        variant = s.get("variant") or ("cocoa" if s.get("cocoa") else "alone")
        run = (s.get("lane_group") or {}).get("run") or str(path.parent.resolve())
        ratios.setdefault((s["algo"], variant), {})[run] = s["wall_s"] / train_s
        if _background(timings):
            background.setdefault((s["algo"], variant), {})[run] = s["wall_s"] / train_s
    ratios.update(background)
    return {k: (sum(v.values()) / len(v), len(v)) for k, v in ratios.items()}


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


def project(
    bench: list[str], lanes_paths: list[str], seeds: int, algo_names: list[str], measured: str = ""
) -> list[dict]:
    from cocoa_jax import algos
    from cocoa_jax.train import sweep

    rates, lanes = bench_rates(bench, seeds), lane_rates(lanes_paths, seeds)
    overhead = measured_overhead(measured) if measured else {}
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
            row = {
                "algo": algo,
                "variant": variant,
                "cells": len(todo),
                "groups": [len(g) for g in groups],
                "updates_per_cell": updates,
                "one_cell_rate": round(one[0], 1),
                "sources": sorted({src for _, src in parts}),
                "hours": sum(h for h, _ in parts),
            }
            if (algo, variant) in overhead:
                factor, runs = overhead[(algo, variant)]
                row.update(overhead=round(factor, 3), overhead_runs=runs, hours_with_overhead=row["hours"] * factor)
            table.append(row)
    return table


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description="GPU-hours of COCOA's Table 1 from measured throughput.")
    p.add_argument("--bench", required=True, help="experiments.bench_train JSON files, comma-separated")
    p.add_argument("--lanes", default="", help="experiments.bench_lanes JSON files, comma-separated")
    p.add_argument("--seeds", type=int, default=4, help="seeds per cell")
    p.add_argument("--algos", default="bc,cql,iql,mopo,mobile", help="algorithms of the table")
    p.add_argument(
        "--measured",
        default="",
        help="a directory of cells (results/ or benchmarks/table1): their "
        "GPU runs' wall-clock over training time, per algorithm and variant",
    )
    p.add_argument("--target_hours", type=float, default=30.0, help="the target, for the last line")
    p.add_argument("--out", default="", help="write the projection as JSON here")
    a = p.parse_args(argv)
    split = lambda v: [x for x in v.split(",") if x]  # noqa: E731
    table = project(split(a.bench), split(a.lanes), a.seeds, split(a.algos), a.measured)
    print(
        "| algorithm | variant | cells | lane groups | updates per cell | updates/s per seed, one cell | hours "
        "| wall-clock / training (runs) | hours, wall-clock |"
    )
    print("|---|---|---|---|---|---|---|---|---|")
    for r in table:
        hours = "not measured" if r["hours"] is None else f"{r['hours']:.1f}"
        groups = " + ".join(map(str, r.get("groups", []))) or "-"
        factor = f"{r['overhead']:.2f} ({r['overhead_runs']})" if "overhead" in r else "-"
        wall = f"{r['hours_with_overhead']:.1f}" if "overhead" in r else "-"
        print(
            f"| {r['algo']} | {r['variant']} | {r['cells']} | {groups} | {r.get('updates_per_cell', '-')} | "
            f"{r.get('one_cell_rate', '-')} | {hours} | {factor} | {wall} |"
        )
    for r in table:
        if r.get("sources"):
            print(f"  {r['algo']}-{r['variant']}: rates from {'; '.join(r['sources'])}")
    known = [r["hours"] for r in table if r["hours"] is not None]
    missing = [f"{r['algo']}-{r['variant']}" for r in table if r["hours"] is None]
    total = sum(known)
    print(f"\ntotal: {total:.1f} GPU-hours (target ≤ {a.target_hours:g}; the authors' code ≈ {AUTHORS_HOURS:,})")
    measured = [r for r in table if "overhead" in r]
    if measured:
        with_wall = total + sum(r["hours_with_overhead"] - r["hours"] for r in measured)
        names = ", ".join(f"{r['algo']}-{r['variant']}" for r in measured)
        print(f"with the measured wall-clock of {names} (training only elsewhere): {with_wall:.1f} GPU-hours")
    if missing:
        print(f"not counted (no {a.seeds}-seed row): {', '.join(missing)}")
    if a.out:
        from cocoa_jax.run_io import atomic_write_json

        record = {"seeds": a.seeds, "rows": table, "total_hours": total, "missing": missing}
        if measured:
            record["total_hours_with_measured_overhead"] = with_wall
        atomic_write_json(a.out, record)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
