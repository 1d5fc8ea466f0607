"""Every row of docs/errors.md's table of bad input, run as written: exit 2, one line, no
traceback, the documented words, and no output left behind."""

from __future__ import annotations

import dataclasses
import re
import shlex
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from hil import protocol
from twin.cli import main

ROOT = Path(__file__).resolve().parents[2]
SCEN = 'name = "x"\nduration_s = 5.0\nmodel = "{}"\n[trajectory]\nkind = "circle"\n'
FILES = {
    "syntax.toml": "duration_s =\n",
    "types.toml": 'name = "x"\nduration_s = "long"\n[trajectory]\nkind = "circle"\n',
    "missing.toml": 'name = "x"\nduration_s = 5.0\n',
    "unknown.toml": 'name = "x"\ndurration_s = 5.0\n[trajectory]\nkind = "circle"\n',
    "broken.xml": "<mujoco><worldbody><body></mujoco>\n",
    "model.toml": SCEN.format("broken.xml"),
    "nomodel.toml": SCEN.format("nothere.xml"),
    "foreign.twinsession": "TWIN-SESSION 9\n",
    "junk.twinsession": "\x01\x02 not a session\n",
    "stall.toml": ('[wheel]\nradius_m = 0.035\ntrack_m = 0.14\n[motor]\nvoltage_v = 6.0\nfree_speed_rpm = 300\n'
                   'free_current_a = 0.2\nstall_torque_nm = 0.2\nstall_current_a = 0.1\ngear_ratio = 50\n'
                   '[encoder]\ncounts_per_wheel_rev = 1200\n[driver]\nsupply_v = 6.0\n[chassis]\nmass_kg = 0.5\n'
                   'size_m = [0.1, 0.1, 0.04]\ncom_m = [-0.01, 0.0, 0.03]\n[caster]\nposition_m = [-0.05, 0.0]\n'
                   'radius_m = 0.005\n'),
}


def _rows():
    text = (ROOT / "docs" / "errors.md").read_text()
    section = text.split("## Bad input: exit 2", 1)[1].split("\n## ", 1)[0]
    rows = []
    for line in section.splitlines():
        m = re.match(r"\| `twin ([^`]+)` \| [^|]+ \| `(.+)` \|$", line)
        if m:
            rows.append((m.group(1), m.group(2)))
    return rows


ROWS = _rows()


def test_the_table_covers_every_command():
    commands = {shlex.split(c)[0] for c, _ in ROWS}
    assert {"sim", "hil", "emulate", "replay", "bench", "tune", "sweep", "robot"} <= commands
    assert len(ROWS) >= 35


@pytest.mark.parametrize("command, words", ROWS, ids=[c for c, _ in ROWS])
def test_bad_input_is_one_line_and_exit_2(tmp_path, monkeypatch, capsys, command, words):
    for name, content in FILES.items():
        (tmp_path / name).write_text(content)
    monkeypatch.chdir(tmp_path)
    before = set(tmp_path.rglob("*"))
    assert main(shlex.split(command)) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    assert err[0].startswith("twin: ") and words in err[0], err[0]
    assert set(tmp_path.rglob("*")) == before, "a failed command left files behind"


def test_no_traceback_in_a_real_process(tmp_path):
    r = subprocess.run([sys.executable, "-m", "twin.cli", "sim", "circle", "--set", "controller.K1=abc"],
                       capture_output=True, text=True, timeout=60, cwd=tmp_path)
    assert r.returncode == 2 and "Traceback" not in r.stderr and len(r.stderr.strip().splitlines()) == 1


def _fake_robot(info: protocol.Info, *, version: int = protocol.PROTOCOL_VERSION, quiet_s: float = 0.0):
    """A pty whose far end answers every HELLO with `info`: a robot built differently.
    `quiet_s`: it answers none until that long after the first byte (a robot booting)."""
    import os
    import tty

    master, slave = os.openpty()
    tty.setraw(slave)
    path = os.ttyname(slave)
    stop = threading.Event()

    def serve():
        dec = protocol.Decoder()
        first = None
        while not stop.is_set():
            try:
                import select

                r, _, _ = select.select([master], [], [], 0.05)
                if not r:
                    continue
                data = os.read(master, 4096)
            except OSError:
                return
            first = time.monotonic() if first is None else first
            for f in dec.feed(data):
                if isinstance(f.message, protocol.Hello) and time.monotonic() - first >= quiet_s:
                    # the INFO that answers this HELLO echoes its nonce, as a robot's does
                    answer = dataclasses.replace(info, hello_nonce=f.message.nonce)
                    os.write(master, protocol.encode(answer, 0, version=version))

    th = threading.Thread(target=serve, daemon=True)
    th.start()

    def close():
        stop.set()
        th.join(timeout=1)
        os.close(master)
        os.close(slave)

    return path, close


INFO = protocol.Info(layout_hash=protocol.LAYOUT_HASH, fw_major=9, fw_minor=0, fw_patch=0, encoder_cpr=6400,
              firmware_rate_hz=200, telemetry_rate_hz=100, watchdog_ms=200, kp=0.0127, ki=0.1573, kd=0.0,
              wheel_limit_rad_s=9.9, supply_voltage_v=12.0)


@pytest.mark.parametrize("info, version, words", [
    (INFO, 2, "the robot speaks protocol version 2; this host speaks version 1"),
    (dataclasses.replace(INFO, layout_hash=0x12345678), protocol.PROTOCOL_VERSION,
     f"another protocol layout: layout hash 0x12345678 ({protocol.Info.LAYOUT.size}-byte INFO, firmware 9.0.0) "
     "against this host's"),
], ids=["version", "layout"])
def test_a_robot_built_from_another_protocol_is_named(capsys, info, version, words):
    path, close = _fake_robot(info, version=version)
    try:
        assert main(["hil", "circle", "--port", path, "--duration", "1"]) == 2
    finally:
        close()
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and words in err[0], err


@pytest.mark.realtime
def test_a_robot_that_answers_just_after_the_handshake_window_is_taken(capsys):
    # its INFO comes to the first probe at the baud asked for: the run goes on (here to the
    # telemetry this scripted robot never sends), not to "give --baud" the same baud
    path, close = _fake_robot(INFO, quiet_s=2.1)
    try:
        assert main(["hil", "circle", "--port", path, "--duration", "1"]) == 1
    finally:
        close()
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no telemetry for 250 ms" in err[0], err
