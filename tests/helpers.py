"""What several test files share."""

from __future__ import annotations

import contextlib
import io

from jaxquad.cli import main


def run(argv: list[object]) -> tuple[int, str, str]:
    """`jaxquad` with the arguments `argv` (str() of each), in this process: (exit status,
    stdout, stderr)."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        rc = main([str(a) for a in argv])
    return rc, out.getvalue(), err.getvalue()
