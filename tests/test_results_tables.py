"""docs/results.md is generated from benchmarks/results.json; the generator names what it cannot find."""

import copy
import json

import pytest

from experiments import results_tables as rt


def _real():
    return json.loads(rt.MANIFEST.read_text())


def _manifest(score_rows, speed_rows):
    """The real manifest's keys and prose with only the given rows."""
    m = _real()
    m["scores"]["rows"] = score_rows
    m["speed"]["tables"] = [{"title": "t", "rows": speed_rows}]
    m["values"] = {}
    return m


def _write(path, obj):
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(json.dumps(o) for o in obj) if path.suffix == ".jsonl" else json.dumps(obj))


def _run(tmp_path, summary=None, best=None):
    """A tiny complete run (summary + config, and a curve when ``best`` is None) under ``tmp_path``."""
    s = {
        "algo": "iql",
        "cocoa": True,
        "task": "hopper-medium-v2",
        "num_seeds": 2,
        "epochs": 3,
        "steps_per_epoch": 10,
        "last_k_score_mean": 31.0,
        "last_k_score_std": 1.0,
        "last_k_score_per_epoch": [[30.0, 32.0]],
        **(summary or {}),
    }
    if best is not None:
        s.update(best_score_mean=best[0], best_score_std=best[1])
    _write(tmp_path / "r" / "summary.json", s)
    _write(
        tmp_path / "r" / "config.json",
        {"backend": "gpu", "train": {"eval_backend": "auto", "solver_iterations": None, "ls_iterations": None}},
    )
    _write(
        tmp_path / "r" / "metrics.jsonl",
        [{"epoch": 1, "score": [50.0, 20.0]}, {"epoch": 2}, {"epoch": 3, "score": [40.0, 60.0]}],
    )
    row = {
        "run": "S1",
        "summary": "r/summary.json",
        "config": "r/config.json",
        "card": "H100",
        "data": "v4",
        "commit": "abc1234",
        "command": "python -m experiments.train",
        "how": "One process",
    }
    if best is None:
        row["best"] = {"curve": "r/metrics.jsonl", "curve_key": "score", "window_key": "last_k_score_per_epoch"}
    return row


def test_committed_page_is_the_generated_one():
    assert rt.OUT.read_text() == rt.render(_real()), "run `python -m experiments.results_tables`"
    assert rt.main(["--check"]) == 0


def test_check_fails_on_a_stale_page(tmp_path, capsys):
    stale = tmp_path / "results.md"
    stale.write_text(rt.OUT.read_text().replace("last-10", "last-ten", 1))
    assert rt.main(["--check", f"--out={stale}"]) == 1
    assert "stale" in capsys.readouterr().err
    assert rt.main([f"--out={stale}"]) == 0 and rt.main(["--check", f"--out={stale}"]) == 0


def test_page_is_short_and_cites_only_repository_files():
    text = rt.OUT.read_text()
    assert len(text.splitlines()) <= 180
    for bad in ("/work/", "/root/", "/tmp/", "session"):
        assert bad not in text


def test_committed_results_name_no_machine_path():
    """The JSON a table cites records files by name (relative to its run), not where a machine kept them."""
    bad = ("/work/", "/root/", "/tmp/", "/home/")
    for path in sorted(rt.MANIFEST.parent.rglob("*.json*")):
        text = rt.read_jsonl_text(path)
        assert not [b for b in bad if b in text], path.relative_to(rt.MANIFEST.parent)


def test_numbers_come_from_the_files(tmp_path):
    row = _run(tmp_path)
    speed = [{"id": "run_x", "run": "S1", "card": "H100", "precision": "TF32 (default)"}]
    _write(
        tmp_path / "r" / "summary.json",
        {**json.loads((tmp_path / "r" / "summary.json").read_text()), "updates_per_s_per_seed": 1234.4, "calls": 3},
    )
    text = rt.render(_manifest([row], speed), tmp_path)
    # best: per seed max over the curve (50, 20), (40, 60) and the window (30, 32) -> 50, 60
    assert "| **S1** | IQL | +COCOA | hopper-medium-v2 | v4 | 30 | 2 | 31.0 ± 1.0 | 55.0 ± 5.0 | MJX | H100 |" in text
    assert (
        "| IQL | +COCOA | 2 | 1,234 | 2,469 | TF32 (default) | H100 | `abc1234` | 30-update run, 3 processes |" in text
    )


def test_a_bench_row_reads_its_selected_row(tmp_path):
    _write(
        tmp_path / "b.json",
        {
            "meta": {
                "device": "gpu NVIDIA H200",
                "flags": {
                    "algos": ["cql"],
                    "variants": ["alone"],
                    "seeds": ["1", "4"],
                    "updates": 100,
                    "precision": "bfloat16",
                    "compute_dtype": "bfloat16",
                    "repeats": 1,
                },
            },
            "rows": [
                {
                    "algo": "cql",
                    "variant": "alone",
                    "seeds": s,
                    "updates": 100,
                    "precision": "bfloat16",
                    "compute_dtype": "bfloat16",
                    "updates_per_s_per_seed": r,
                    "updates_per_s_total": r * s,
                }
                for s, r in ((1, 2000.0), (4, 1250.0))
            ],
        },
    )
    speed = [
        {
            "id": "b4",
            "source": "b.json",
            "row": {"algo": "cql", "variant": "alone", "seeds": 4},
            "commit": "abc1234",
            "target": {"min_per_seed": 1500},
        }
    ]
    text = rt.render(_manifest([_run(tmp_path, best=(1.0, 0.0))], speed), tmp_path)
    assert (
        "| CQL | alone | 4 | 1,250 | 5,000 | bf16 + bf16 activations | H200 | `abc1234` | bench, 100 updates |"
        " ≥ 1,500: **missed** | **B1** |" in text
    )
    assert (
        "`python -m experiments.bench_train --algos=cql --variants=alone --seeds=1,4 --updates=100 "
        "--precision=bfloat16 --compute_dtype=bfloat16 --repeats=1 --out=b.json`"
    ) in text


def test_a_missing_file_is_named(tmp_path):
    row = _run(tmp_path, best=(1.0, 0.0))
    row["summary"] = "gone/summary.json"
    with pytest.raises(rt.ResultsError, match=r"gone/summary\.json: file not found"):
        rt.render(_manifest([row], []), tmp_path)


def test_a_missing_key_names_file_and_key(tmp_path):
    row = _run(tmp_path, best=(1.0, 0.0))
    m = _manifest([row], [])
    m["scores"]["keys"]["last_k_std"] = "last_k_score_spread"
    with pytest.raises(rt.ResultsError, match=r"r/summary\.json: key 'last_k_score_spread' not found"):
        rt.render(m, tmp_path)
    # and through the CLI: a clear message, exit status 2, nothing written
    manifest = tmp_path / "results.json"
    manifest.write_text(json.dumps(m))
    out = tmp_path / "page.md"
    assert rt.main([f"--manifest={manifest}", f"--out={out}"]) == 2 and not out.exists()


def test_a_bench_selector_matching_no_row_is_named(tmp_path):
    _write(tmp_path / "b.json", {"meta": {}, "rows": [{"algo": "iql", "variant": "alone", "seeds": 1}]})
    speed = [{"id": "x", "source": "b.json", "row": {"algo": "iql", "variant": "alone", "seeds": 4}, "commit": "c"}]
    with pytest.raises(rt.ResultsError, match=r"b\.json: 0 rows match .*\"seeds\": 4"):
        rt.render(_manifest([_run(tmp_path, best=(1.0, 0.0))], speed), tmp_path)


def test_a_curve_without_scores_is_named(tmp_path):
    row = _run(tmp_path)
    row["best"] = copy.deepcopy(row["best"]) | {"curve_key": "returns"}
    with pytest.raises(rt.ResultsError, match=r"metrics\.jsonl: key 'returns' not found"):
        rt.render(_manifest([row], []), tmp_path)


def test_rows_of_one_recipe_share_one_command_item():
    """Rows with the same command and how, consecutive or not, are one item naming each row's file, placed at
    its first row; others stay apart."""
    row = {"command": "python -m experiments.train --task=<env>", "how": "One process"}
    rows = [
        {**row, "run": "S1", "summary": "a/summary.json"},
        {**row, "run": "S2", "summary": "b/summary.json"},
        {**row, "run": "S3", "summary": "c/summary.json", "how": "Two processes"},
        {**row, "run": "S4", "summary": "d/summary.json"},
    ]
    assert rt._command_lines(rows) == [
        "- **S1**, **S2**, **S4** `python -m experiments.train --task=<env>`. One process. "
        "Numbers: S1 `a/summary.json`; S2 `b/summary.json`; S4 `d/summary.json`.",
        "- **S3** `python -m experiments.train --task=<env>`. Two processes. Numbers: `c/summary.json`.",
    ]


def test_bench_rows_of_one_script_call_share_one_item(tmp_path):
    """Rows naming the same ``command`` (one script call, one file per row) get one B id and one item that
    names every file; a row without one keeps the item built from its file's flags."""

    def bench(name, rate, precision):
        flags = {"algos": ["cql"], "variants": ["cocoa"], "seeds": ["1"], "updates": 20, "precision": precision}
        row = {"algo": "cql", "variant": "cocoa", "seeds": 1, "updates": 20, "precision": precision}
        row.update(compute_dtype="float32", updates_per_s_per_seed=rate, updates_per_s_total=rate)
        _write(tmp_path / "d" / f"{name}.json", {"meta": {"device": "gpu NVIDIA H200", "flags": flags}, "rows": [row]})

    for name, rate, precision in (("a", 300.0, "bfloat16"), ("b", 66.0, "float32"), ("c", 120.0, "tensorfloat32")):
        bench(name, rate, precision)
    script = "bash experiments/bench_cql_cocoa.sh <out> a b"
    sel = {"algo": "cql", "variant": "cocoa", "seeds": 1}
    speed = [
        {"id": "a", "source": "d/a.json", "row": sel, "commit": "abc1234", "command": script},
        {"id": "c", "source": "d/c.json", "row": sel, "commit": "abc1234"},
        {"id": "b", "source": "d/b.json", "row": sel, "commit": "abc1234", "command": script},
    ]
    text = rt.render(_manifest([_run(tmp_path, best=(1.0, 0.0))], speed), tmp_path)
    assert "| 300 | 300 | bf16 | H200 | `abc1234` | bench, 20 updates |  | **B1** |" in text
    assert "| 66.0 | 66.0 | float32 | H200 | `abc1234` | bench, 20 updates |  | **B1** |" in text
    assert "| 120 | 120 | TF32 | H200 | `abc1234` | bench, 20 updates |  | **B2** |" in text
    assert f"- **B1** `{script}`: each row one `experiments.bench_train` process" in text
    assert "Numbers: `d/{a,b}.json`." in text
    assert "- **B2** `python -m experiments.bench_train --algos=cql --variants=cocoa --seeds=1 --updates=20" in text
    assert text.count("**B1** `") == 1


def test_a_row_with_its_own_key_keeps_it_and_the_others_keep_theirs(tmp_path):
    """A benchmark added to an earlier table with ``key`` keeps that number; the rows after it number
    themselves as before (B2, not B3), and the command items stay in numeric order."""

    def bench(name, rate):
        flags = {"algos": ["iql"], "variants": ["alone"], "seeds": ["1"], "updates": 20, "precision": "float32"}
        row = {"algo": "iql", "variant": "alone", "seeds": 1, "updates": 20, "precision": "float32"}
        row.update(compute_dtype="float32", updates_per_s_per_seed=rate, updates_per_s_total=rate)
        _write(
            tmp_path / "d" / f"{name}.json",
            {"meta": {"device": "gpu NVIDIA H100 80GB HBM3", "flags": flags}, "rows": [row]},
        )

    for name, rate in (("old1", 100.0), ("new", 200.0), ("old2", 300.0)):
        bench(name, rate)
    sel = {"algo": "iql", "variant": "alone", "seeds": 1}
    speed = [
        {"id": "a", "source": "d/old1.json", "row": sel, "commit": "abc1234"},
        {"id": "n", "source": "d/new.json", "row": sel, "commit": "abc1234", "key": "B9"},
        {"id": "b", "source": "d/old2.json", "row": sel, "commit": "abc1234"},
    ]
    text = rt.render(_manifest([_run(tmp_path, best=(1.0, 0.0))], speed), tmp_path)
    assert "| 100 | 100 | float32 | H100 | `abc1234` | bench, 20 updates |  | **B1** |" in text
    assert "| 200 | 200 | float32 | H100 | `abc1234` | bench, 20 updates |  | **B9** |" in text
    assert "| 300 | 300 | float32 | H100 | `abc1234` | bench, 20 updates |  | **B2** |" in text
    assert text.index("- **B1** `") < text.index("- **B2** `") < text.index("- **B9** `")


def test_a_keyless_benchmark_skips_a_number_another_row_keeps(tmp_path):
    """A row that keeps its own B2 sits in a later table; the keyless rows number B1, B3: none shares B2."""
    sel = {"algo": "iql", "variant": "alone", "seeds": 1}
    flags = {"algos": ["iql"], "variants": ["alone"], "seeds": ["1"], "updates": 20, "precision": "float32"}
    for name, rate in (("a", 100.0), ("b", 300.0), ("kept", 200.0)):
        row = dict(sel, updates=20, precision="float32", compute_dtype="float32")
        row.update(updates_per_s_per_seed=rate, updates_per_s_total=rate)
        meta = {"device": "gpu NVIDIA H100 80GB HBM3", "flags": flags}
        _write(tmp_path / "d" / f"{name}.json", {"meta": meta, "rows": [row]})
    manifest = _manifest(
        [_run(tmp_path, best=(1.0, 0.0))],
        [
            {"id": "a", "source": "d/a.json", "row": sel, "commit": "abc1234"},
            {"id": "b", "source": "d/b.json", "row": sel, "commit": "abc1234"},
        ],
    )
    kept = {"id": "k", "source": "d/kept.json", "row": sel, "commit": "abc1234", "key": "B2"}
    manifest["speed"]["tables"].append({"title": "Later", "rows": [kept]})
    text = rt.render(manifest, tmp_path)
    assert "| 100 | 100 | float32 | H100 | `abc1234` | bench, 20 updates |  | **B1** |" in text
    assert "| 300 | 300 | float32 | H100 | `abc1234` | bench, 20 updates |  | **B3** |" in text
    assert "| 200 | 200 | float32 | H100 | `abc1234` | bench, 20 updates |  | **B2** |" in text
    assert text.count("- **B2** `") == 1 and "--out=kept.json" in text.split("- **B2** `")[1].split("\n")[0]
