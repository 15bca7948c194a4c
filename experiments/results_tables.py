"""Write docs/results.md, the score and speed tables, from the manifest benchmarks/results.json.

    python -m experiments.results_tables            # (re)write docs/results.md
    python -m experiments.results_tables --check    # exit 1 if docs/results.md is not what this would write

The manifest lists curated rows. Each row names the JSON file (a run's ``summary.json``/``config.json``, a
run's ``metrics.jsonl``, or an ``experiments.bench_train`` JSON) and the keys or row selector its numbers are
read from; the page is built from those numbers only. A row carries its own number (``value_in_manifest``)
only where no JSON in the repository holds it, and the page marks such values with a dagger. A row whose file
or key is missing raises :class:`ResultsError` naming both. The output depends on the manifest and the files
alone, so it is the same on every machine.
"""

from __future__ import annotations

import argparse
import difflib
import gzip
import json
import statistics
import sys
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
MANIFEST = ROOT / "benchmarks" / "results.json"
OUT = ROOT / "docs" / "results.md"

ALGO_NAMES = {"bc": "BC", "cql": "CQL", "iql": "IQL", "mopo": "MOPO", "mobile": "MOBILE"}
PRECISIONS = {"float32": "float32", "tensorfloat32": "TF32", "bfloat16": "bf16"}
DAGGER = " †"


def _algo(name: str) -> str:
    return ALGO_NAMES.get(name, name.upper())


_MISSING = object()


class ResultsError(ValueError):
    """A manifest row points at a file, key or row that is not there."""


def read_jsonl_text(path: Path) -> str:
    """The text of a file, gzip-decompressed if it ends in ``.gz`` (how finished runs' JSONL logs are kept in
    the repository)."""
    return gzip.decompress(path.read_bytes()).decode() if path.suffix == ".gz" else path.read_text()


class Sources:
    """The JSON files under one benchmarks directory, read once each."""

    def __init__(self, bench_dir: Path):
        self.dir = Path(bench_dir)
        self._docs: dict[str, Any] = {}

    def doc(self, rel: str) -> Any:
        if rel not in self._docs:
            path = self.dir / rel
            if not path.is_file():
                raise ResultsError(f"{path}: file not found (named in the manifest)")
            text = read_jsonl_text(path)  # any file: only a .gz one is decompressed
            try:
                if rel.endswith((".jsonl", ".jsonl.gz")):
                    self._docs[rel] = [json.loads(line) for line in text.splitlines() if line.strip()]
                else:
                    self._docs[rel] = json.loads(text)
            except json.JSONDecodeError as e:
                raise ResultsError(f"{path}: not valid JSON ({e})") from e
        return self._docs[rel]

    def get(self, rel: str, key: str, row: dict | None = None, default: Any = _MISSING) -> Any:
        """``key`` (dotted) of file ``rel``; with ``row``, of the one entry of its ``rows`` matching it."""
        obj = self.doc(rel)
        where = str(self.dir / rel)
        if row is not None:
            rows = obj if isinstance(obj, list) else obj.get("rows") if isinstance(obj, dict) else None
            if not isinstance(rows, list):
                raise ResultsError(f"{where}: key 'rows' not found (selector {_show(row)})")
            matches = [r for r in rows if all(r.get(k, _MISSING) == v for k, v in row.items())]
            if len(matches) != 1:
                raise ResultsError(f"{where}: {len(matches)} rows match {_show(row)}, need exactly one")
            obj, where = matches[0], f"{where} row {_show(row)}"
        for part in key.split("."):
            if not isinstance(obj, dict) or part not in obj:
                if default is not _MISSING:
                    return default
                raise ResultsError(f"{where}: key '{key}' not found")
            obj = obj[part]
        return obj


def _show(row: dict) -> str:
    return json.dumps(row, sort_keys=True)


def _rate(x: float) -> str:
    return f"{round(x):,}" if x >= 100 else f"{x:.1f}"


def _pm(mean: float, std: float) -> str:
    return f"{mean:.1f} ± {std:.1f}"


def _updates(n: int) -> str:
    if n >= 1_000_000 and n % 1_000_000 == 0:
        return f"{n // 1_000_000}M"
    return f"{n // 1000}k" if n >= 1000 and n % 1000 == 0 else f"{n:,}"


def table_lines(header: list[str], rows: list[list[str]]) -> list[str]:
    """A markdown table's lines."""
    out = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    return out + ["| " + " | ".join(r) + " |" for r in rows]


def _best_from_curve(src: Sources, summary: str, best: dict) -> tuple[float, float]:
    """CORL's best as the trainer computes it: each seed's maximum over the curve's evaluations (the
    ``curve_key`` entries of ``metrics.jsonl``) and the last-k window (``window_key`` of the summary), then the
    mean and (population) std over seeds."""
    curve = best["curve"]
    lines = src.doc(curve)
    evals = [line[best["curve_key"]] for line in lines if line.get(best["curve_key"]) is not None]
    if not evals:
        raise ResultsError(f"{src.dir / curve}: key '{best['curve_key']}' not found in any line")
    evals += src.get(summary, best["window_key"])
    per_seed = [max(float(e[s]) for e in evals) for s in range(len(evals[0]))]
    return statistics.fmean(per_seed), statistics.pstdev(per_seed)


def _evaluator(src: Sources, config: str, keys: dict) -> str:
    backend = src.get(config, keys["eval_backend"])
    if backend == "auto":
        backend = "cpu" if src.get(config, keys["backend"]) == "cpu" else "mjx"
    if backend == "cpu":
        return "C MuJoCo"
    it, ls = src.get(config, keys["solver_iterations"]), src.get(config, keys["ls_iterations"])
    return "MJX" if it is None else f"MJX, solver {it}/{ls}"


def _command_lines(rows: list[dict]) -> list[str]:
    """One item per run, or per set of rows with the same command and ``how`` (one recipe over several
    tasks or datasets), in the order of their first row, naming every row's files."""
    groups: dict[tuple[str, str], list[dict]] = {}
    for r in rows:
        groups.setdefault((r["command"], r["how"]), []).append(r)
    out = []
    for g in groups.values():
        files = [
            f"`{r['summary']}`" + (f", best from `{Path(r['best']['curve']).name}`" if "best" in r else "") for r in g
        ]
        names = ", ".join(f"**{r['run']}**" for r in g)
        numbers = files[0] if len(g) == 1 else "; ".join(f"{r['run']} {f}" for r, f in zip(g, files))
        out.append(f"- {names} `{g[0]['command']}`. {g[0]['how']}. Numbers: {numbers}.")
    return out


def _scores(m: dict, src: Sources) -> tuple[list[str], dict[str, dict]]:
    sec, keys = m["scores"], m["scores"]["keys"]
    rows, runs, out = [], {}, []
    for r in sec["rows"]:
        s = r["summary"]
        k = {**keys, **r.get("keys", {})}
        if "best" in r:
            best = _best_from_curve(src, s, r["best"])
        else:
            best = (src.get(s, k["best_mean"]), src.get(s, k["best_std"]))
        updates = src.get(s, k["epochs"]) * src.get(s, k["steps_per_epoch"])
        runs[r["run"]] = {**r, "updates": updates}
        rows.append(
            [
                f"**{r['run']}**",
                _algo(src.get(s, k["algo"])),
                "+COCOA" if src.get(s, k["cocoa"]) else "alone",
                src.get(s, k["task"]),
                r["data"],
                _updates(updates),
                str(src.get(s, k["seeds"])),
                _pm(src.get(s, k["last_k_mean"]), src.get(s, k["last_k_std"])),
                _pm(*best),
                _evaluator(src, r["config"], sec["config_keys"]),
                r["card"],
                f"`{r['commit']}`",
            ]
        )
    out += ["## Scores", "", *sec["intro"], ""]
    out += table_lines(
        [
            "run",
            "algorithm",
            "variant",
            "task",
            "data",
            "updates",
            "seeds",
            "last-10",
            "best",
            "evaluation",
            "card",
            "commit",
        ],
        rows,
    )
    out += ["", "Commands (the files the numbers are read from, under `benchmarks/`):", ""]
    out += _command_lines(sec["rows"])
    out += ["", "Notes:", "", *[f"- {n}" for n in sec["notes"]], ""]
    return out, runs


def _bench_command(flags: dict, source: str, extra: str | None) -> str:
    """The ``experiments.bench_train`` command line that wrote ``source``, from the flags its JSON records."""
    for k in ("algos", "variants", "seeds", "updates", "precision"):
        if k not in flags:
            raise ResultsError(f"{source}: key 'meta.flags.{k}' not found")
    parts = [
        "python -m experiments.bench_train",
        f"--algos={','.join(flags['algos'])}",
        f"--variants={','.join(flags['variants'])}",
        f"--seeds={','.join(map(str, flags['seeds']))}",
        f"--updates={flags['updates']}",
        f"--precision={flags['precision']}",
    ]
    defaults = {
        "compute_dtype": "float32",
        "batch_size": 256,
        "env": "hopper",
        "dataset_size": 100_000,
        "horizon": 1,
        "anchor_mode": "precomputed",
        "anchor_dtype": "float32",
        "unroll": 1,
        "repeats": 3,
        "fused_head": False,
        "fused_head_impl": "jnp",
        "remat_head": False,
        "task": "hopper-medium-v2",
        "rollout_length": None,
    }
    for k, v in defaults.items():
        if k in flags and flags[k] != v:
            parts.append(f"--{k}" if flags[k] is True else f"--{k}={flags[k]}")
    if extra:
        parts.append(extra)
    return " ".join(parts + [f"--out={Path(source).name}"])


def _key_order(key: str) -> tuple[int, int]:
    """Benchmark items by number (B2 before B10), the others after them in the order they came (a stable sort)."""
    return (0, int(key[1:])) if key[:1] == "B" and key[1:].isdigit() else (1, 0)


def _script_item(key: str, command: str, files: list[str]) -> str:
    """The item of rows that one script call wrote, one file per row: ``dir/{a,b}.json`` when they share a folder."""
    folders = {str(Path(f).parent) for f in files}
    if len(files) > 1 and len(folders) == 1:
        stems = ",".join(Path(f).stem for f in files)
        numbers = f"{folders.pop()}/{{{stems}}}.json"
    else:
        numbers = ", ".join(files)
    how = "each row one `experiments.bench_train` process, its flags in its JSON's `meta.flags`"
    return f"- **{key}** `{command}`: {how}. Numbers: `{numbers}`."


def _precision(p: str, dtype: str) -> str:
    name = PRECISIONS.get(p, p)
    return f"{name} + {PRECISIONS.get(dtype, dtype)} activations" if dtype != "float32" else name


class _Speed:
    """The speed tables: one list of cells per row, the rates by row id (for targets and comparisons) and
    the command list, keyed in order of first use."""

    HEADER = [
        "algorithm",
        "variant",
        "seeds",
        "updates/s per seed",
        "aggregate",
        "precision",
        "card",
        "commit",
        "what",
        "target or comparison",
        "run",
    ]

    def __init__(self, m: dict, src: Sources, runs: dict[str, dict]):
        self.sec, self.src, self.runs, self.cards = m["speed"], src, runs, m["cards"]
        self.rates: dict[str, float] = {}
        self.commands: dict[str, str] = {}
        self.bench_keys: dict[str, str] = {}
        self.auto_keys = 0  # the B numbers given so far to benchmarks without their own "key"
        # numbers rows keep as their own: a keyless benchmark after them skips these, not shares one
        self.own_keys = {r["key"] for t in self.sec["tables"] for r in t["rows"] if "key" in r}
        self.bench_files: dict[str, list[str]] = {}

    def authors_row(self, r: dict) -> list[str]:
        v, a = r["value_in_manifest"], self.sec["authors"]
        self.rates[r["id"]] = v["per_seed"]
        self.commands.setdefault("A", f"- **A** † {a['command']}; {a['why_in_manifest']}.")
        return [
            _algo(v["algo"]),
            "+COCOA" if v["variant"] == "cocoa" else "alone",
            str(v["seeds"]),
            _rate(v["per_seed"]) + DAGGER,
            _rate(v["per_seed"] * v["seeds"]) + DAGGER,
            a["precision"],
            a["card"],
            a["commit"],
            "authors' code",
            "",
            "**A**",
        ]

    def run_row(self, r: dict) -> list[str]:
        if r["run"] not in self.runs:
            raise ResultsError(f"speed row {r['id']}: run '{r['run']}' is not a score row")
        run, k, get = self.runs[r["run"]], self.sec["run_keys"], self.src.get
        s = run["summary"]
        per_seed, seeds, calls = get(s, k["per_seed"]), get(s, k["seeds"]), get(s, k["calls"], default=None)
        self.rates[r["id"]] = per_seed
        what = r.get("what") or f"{_updates(run['updates'])}-update run" + (
            f", {calls} processes" if calls and calls > 1 else ""
        )
        return [
            _algo(get(s, k["algo"])),
            "+COCOA" if get(s, k["cocoa"]) else "alone",
            str(seeds),
            _rate(per_seed),
            _rate(per_seed * seeds),
            r["precision"],
            r["card"],
            f"`{run['commit']}`",
            what,
            "",
            f"**{r['run']}**",
        ]

    def bench_row(self, r: dict) -> list[str]:
        f, sel, k = r["source"], r["row"], self.sec["bench_keys"]

        def get(key):
            return self.src.get(f, key, sel)

        self.rates[r["id"]] = get(k["per_seed"])
        # Rows one script call wrote (``command``: the call) share one item; others name their own file's.
        group = r.get("command", f)
        if group not in self.bench_keys:
            # a row's own "key" keeps a later benchmark's number when it joins an earlier table; the others
            # number themselves in the order they appear
            if "key" not in r:
                self.auto_keys += 1
                while f"B{self.auto_keys}" in self.own_keys:  # taken by a row that keeps its own
                    self.auto_keys += 1
            self.bench_keys[group] = r.get("key") or f"B{self.auto_keys}"
            self.bench_files[group] = []
        key = self.bench_keys[group]
        if f not in self.bench_files[group]:
            self.bench_files[group].append(f)
        if "command" in r:
            self.commands[key] = _script_item(key, r["command"], self.bench_files[group])
        elif key not in self.commands:
            cmd = _bench_command(self.src.get(f, k["flags"]), f, r.get("command_extra"))
            self.commands[key] = f"- **{key}** `{cmd}`. Numbers: `{f}`."
        device = str(self.src.get(f, k["card"])).removeprefix("gpu ")
        return [
            _algo(get(k["algo"])),
            "+COCOA" if get(k["variant"]) == "cocoa" else "alone",
            str(get(k["seeds"])),
            _rate(get(k["per_seed"])),
            _rate(get(k["aggregate"])),
            _precision(get(k["precision"]), get(k["compute_dtype"])),
            self.cards.get(device, device),
            f"`{r['commit']}`",
            f"{r.get('what', 'bench')}, {get(k['updates']):,} updates",
            "",
            f"**{key}**",
        ]

    def target(self, r: dict) -> str:
        v = self.rates[r["id"]]
        other = r.get("target", {}).get("of") or r.get("compare")
        if other is not None and other not in self.rates:
            raise ResultsError(f"speed row {r['id']}: no row '{other}' to compare with")
        if "target" in r:
            t = r["target"]
            if "min_per_seed" in t:
                return f"≥ {t['min_per_seed']:,}: {'met' if v >= t['min_per_seed'] else '**missed**'}"
            ratio = self.rates[other] / v
            verdict = "met" if ratio <= t["max_slowdown"] else "**missed**"
            return f"≤ {t['max_slowdown']}× {t['name']}: {ratio:.2f}×, {verdict}"
        if other is not None:
            ratio = v / self.rates[other]
            return f"{ratio:.0f}× the authors' code" if ratio >= 10 else f"{ratio:.1f}× the authors' code"
        return ""

    def lines(self) -> list[str]:
        tables = []
        for t in self.sec["tables"]:
            cells = [
                (
                    r,
                    self.authors_row(r)
                    if "value_in_manifest" in r
                    else self.run_row(r)
                    if "run" in r
                    else self.bench_row(r),
                )
                for r in t["rows"]
            ]
            tables.append((t["title"], cells))
        out = ["## Training speed", "", *self.sec["intro"], ""]
        for title, cells in tables:  # targets after every row, so that a row may compare with a later one
            for r, c in cells:
                c[9] = self.target(r)
            out += [f"### {title}", ""] + table_lines(self.HEADER, [c for _, c in cells]) + [""]
        runs = list(self.runs)
        out += [
            "Commands (the files the numbers are read from, under `benchmarks/`):",
            "",
            *(self.commands[k] for k in sorted(self.commands, key=_key_order)),
        ]
        if runs:
            out.append(f"- **{runs[0]}**-**{runs[-1]}**: the score table's commands.")
        return out + ["", "Notes:", "", *[f"- {n}" for n in self.sec["notes"]], ""]


def _fill(lines: list[str], values: dict, src: Sources) -> list[str]:
    """Replace each ``{name}`` of ``values`` in the prose by the number(s) its file and key hold."""
    text = {}
    for name, v in values.items():
        row = v.get("row")
        if "std" in v:
            text[name] = _pm(src.get(v["source"], v["mean"], row), src.get(v["source"], v["std"], row))
        else:
            text[name] = _rate(src.get(v["source"], v["key"], row))
    out = []
    for line in lines:
        for name, t in text.items():
            line = line.replace("{" + name + "}", t)
        out.append(line)
    return out


def render(manifest: dict, bench_dir: Path = MANIFEST.parent) -> str:
    """The page for ``manifest``, its files read under ``bench_dir``."""
    src = Sources(bench_dir)
    lines = [
        f"# {manifest['title']}",
        "",
        "<!-- Generated by `python -m experiments.results_tables` from `benchmarks/results.json`. "
        "Do not edit by hand. -->",
        "",
    ]
    for para in manifest["intro"]:
        lines += [para, ""]
    score_lines, runs = _scores(manifest, src)
    lines = _fill(lines + score_lines + _Speed(manifest, src, runs).lines(), manifest.get("values", {}), src)
    while lines and lines[-1] == "":
        lines.pop()
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--manifest", type=Path, default=MANIFEST)
    p.add_argument("--out", type=Path, default=OUT)
    p.add_argument("--check", action="store_true", help="exit 1 if --out differs from what would be written")
    args = p.parse_args(argv)
    try:
        text = render(json.loads(args.manifest.read_text()), args.manifest.parent)
    except ResultsError as e:
        print(f"results_tables: {e}", file=sys.stderr)
        return 2
    if args.check:
        current = args.out.read_text() if args.out.is_file() else ""
        if current != text:
            diff = difflib.unified_diff(
                current.splitlines(), text.splitlines(), str(args.out), "regenerated", lineterm="", n=1
            )
            print("\n".join(list(diff)[:40]), file=sys.stderr)
            print(f"{args.out} is stale: run `python -m experiments.results_tables`", file=sys.stderr)
            return 1
        return 0
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
