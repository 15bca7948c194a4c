"""experiments.trace_stats on a hand-made perfetto trace with a known answer."""

import gzip
import json

import pytest

from experiments import trace_stats


def _write(tmp_path, events):
    d = tmp_path / "plugins" / "profile" / "run1"
    d.mkdir(parents=True)
    path = d / "perfetto_trace.json.gz"
    with gzip.open(path, "wt") as f:
        json.dump({"traceEvents": events}, f)
    return str(tmp_path)


def test_kernel_stats_counts_stream_kernels_and_merges_overlaps(tmp_path):
    meta = [
        {"ph": "M", "name": "process_name", "pid": 1, "args": {"name": "/host:CPU"}},
        {"ph": "M", "name": "process_name", "pid": 2, "args": {"name": "/device:GPU:0"}},
        {"ph": "M", "name": "thread_name", "pid": 2, "tid": 7, "args": {"name": "Stream #7(Compute)"}},
        {"ph": "M", "name": "thread_name", "pid": 2, "tid": 8, "args": {"name": "Stream #8(MemcpyD2D)"}},
        {"ph": "M", "name": "thread_name", "pid": 2, "tid": 9, "args": {"name": "XLA Ops"}},
    ]
    events = meta + [
        {"ph": "X", "pid": 2, "tid": 7, "name": "gemm", "ts": 0, "dur": 10},
        {"ph": "X", "pid": 2, "tid": 8, "name": "copy", "ts": 5, "dur": 10},  # overlaps gemm: busy 0-15
        {"ph": "X", "pid": 2, "tid": 7, "name": "gemm", "ts": 40, "dur": 10},  # busy 40-50
        {"ph": "X", "pid": 2, "tid": 7, "name": "loop_add_fusion_3", "ts": 90, "dur": 4},  # busy 90-100
        {"ph": "X", "pid": 2, "tid": 7, "name": "loop_add_fusion_12", "ts": 94, "dur": 6},
        {"ph": "X", "pid": 2, "tid": 9, "name": "gemm-op", "ts": 0, "dur": 100},  # derived line: ignored
        {"ph": "X", "pid": 1, "tid": 1, "name": "host", "ts": 0, "dur": 500},  # host: ignored
    ]
    path = trace_stats.find_perfetto_trace(_write(tmp_path, events))
    s = trace_stats.device_kernel_stats(path, updates=2)
    assert trace_stats.main(["trace_stats", str(tmp_path), "2"]) == 0  # the CLI: per-update numbers
    assert s["kernels"] == 5
    assert s["busy_us"] == pytest.approx(35.0)
    assert s["span_us"] == pytest.approx(100.0)
    assert s["busy_fraction"] == pytest.approx(0.35)
    assert s["mean_kernel_us"] == pytest.approx(8.0)
    assert s["top_kernels_us"][0] == ["gemm", 20.0]
    assert (s["kernels_per_update"], s["busy_us_per_update"], s["span_us_per_update"]) == (2.5, 17.5, 50.0)
    # instances of one kind pooled (XLA's numeric suffix dropped), most frequent first, ties by name
    assert s["kinds_per_update"] == [["gemm", 1.0, 10.0], ["loop_add_fusion", 1.0, 5.0], ["copy", 0.5, 5.0]]
    assert s["kinds_by_time_per_update"][0] == ["gemm", 1.0, 10.0]
    # every kernel's time in exactly one class (20 us gemm, 10 us copy, 10 us elementwise over 2 updates);
    # the classes sum to the kernels' time, 40 us, where busy time counts the overlap once (35 us)
    assert s["op_classes_us_per_update"] == {"gemm": 10.0, "copy/transpose": 5.0, "elementwise": 5.0}
    assert sum(s["op_classes_us_per_update"].values()) == pytest.approx(40.0 / 2)
    names = {
        "nvjet_sm90_tst_128x160_64x5_2x1_v_bz_NNT": "gemm",
        "sm90_xmma_gemm_f32f32_tf32f32_f32_tn_n_tilesize128x128x32": "gemm",
        "gemm_fusion_dot_166": "gemm",
        "input_add_reduce_fusion": "reduce",
        "input_reduce_select_fusion_3": "reduce",
        "loop_convert_fusion": "convert",
        "wrapped_convert_17": "convert",
        "input_transpose_fusion_1": "copy/transpose",
        "Memset 0": "memset",
        "loop_add_fusion_6": "elementwise",
        "fusion_891": "elementwise",
        "some_custom_kernel": "other",
    }
    assert {n: trace_stats.op_class(n) for n in names} == names
    assert trace_stats.kernel_kind("gemm_fusion_dot_93") == "gemm_fusion_dot"
    assert trace_stats.kernel_kind("memcpy32_post") == "memcpy32_post"


def test_kernel_stats_is_none_without_a_device(tmp_path):
    events = [
        {"ph": "M", "name": "process_name", "pid": 1, "args": {"name": "/host:CPU"}},
        {"ph": "X", "pid": 1, "tid": 1, "name": "host", "ts": 0, "dur": 5},
    ]
    path = trace_stats.find_perfetto_trace(_write(tmp_path, events))
    assert trace_stats.device_kernel_stats(path) is None
    assert trace_stats.find_perfetto_trace(str(tmp_path / "nothing")) is None
    assert trace_stats.main(["trace_stats", str(tmp_path)]) == 1
