"""Every user file jaxquad reads, mangled at random (bytes, BOMs, CRLF, truncation, non-finite
and huge numbers, wrong types, duplicated lines): a correct result or a `UserError` whose one
line names the file, never another exception."""

from __future__ import annotations

import json
import re

import pytest
from helpers import SMALL
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import jaxquad as jq
from jaxquad import sweep
from jaxquad.io import read_controls, read_init

CONTROLS = "t,w1,w2,w3,w4\n0.0,600,600,600,600\n0.5,610,590,610,590\n1.0,620,620,620,620\n"
INIT = json.dumps(
    {
        "pos": [0, 0, 1],
        "vel": [0.1, 0, 0],
        "quat": [0, 0, 0, 1],
        "omega": [0, 0, 0.2],
        "rotor_speed": [600, 600, 600, 600],
    }  # fmt: skip
)
LOG = "t,x,y,z,qx,qy,qz,qw,w1,w2,w3,w4\n" + "".join(
    f"{0.01 * i:.2f},0,0,{0.001 * i:.4f},0,0,0,1,600,600,600,600\n" for i in range(8)
)
STUDY = SMALL.format(n=16)

TOKENS = ["nan", "inf", "-inf", "1e400", "-1", "0", "", "abc", "[1, 2]", '"x"', "true", "1e-320"]


@st.composite
def mangled(draw, text: str) -> bytes:
    """`text` with a few random edits, or random bytes."""
    if draw(st.integers(0, 9)) == 0:
        return draw(st.binary(max_size=200))
    for _ in range(draw(st.integers(1, 3))):
        edit = draw(st.integers(0, 5))
        numbers = list(re.finditer(r"-?\d+(\.\d+)?(e-?\d+)?", text))
        if edit == 0 and numbers:  # a number replaced by a strange token
            m = draw(st.sampled_from(numbers))
            text = text[: m.start()] + draw(st.sampled_from(TOKENS)) + text[m.end() :]
        elif edit == 1:  # truncated
            text = text[: draw(st.integers(0, len(text)))]
        elif edit == 2:  # a line duplicated
            lines = text.split("\n")
            i = draw(st.integers(0, len(lines) - 1))
            text = "\n".join(lines[: i + 1] + [lines[i]] + lines[i + 1 :])
        elif edit == 3:
            text = text.replace("\n", "\r\n")
        elif edit == 4:
            text = "\ufeff" + text
        else:  # random characters inserted
            i = draw(st.integers(0, len(text)))
            text = text[:i] + draw(st.text(max_size=4)) + text[i:]
    return (
        text.encode("utf-8", "surrogatepass")
        if draw(st.booleans())
        else text.encode("latin-1", "replace")
    )


READERS = {
    "controls.csv": (CONTROLS, lambda path: read_controls(path, 4)),
    "init.json": (INIT, lambda path: read_init(path, 4)),
    "log.csv": (LOG, lambda path: jq.read_log(path, 4)),
    "study.toml": (STUDY, sweep.load_study),
}


@pytest.mark.parametrize("name", list(READERS))
def test_valid_files_read(tmp_path, name):
    text, read = READERS[name]
    path = tmp_path / name
    path.write_text(text)
    read(path)


@pytest.mark.parametrize("name", list(READERS))
@settings(
    max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(data=st.data())
def test_mangled_files_read_or_are_refused_in_one_line(tmp_path, name, data):
    text, read = READERS[name]
    path = tmp_path / name
    path.write_bytes(data.draw(mangled(text)))
    try:
        read(path)
    except jq.UserError as exc:
        message = str(exc)
        assert "\n" not in message.strip() and name in message, message


def test_a_study_with_an_absurd_step_count_is_refused(tmp_path):
    """Found by the fuzzing above: dt = 1e-320 s made duration / dt overflow."""
    path = tmp_path / "study.toml"
    path.write_text(STUDY.replace("dt = 0.002", "dt = 1e-320"))
    with pytest.raises(jq.UserError, match=r"study\.toml: key 'dt'.*steps"):
        sweep.load_study(path)
