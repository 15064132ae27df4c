"""The command line's persistent compilation cache: a second run of the same physics loads the
compiled program instead of compiling it, with the same results; JAXQUAD_CACHE=0, a cache of
the user's own (JAX_COMPILATION_CACHE_DIR) and `bench` leave it alone."""

from __future__ import annotations

import os
import subprocess
import sys

import numpy as np
import pytest
from helpers import small_study

from jaxquad.cli import _use_persistent_cache, cache_dir


def _env(tmp_path, **extra):
    env = dict(os.environ, XDG_CACHE_HOME=str(tmp_path / "xdg"), JAX_LOG_COMPILES="1")
    env.pop("JAX_COMPILATION_CACHE_DIR", None)  # the suite's own cache
    env["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"] = "0"  # the suite compiles at -O0: fast
    env.update(extra)
    return env


def _sweep(tmp_path, config, out, env):
    args = ["sweep", "--config", str(config), "--out", str(tmp_path / out), "--no-plots"]
    done = subprocess.run(
        [sys.executable, "-m", "jaxquad.cli", *args], capture_output=True, text=True, env=env
    )
    assert done.returncode == 0, done.stderr
    return done.stderr


def _entries(tmp_path):
    folder = tmp_path / "xdg" / "jaxquad" / "xla"
    return sorted(p.name for p in folder.glob("jit_flight-*")) if folder.is_dir() else []


@pytest.mark.multiprocess
def test_a_second_sweep_loads_its_compiled_flight_and_gives_the_same_vehicles(tmp_path):
    config = small_study(tmp_path, n=40)
    first = _sweep(tmp_path, config, "a", _env(tmp_path))
    assert "Finished XLA compilation of jit(flight)" in first
    assert "cache hit for 'jit_flight'" not in first
    stored = _entries(tmp_path)
    assert stored  # written under $XDG_CACHE_HOME/jaxquad/xla
    # Another n: the same compiled program (one block of 64 either way), the first 30 of the
    # same vehicles, bit for bit.
    second = _sweep(tmp_path, small_study(tmp_path, n=30), "b", _env(tmp_path))
    # every device's flight came from the cache (one hit per program it built)
    hits = second.count("Persistent compilation cache hit for 'jit_flight'")
    assert hits >= 1 and hits == second.count("Finished XLA compilation of jit(flight)")
    assert _entries(tmp_path) == stored
    # On an AVX-512 CPU XLA logs six false "could lead to ... SIGILL" lines per program it
    # loads; the command drops them and forwards the rest of its stderr (the lines above).
    assert "Target machine feature" not in second
    a, b = np.load(tmp_path / "a" / "vehicles.npz"), np.load(tmp_path / "b" / "vehicles.npz")
    assert sorted(a.files) == sorted(b.files)
    for key in a.files:
        np.testing.assert_array_equal(a[key][:30], b[key], err_msg=key)


@pytest.fixture
def no_cache_set():
    """JAX with no persistent cache configured, as a user's process starts (the suite sets
    its own; restored afterwards). Nothing compiles in between."""
    import jax

    before = jax.config.jax_compilation_cache_dir
    jax.config.update("jax_compilation_cache_dir", None)
    yield jax
    jax.config.update("jax_compilation_cache_dir", before)


def test_the_cache_is_left_alone_when_opted_out_or_set_by_the_user(
    no_cache_set, monkeypatch, tmp_path
):
    jax = no_cache_set
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    for value in ("0", "off", "no"):
        monkeypatch.setenv("JAXQUAD_CACHE", value)
        _use_persistent_cache("sweep")
        assert jax.config.jax_compilation_cache_dir is None
    monkeypatch.delenv("JAXQUAD_CACHE")
    for command in ("bench", "presets", "convert"):  # it times compiles; they compile nothing
        _use_persistent_cache(command)
        assert jax.config.jax_compilation_cache_dir is None
    assert not (tmp_path / "jaxquad").exists()
    jax.config.update("jax_compilation_cache_dir", str(tmp_path / "own"))
    _use_persistent_cache("sweep")
    assert jax.config.jax_compilation_cache_dir == str(tmp_path / "own")
    jax.config.update("jax_compilation_cache_dir", None)
    _use_persistent_cache("tune")
    assert jax.config.jax_compilation_cache_dir == str(tmp_path / "jaxquad" / "xla")
    assert (tmp_path / "jaxquad" / "xla").is_dir()


def test_the_cache_lives_under_xdg_cache_home(monkeypatch, tmp_path):
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    assert cache_dir() == tmp_path / "jaxquad" / "xla"
    monkeypatch.delenv("XDG_CACHE_HOME")
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    assert cache_dir() == tmp_path / "home" / ".cache" / "jaxquad" / "xla"
