"""The `jaxquad` command as a whole: no command or an unknown one, and `presets`."""

from __future__ import annotations

from helpers import assert_one_line_refusal, run

import jaxquad

PRESET_NAMES = ("seed004", "luukkonen", "crazyflie", "hexacopter", "octocopter")


def test_no_command_and_unknown_command():
    rc, out, err = run([])
    assert_one_line_refusal(rc, out, err, ["COMMAND"])
    rc, out, err = run(["fly"])
    assert_one_line_refusal(rc, out, err, ["fly"])


def test_presets_lists_all_with_sources():
    rc, out, err = run(["presets"])
    assert (rc, err) == (0, "")
    lines = out.strip().splitlines()
    assert len(lines) == 1 + len(PRESET_NAMES)
    for name, line in zip(PRESET_NAMES, lines[1:], strict=True):
        assert line.split()[0] == name
        assert jaxquad.preset_source(name) in line
        assert int(line.split()[1]) == jaxquad.preset(name).num_rotors
