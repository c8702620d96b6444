"""tests/forked_hilctl.py, the vcan suite's way of starting hilctl, checked here where it is cheap: a forked
command has the program's exit status, output and signals (the suite itself runs only where vcan0 is up)."""

from __future__ import annotations

import signal

from cli_calls import ENV
from forked_hilctl import Forked, warm_up

import hilctl


def test_a_forked_command_prints_and_exits_as_the_program_would(tmp_path):
    warm_up(("canbus",))
    version = Forked(["--version"], ENV)
    out, err = version.communicate(timeout=60)
    assert (version.returncode, out.strip(), err) == (0, f"hilctl {hilctl.__version__}", "")
    bad = Forked(["run", "--profile", "nope"], ENV)
    out, err = bad.communicate(timeout=60)
    assert bad.returncode == 2 and out == "" and err.startswith("hilctl: error: unknown profile 'nope'")


def test_a_forked_emulator_stops_on_ctrl_c_and_dies_on_sigkill(tmp_path):
    warm_up(("canbus",))
    emulator = Forked(["emulate", "-p", "canbus", "--port", "0"], ENV)
    assert "emulating the mit arm of profile canbus" in emulator.stdout.readline()
    emulator.send_signal(signal.SIGINT)
    out, err = emulator.communicate(timeout=60)
    assert emulator.returncode == 0 and "stopped; handled 0 frames, 0 errors" in out and "Traceback" not in err
    killed = Forked(["emulate", "-p", "canbus", "--port", "0"], ENV)
    assert "emulating" in killed.stdout.readline()
    killed.kill()
    assert killed.wait(timeout=60) == -signal.SIGKILL
