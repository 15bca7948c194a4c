"""experiments/detached.sh: a job started by one call outlives the call's process group (what a lent machine
kills when a command returns), later waits see it running, and the wait after its end ships its files and
returns its exit status."""

import contextlib
import os
import pathlib
import signal
import subprocess
import time

REPO = pathlib.Path(__file__).resolve().parents[1]
SCRIPT = REPO / "experiments" / "detached.sh"


def _call(args: list[str], root: pathlib.Path, out: pathlib.Path, group: bool = False):
    """One 'call': the script in a process group of its own, as the machine runs a command."""
    out.mkdir(parents=True, exist_ok=True)
    env = os.environ | {"DETACHED_ROOT": str(root), "OUT": str(out)}
    return subprocess.Popen(
        ["bash", str(SCRIPT), *args], cwd=REPO, env=env, start_new_session=group, stdout=subprocess.PIPE, text=True
    )


def test_job_outlives_the_call_and_ships_at_its_end(tmp_path):
    root, flag = tmp_path / "jobs", tmp_path / "go"
    # the job waits for a file, so the test decides when it ends; then it writes to its OUT and fails with 7
    line = f"while [ ! -f {flag} ]; do sleep 0.1; done; echo made > $OUT/result.txt; exit 7"
    start = _call(["start", "j", line], root, tmp_path / "out1", group=True)
    assert start.wait(10) == 0 and "started" in start.stdout.read()
    with contextlib.suppress(ProcessLookupError):  # the call's group goes (empty unless the job is in it)
        os.killpg(start.pid, signal.SIGKILL)
    again = _call(["start", "j", "true"], root, tmp_path / "out1")
    assert again.wait(10) == 1 and "already runs" in again.stdout.read()
    early = _call(["wait", "j", "1"], root, tmp_path / "out2")
    assert early.wait(20) == 3
    assert (tmp_path / "out2" / "log_j.txt").exists() and not (tmp_path / "out2" / "result.txt").exists()
    flag.touch()
    late = _call(["wait", "j", "30"], root, tmp_path / "out3")
    assert late.wait(40) == 7 and "status 7" in late.stdout.read()
    assert (tmp_path / "out3" / "result.txt").read_text() == "made\n"


def test_wait_without_a_job_fails(tmp_path):
    call = _call(["wait", "nothing", "1"], tmp_path / "jobs", tmp_path / "out")
    t0 = time.monotonic()
    assert call.wait(10) == 1 and "no job" in call.stdout.read() and time.monotonic() - t0 < 5
