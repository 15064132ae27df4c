"""Files jaxquad writes get the mode any program's would (0o666 less the umask), although
they are written through a temporary file and renamed, so a user's group can read them."""

from __future__ import annotations

import os
import stat

import numpy as np
import pytest

import jaxquad as jq
from jaxquad.io import write_trajectory
from jaxquad.sweep.run import _write_npz, _write_text


@pytest.fixture(params=[0o022, 0o077, 0o002])
def umask(request):
    old = os.umask(request.param)
    yield request.param
    os.umask(old)


def _mode(path) -> int:
    return stat.S_IMODE(os.stat(path).st_mode)


def test_written_files_follow_the_umask(tmp_path, umask):
    p = jq.preset("seed004")
    states = jq.rollout(p, jq.hover_state(p), np.full((3, 4), 600.0), 1e-3)
    t = np.arange(4) * 1e-3
    written = [tmp_path / "trajectory.csv", tmp_path / "trajectory.npz"]
    for path in written:
        write_trajectory(path, t, states)
    _write_text(tmp_path / "summary.json", "{}\n")
    _write_npz(tmp_path / "vehicles.npz", {"index": np.arange(3)})
    written += [tmp_path / "summary.json", tmp_path / "vehicles.npz"]
    for path in written:
        assert _mode(path) == 0o666 & ~umask, path.name
    # Nothing temporary is left beside them.
    assert sorted(f.name for f in tmp_path.iterdir()) == sorted(f.name for f in written)
