"""notebooks/explore_cocoa.ipynb runs headless at its tiny size and writes both runs' results.

The notebook is executed as committed (the .ipynb, built from notebooks/explore_cocoa.py) in a python3
kernel of this interpreter (sys.executable), with COCOA_NOTEBOOK_TINY=1, the Agg backend, and its runs and dataset in a
temporary directory. A cell that raises fails the test (nbclient's CellExecutionError).
"""

import json
import os
import pathlib
import sys

import pytest

nbclient = pytest.importorskip("nbclient")
nbformat = pytest.importorskip("nbformat")
pytest.importorskip("ipykernel")
pytest.importorskip("matplotlib")

REPO = pathlib.Path(__file__).resolve().parents[1]
NOTEBOOK = REPO / "notebooks" / "explore_cocoa.ipynb"


@pytest.mark.slow  # ~60 s, a tenth of the suite: `make test-all` runs it
def test_notebook_runs_tiny_and_writes_both_summaries(tmp_path, monkeypatch):
    workdir = tmp_path / "runs"
    # The kernel inherits this environment (and with it the suite's fast-compile XLA_FLAGS).
    monkeypatch.setenv("COCOA_NOTEBOOK_TINY", "1")
    monkeypatch.setenv("COCOA_NOTEBOOK_WORKDIR", str(workdir))
    monkeypatch.setenv("COCOA_JAX_DATASET_DIR", str(tmp_path / "datasets"))
    monkeypatch.setenv("MPLBACKEND", "Agg")
    # The kernel must import this checkout's cocoa_jax, also when it is not installed.
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join(filter(None, [str(REPO), os.environ.get("PYTHONPATH")])))
    # A python3 kernelspec of this interpreter, found first (JUPYTER_PATH precedes the user's and the
    # environment's kernelspecs), so a user's own "python3" kernel cannot stand in for it.
    spec = tmp_path / "jupyter" / "kernels" / "python3"
    spec.mkdir(parents=True)
    (spec / "kernel.json").write_text(
        json.dumps(
            {
                "argv": [sys.executable, "-m", "ipykernel_launcher", "-f", "{connection_file}"],
                "display_name": "Python 3",
                "language": "python",
            }
        )
    )
    monkeypatch.setenv("JUPYTER_PATH", str(tmp_path / "jupyter"))

    nb = nbformat.read(NOTEBOOK, as_version=4)
    client = nbclient.NotebookClient(
        nb, kernel_name="python3", timeout=300, resources={"metadata": {"path": str(NOTEBOOK.parent)}}
    )
    client.execute()  # raises CellExecutionError if any cell raises

    outputs = [o for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", [])]
    text = "".join(o.get("text", "") for o in outputs if o.output_type == "stream")
    assert "TINY=True" in text
    assert not [o for o in outputs if o.output_type == "error"]

    for run in ("iql", "iql_cocoa"):
        summary = json.loads((workdir / run / "summary.json").read_text())
        assert summary["complete"] and summary["num_seeds"] == 2 and summary["cocoa"] == (run == "iql_cocoa")
        assert len(summary["last_k_score_per_seed"]) == 2
        rows = (workdir / run / "metrics.jsonl").read_text().splitlines()
        assert len(rows) == summary["epochs"]
    for figure in ("anchors_pca.png", "delta_spread.png", "learning_curves.png"):
        assert (workdir / figure).stat().st_size > 0
    assert "| IQL+COCOA |" in text  # the final table


def test_notebook_is_built_from_its_source():
    """The committed .ipynb has the cells of notebooks/explore_cocoa.py (rebuild: jupytext --to ipynb)."""
    jupytext = pytest.importorskip("jupytext")
    source = jupytext.read(NOTEBOOK.with_suffix(".py"))
    built = nbformat.read(NOTEBOOK, as_version=4)
    assert [(c.cell_type, c.source) for c in built.cells] == [(c.cell_type, c.source) for c in source.cells]
    assert not any(c.get("outputs") for c in built.cells if c.cell_type == "code")  # committed without outputs
