"""`jaxquad sweep`: one-line errors, resuming after a kill, and several devices and processes."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from helpers import run, small_study

from jaxquad import sweep
from jaxquad.cli import main


def _cli(*args, env_extra=None, **kw):
    env = dict(os.environ, **(env_extra or {}))
    return subprocess.run(
        [sys.executable, "-m", "jaxquad.cli", "sweep", *args],
        capture_output=True,
        text=True,
        env=env,
        **kw,
    )


@pytest.mark.parametrize(
    "args, needle",
    [
        (["--n", "0"], "--n"),
        (["--duration", "0.2"], "--duration"),
        (["--preset", "blimp"], "--preset blimp"),
        (["--params", "missing.toml"], "--params"),
        (["--config", "missing.toml"], "missing.toml"),
        (["--chunk", "x"], "--chunk"),
        (["--coordinator", "localhost:1"], "--num-processes"),
    ],
)
def test_cli_errors_are_one_line(tmp_path, capsys, args, needle):
    status = main(["sweep", "--out", str(tmp_path / "out"), *args])
    err = capsys.readouterr().err
    assert status == 2 and needle in err and err.count("\n") == 1
    assert "Traceback" not in err


def _reference(tmp_path: Path, config: Path, chunk: int) -> Path:
    """An uninterrupted sweep in this process (its program is shared with the other tests)."""
    out = tmp_path / "reference"
    sweep.run_sweep(sweep.load_study(config), out, chunk=chunk, progress=False, plots=False)
    return out


@pytest.mark.slow
@pytest.mark.multiprocess
def test_cli_resume_after_a_kill_gives_the_uninterrupted_summary(tmp_path):
    config = small_study(tmp_path, n=512)
    reference = _reference(tmp_path, config, chunk=512)
    out = tmp_path / "killed"
    args = ["--config", str(config), "--out", str(out), "--chunk", "128", "--no-plots"]
    proc = subprocess.Popen(
        [sys.executable, "-m", "jaxquad.cli", "sweep", *args, "--quiet"],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    deadline = time.time() + 240
    while not (out / "chunks" / "chunk-000001.npz").exists():
        assert proc.poll() is None and time.time() < deadline
        time.sleep(0.01)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    done = sorted(p.name for p in (out / "chunks").glob("chunk-*.npz"))
    assert 2 <= len(done) < 4 and not (out / "summary.json").exists()
    resumed = _cli("--out", str(out), "--resume", "--no-plots", timeout=300)
    assert resumed.returncode == 0, resumed.stderr
    assert "recovered" in resumed.stdout  # the summary table
    assert (out / "summary.json").read_bytes() == (reference / "summary.json").read_bytes()
    with np.load(out / "vehicles.npz") as a, np.load(reference / "vehicles.npz") as b:
        for key in a.files:
            np.testing.assert_array_equal(a[key], b[key])
    np.testing.assert_array_equal(
        np.load(out / "altitude.npy"), np.load(reference / "altitude.npy")
    )


@pytest.mark.slow
@pytest.mark.multiprocess
def test_several_devices_and_two_processes_give_the_same_summary(tmp_path):
    config = small_study(tmp_path, n=2200)
    reference = _reference(tmp_path, config, chunk=2200)
    expected = (reference / "summary.json").read_bytes()
    common = ["--config", str(config), "--quiet", "--no-plots", "--chunk", "1100"]
    # Two processes on this machine, coordinated by jax.distributed, share the chunks; each
    # splits the CPU into 3 devices (--cpu-devices overrides the XLA_FLAGS device count).
    with socket.socket() as s:
        s.bind(("localhost", 0))
        port = s.getsockname()[1]
    dist = ["--coordinator", f"localhost:{port}", "--num-processes", "2"]
    procs = [
        subprocess.Popen(
            [
                sys.executable,
                "-m",
                "jaxquad.cli",
                "sweep",
                *common,
                "--out",
                str(tmp_path / "multi"),
                *dist,
                "--process-id",
                str(i),
                "--cpu-devices",
                "3",
            ],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            # The suite's compile flags kept (the reference ran under them), 2 devices added.
            env=dict(
                os.environ,
                XLA_FLAGS=f"{os.environ.get('XLA_FLAGS', '')} "
                "--xla_force_host_platform_device_count=2",
            ),
        )
        for i in range(2)
    ]
    outs = [p.communicate(timeout=300) for p in procs]
    assert [p.returncode for p in procs] == [0, 0], outs
    assert (tmp_path / "multi" / "summary.json").read_bytes() == expected
    # Every vehicle's results too, to the last bit.
    want, got = np.load(reference / "vehicles.npz"), np.load(tmp_path / "multi" / "vehicles.npz")
    assert sorted(got.files) == sorted(want.files)
    for key in want.files:
        np.testing.assert_array_equal(got[key], want[key], err_msg=key)
    # Process 0 ran chunk 0 of the two (1100 vehicles: blocks of 1024 and 76 on two of its
    # 3 devices), process 1 the other.
    run = json.loads((tmp_path / "multi" / "run.json").read_text())
    assert run["vehicles_simulated"] == 1100 and len(run["devices"]) == 3
    assert run["processes"] == 2


def test_failure_paths_are_one_line_and_lose_no_finished_chunk(tmp_path):
    """Bad places and bad resumes are refused in one line; a resume rebuilds a truncated
    chunk and keeps the finished ones; the results equal an uninterrupted sweep's."""
    config = small_study(tmp_path, n=40)
    base = ["sweep", "--config", config, "--quiet", "--no-plots"]
    (tmp_path / "empty").mkdir()
    (tmp_path / "file").write_text("not a folder")
    refused = [
        (["--out", tmp_path / "empty", "--resume"], "holds no sweep to resume"),
        (["--out", tmp_path / "file"], "is not a folder"),
        (["--out", tmp_path / "x", "--chunk", "0"], "--chunk"),
        (["--out", tmp_path / "x", "--coordinator", "h:1", "--num-processes", "2",
          "--process-id", "2"], "--process-id 2"),
    ]  # fmt: skip
    for argv, needle in refused:
        rc, _, err = run([*base, *argv])
        assert rc == 2 and needle in err and err.count("\n") == 1, (argv, err)
    out = tmp_path / "out"
    assert run([*base, "--out", out, "--chunk", "16"])[0] == 0
    want = dict(np.load(out / "vehicles.npz"))
    chunks = sorted((out / "chunks").iterdir())
    assert len(chunks) == 3
    kept = {c.name: c.stat().st_mtime_ns for c in chunks[1:]}
    chunks[0].write_bytes(chunks[0].read_bytes()[:100])  # truncated
    for name in ("vehicles.npz", "summary.json"):
        (out / name).unlink()
    other = small_study(tmp_path, n=48)
    rc, _, err = run(["sweep", "--config", other, "--quiet", "--no-plots", "--out", out,
                      "--resume"])  # fmt: skip
    assert rc == 2 and "study differs" in err and err.count("\n") == 1
    rc, _, err = run([*base, "--out", out, "--resume", "--chunk", "8"])
    assert rc == 2 and "--chunk 16" in err
    rc, _, err = run([*base, "--out", out, "--resume"])
    assert rc == 0, err
    assert {c.name: c.stat().st_mtime_ns for c in sorted((out / "chunks").iterdir())[1:]} == kept
    got = dict(np.load(out / "vehicles.npz"))
    assert got.keys() == want.keys()
    for key in want:
        np.testing.assert_array_equal(got[key], want[key], err_msg=key)


@pytest.mark.slow
@pytest.mark.multiprocess
def test_a_killed_process_of_a_two_process_sweep_is_finished_by_a_resume(tmp_path):
    """Process 1 is killed after its first chunk (its second never runs); process 0 is
    stopped while it waits for it; a one-process --resume runs only the missing chunk and
    gives the uninterrupted results."""
    config = small_study(tmp_path, n=512)
    reference = _reference(tmp_path, config, chunk=512)
    out = tmp_path / "multi"
    with socket.socket() as s:
        s.bind(("localhost", 0))
        port = s.getsockname()[1]
    procs = [
        subprocess.Popen(
            [sys.executable, "-m", "jaxquad.cli", "sweep", "--config", str(config), "--quiet",
             "--no-plots", "--chunk", "128", "--out", str(out), "--coordinator",
             f"localhost:{port}", "--num-processes", "2", "--process-id", str(i)],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        for i in range(2)
    ]  # fmt: skip
    chunk = out / "chunks" / "chunk-{:06d}.npz"
    deadline = time.time() + 240
    try:
        while not Path(str(chunk).format(1)).exists():
            assert procs[1].poll() is None and time.time() < deadline
            time.sleep(0.005)
        procs[1].send_signal(signal.SIGKILL)
        procs[1].wait()
        # Process 0 finishes its own chunks (0 and 2), then waits for chunk 3.
        while not Path(str(chunk).format(2)).exists():
            assert time.time() < deadline
            time.sleep(0.01)
        time.sleep(0.5)
    finally:
        for p in procs:
            p.kill()
            p.wait()
    assert not Path(str(chunk).format(3)).exists() and not (out / "summary.json").exists()
    kept = {k: Path(str(chunk).format(k)).stat().st_mtime_ns for k in range(3)}
    resumed = _cli("--out", str(out), "--resume", "--no-plots", "--quiet", timeout=300)
    assert resumed.returncode == 0, resumed.stderr
    assert {k: Path(str(chunk).format(k)).stat().st_mtime_ns for k in range(3)} == kept
    assert (out / "summary.json").read_bytes() == (reference / "summary.json").read_bytes()
    with np.load(out / "vehicles.npz") as a, np.load(reference / "vehicles.npz") as b:
        assert sorted(a.files) == sorted(b.files)
        for key in b.files:
            np.testing.assert_array_equal(a[key], b[key], err_msg=key)
    run_info = json.loads((out / "run.json").read_text())
    assert run_info["vehicles_simulated"] == 128 and run_info["processes"] == 1
