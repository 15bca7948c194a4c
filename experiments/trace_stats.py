"""GPU kernel statistics from a ``jax.profiler`` perfetto trace (Chrome JSON trace events).

Tells a launch-bound program from a compute-bound one: how many kernels ran, how long the device was
busy (the union of kernel intervals over all streams) and over what span. ``busy / span`` near 1 means
the GPU never waited for the host or for launches; a small fraction with many short kernels means the
program is bound by launch latency, not FLOPs or memory.
"""

from __future__ import annotations

import collections
import glob
import gzip
import json
import os
import re


def find_perfetto_trace(directory: str) -> str | None:
    """The newest ``perfetto_trace.json.gz`` that ``jax.profiler.trace`` wrote under ``directory``."""
    paths = glob.glob(os.path.join(directory, "**", "perfetto_trace.json.gz"), recursive=True)
    return max(paths, key=os.path.getmtime) if paths else None


def _is_device_process(name: str) -> bool:
    n = name.lower()
    return n.startswith("/device:") or "gpu:" in n


def kernel_kind(name: str) -> str:
    """A kernel's name without XLA's instance suffix: ``gemm_fusion_dot_93`` -> ``gemm_fusion_dot``.

    Counting kernels per kind shows which kind of op an update launches most (matmuls, reductions,
    copies), which the per-name totals of ``top_kernels_us`` spread over many instances.
    """
    return re.sub(r"(_\d+)+$", "", name)


# Op classes for a time split that sums to the busy kernel time: the first class whose pattern matches the
# kernel's name. XLA names its fusions by their root ops (``input_reduce_fusion``, ``loop_convert_fusion``);
# cuBLAS's Hopper GEMMs are ``nvjet_*`` / ``sm90_xmma_*``, XLA's Triton GEMMs ``gemm_fusion_dot*``.
OP_CLASSES = (
    ("gemm", re.compile(r"gemm|nvjet|xmma|cutlass|cublas|matmul|\bdot")),
    ("reduce", re.compile(r"reduce")),
    ("convert", re.compile(r"convert")),
    ("copy/transpose", re.compile(r"copy|memcpy|transpose|concatenate|pad|slice|dynamic_update")),
    ("memset", re.compile(r"memset", re.IGNORECASE)),
    ("elementwise", re.compile(r"^(loop|wrapped|input)_|fusion")),
)


def op_class(name: str) -> str:
    """The class of :data:`OP_CLASSES` a kernel belongs to (``other`` if none matches)."""
    for cls, pattern in OP_CLASSES:
        if pattern.search(name):
            return cls
    return "other"


def device_kernel_stats(path: str, updates: int = 1, top: int = 12) -> dict | None:
    """Kernels on the device's stream threads: count, busy time, span, the longest kernels by total
    time and the kernel kinds by count (``kernel_kind``); with ``updates`` (steps in the trace) also per
    update. ``None`` when the trace has no device stream (a CPU run). Times are in microseconds.
    """
    opener = gzip.open if path.endswith(".gz") else open
    with opener(path, "rt") as f:
        trace = json.load(f)
    events = trace["traceEvents"] if isinstance(trace, dict) else trace
    procs, threads = {}, {}
    for e in events:
        if e.get("ph") != "M":
            continue
        if e.get("name") == "process_name":
            procs[e["pid"]] = e.get("args", {}).get("name", "")
        elif e.get("name") == "thread_name":
            threads[(e["pid"], e.get("tid"))] = e.get("args", {}).get("name", "")
    device_pids = {pid for pid, name in procs.items() if _is_device_process(name)}
    # Stream threads hold the kernels; other device lines ("XLA Ops", "XLA Modules", "Steps") are
    # derived views of the same time and would double count.
    stream = {key for key, name in threads.items() if key[0] in device_pids and name.lower().startswith("stream")}
    intervals, by_name = [], collections.defaultdict(lambda: [0, 0.0])  # name -> [count, total us]
    for e in events:
        if e.get("ph") != "X" or (e.get("pid"), e.get("tid")) not in stream:
            continue
        start, dur = float(e["ts"]), float(e.get("dur", 0.0))
        intervals.append((start, start + dur))
        entry = by_name[e.get("name", "?")]
        entry[0] += 1
        entry[1] += dur
    if not intervals:
        return None
    kinds = collections.defaultdict(lambda: [0, 0.0])  # kind -> [count, total us], pooled over names
    for name, (count, us) in by_name.items():
        kind = kinds[kernel_kind(name)]
        kind[0] += count
        kind[1] += us
    intervals.sort()
    busy, (cur_s, cur_e) = 0.0, intervals[0]
    for s, e in intervals[1:]:
        if s > cur_e:
            busy += cur_e - cur_s
            cur_s, cur_e = s, e
        else:
            cur_e = max(cur_e, e)
    busy += cur_e - cur_s
    # the span ends at the latest end, which need not be the last-starting kernel's
    span = max(e for _, e in intervals) - intervals[0][0]
    longest = sorted(((n, us) for n, (_, us) in by_name.items()), key=lambda kv: -kv[1])[:top]

    def per_update(by: int) -> list:  # the top kinds by count (0) or time (1), ties by name
        ranked = sorted(kinds.items(), key=lambda kv: (-kv[1][by], kv[0]))[:top]
        return [[k, c / updates, t / updates] for k, (c, t) in ranked]

    classes = collections.defaultdict(float)
    for name, (_, us) in by_name.items():
        classes[op_class(name)] += us
    return {
        "kernels": len(intervals),
        "busy_us": busy,
        "span_us": span,
        "busy_fraction": busy / span if span > 0 else None,
        "mean_kernel_us": sum(e - s for s, e in intervals) / len(intervals),
        "top_kernels_us": [[n, t] for n, t in longest],
        # [kind, kernels per update, us per update], most frequent first / longest total first
        "kinds_per_update": per_update(0),
        "kinds_by_time_per_update": per_update(1),
        # kernel time per update by op class (sums to the kernels' total time, overlaps counted twice)
        "op_classes_us_per_update": {c: us / updates for c, us in sorted(classes.items(), key=lambda kv: -kv[1])},
        "kernels_per_update": len(intervals) / updates,
        "busy_us_per_update": busy / updates,
        "span_us_per_update": span / updates,
    }


def main(argv: list[str]) -> int:
    """``python -m experiments.trace_stats DIR [UPDATES]``: print the stats of the newest trace under DIR."""
    if len(argv) not in (2, 3):
        print("usage: python -m experiments.trace_stats TRACE_DIR [UPDATES_IN_THE_TRACE]")
        return 2
    path = find_perfetto_trace(argv[1])
    if path is None:
        print(f"{argv[1]}: no perfetto_trace.json.gz below it (trace with create_perfetto_trace=True)")
        return 1
    per = int(argv[2]) if len(argv) == 3 else 1
    stats = device_kernel_stats(path, updates=per)
    if stats is None:
        print(f"{path}: no device stream in the trace (a CPU run?)")
        return 1
    print(
        f"{path}\n  kernels {stats['kernels']} ({stats['kernels_per_update']:.1f} per update), mean "
        f"{stats['mean_kernel_us']:.2f} us, busy {stats['busy_us_per_update']:.1f} us of a "
        f"{stats['span_us_per_update']:.1f} us span per update ({100 * stats['busy_fraction']:.0f} % busy)"
    )
    print("  longest kernels:")
    for name, us in stats["top_kernels_us"]:
        print(f"  {us / per:9.2f} us/update  {name}")
    print("  kernel time by op class:")
    total = sum(stats["op_classes_us_per_update"].values())
    for cls, us in stats["op_classes_us_per_update"].items():
        print(f"  {us:9.2f} us/update  {100 * us / total:5.1f} %  {cls}")
    print("  most frequent kinds:")
    for kind, count, us in stats["kinds_per_update"]:
        print(f"  {count:7.1f} per update {us:9.2f} us/update  {kind}")
    return 0


if __name__ == "__main__":
    import sys

    raise SystemExit(main(sys.argv))
