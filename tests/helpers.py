"""What several test files share."""

from __future__ import annotations

import contextlib
import io
import json
import os
import subprocess
import sys

from jaxquad.cli import main


def run(argv: list[object]) -> tuple[int, str, str]:
    """`jaxquad` with the arguments `argv` (str() of each), in this process: (exit status,
    stdout, stderr)."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        rc = main([str(a) for a in argv])
    return rc, out.getvalue(), err.getvalue()


def child_json(code: str, *argv: str, env: dict | None = None) -> dict:
    """Run `code` in a fresh Python with XLA_FLAGS and JAXQUAD_XLA_FLAGS cleared (then `env`
    added); returns the JSON object it prints last."""
    clean = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", "JAXQUAD_XLA_FLAGS")}
    proc = subprocess.run(
        [sys.executable, "-c", code, *argv],
        capture_output=True,
        text=True,
        env=clean | (env or {}),
        check=False,
        timeout=600,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    return json.loads(proc.stdout.strip().splitlines()[-1])
