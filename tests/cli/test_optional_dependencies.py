"""A command that needs an optional dependency says so, naming the extra that installs it,
before it does any work, in one line."""

from __future__ import annotations

import sys

import pytest
from helpers import run


@pytest.fixture
def no_matplotlib(monkeypatch):
    # None in sys.modules makes `import matplotlib...` raise ImportError.
    for name in ("matplotlib", "matplotlib.figure", "matplotlib.pyplot"):
        monkeypatch.setitem(sys.modules, name, None)


def test_sweep_without_matplotlib_is_refused_before_it_runs(tmp_path, no_matplotlib):
    out = tmp_path / "sweep"
    rc, stdout, err = run(["sweep", "--n", 8, "--duration", 0.1, "--out", out, "--quiet"])
    assert rc == 2 and stdout == ""
    assert len(err.strip().splitlines()) == 1
    assert "jaxquad[plot]" in err and "--no-plots" in err
    assert not out.exists()  # nothing simulated, nothing written


@pytest.mark.parametrize(
    "argv",
    [
        [
            "simulate",
            "--preset",
            "seed004",
            "--scenario",
            "seed004",
            "--duration",
            0.01,
            "--dt",
            1e-3,
        ],
        ["track", "--preset", "seed004", "--trajectory", "circle", "--duration", 0.5, "--dt", 1e-2],
        ["ground", "--preset", "example", "--turn-radius", 20, "--speed-kmh", 80],
    ],
)
def test_plot_option_without_matplotlib_is_refused_first(tmp_path, no_matplotlib, argv):
    out = tmp_path / "out.csv"
    rc, _, err = run([*argv, "--out", out, "--plot", tmp_path / "out.png"])
    assert rc == 2, err
    assert len(err.strip().splitlines()) == 1 and "jaxquad[plot]" in err, err
    assert not out.exists()


def test_convert_without_pyulog_is_refused_first(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "pyulog", None)
    log = tmp_path / "flight.ulg"
    log.write_bytes(b"ULog\x01\x12\x35\x01" + bytes(8))
    rc, stdout, err = run(["convert", log, "--out", tmp_path / "f.csv"])
    assert rc == 2 and stdout == "" and len(err.strip().splitlines()) == 1
    assert "jaxquad[ulog]" in err
    assert not (tmp_path / "f.csv").exists()


def test_tune_with_the_cma_baseline_without_cma_is_refused_first(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "cma", None)
    out = tmp_path / "tuned"
    rc, stdout, err = run(["tune", "--out", out, "--baseline", "cma", "--quiet"])
    assert rc == 2 and stdout == "" and len(err.strip().splitlines()) == 1, err
    assert "jaxquad[tune]" in err
    assert not (out / "history.csv").exists()  # nothing flown


def test_tune_without_matplotlib_is_refused_first(tmp_path, no_matplotlib):
    rc, _, err = run(["tune", "--out", tmp_path / "tuned", "--quiet"])
    assert rc == 2 and len(err.strip().splitlines()) == 1, err
    assert "jaxquad[plot]" in err and "--no-plots" in err
