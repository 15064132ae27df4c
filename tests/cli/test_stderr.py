"""The command's stderr filter: XLA's false alarm on loading a cached program is dropped,
everything else is forwarded unchanged and in order, including what is still written when
the process ends."""

from __future__ import annotations

import subprocess
import sys

import pytest

_ALARM = (
    "E1218 00:40:43.486942   19377 cpu_aot_loader.cc:195] Loading XLA:CPU AOT result. Target "
    "machine feature +prefer-no-gather is not  supported on the host machine. This could lead "
    "to execution errors such as SIGILL."
)

_CHILD = f"""
import os, sys
from jaxquad.cli._stderr import filter_xla_false_alarm
filter_xla_false_alarm()
filter_xla_false_alarm()  # once only
sys.stderr.write("progress 10%\\r")
sys.stderr.flush()
os.write(2, {_ALARM!r}.encode() + b"\\n")
os.write(2, b"W cpu_aot_loader.cc: another message\\n")
print("an error line", file=sys.stderr)
print("stdout untouched")
sys.stderr.write("last words without a newline")
"""


@pytest.mark.multiprocess
def test_only_xla_false_alarm_is_dropped_from_stderr():
    done = subprocess.run([sys.executable, "-c", _CHILD], capture_output=True)
    assert done.returncode == 0
    assert done.stdout == b"stdout untouched\n"
    assert done.stderr == (
        b"progress 10%\rW cpu_aot_loader.cc: another message\nan error line\n"
        b"last words without a newline"
    )


_CLOSED = """
import os, sys
from jaxquad.cli._stderr import filter_xla_false_alarm
filter_xla_false_alarm()
for _ in range(2000):  # far more than a pipe holds
    os.write(2, b"x" * 100 + b"\\n")
print("done")
"""


@pytest.mark.multiprocess
def test_a_closed_stderr_does_not_block_the_command():
    """Its reader gone (`jaxquad ... 2>&1 | head`), stderr is drained and dropped: writing to
    it never blocks the command."""
    import os

    read, write = os.pipe()
    os.close(read)  # the reader is gone before the command writes
    done = subprocess.run(
        [sys.executable, "-c", _CLOSED], stdout=subprocess.PIPE, stderr=write, timeout=60
    )
    os.close(write)
    assert done.returncode == 0 and done.stdout == b"done\n"
