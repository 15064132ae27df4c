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
