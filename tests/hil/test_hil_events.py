"""HIL events in plain sight, a robot that reboots or whose clock jumps, what an emulator
with no host counts, and what a HIL recording and figure name. Real emulators behind real
pseudo-terminals, real session files and .rrd files read back with Rerun's reader."""

from __future__ import annotations

import csv
import fcntl
import json
import os
import re
import subprocess
import sys
import termios
import time

import numpy as np
import pytest
from helpers import EVENT_LINE, TWIN, WALL_KEYS, emulator, emulator_report, error_lines, last_json, read_rrd

from hil import protocol
from hil.session import EVENT, read_session
from twin.cli import main


def _csv(path) -> dict[str, np.ndarray]:
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    return {k: np.array([float(r[k]) for r in rows]) for k in rows[0]}


@pytest.mark.realtime
def test_each_event_is_a_line_as_it_happens_at_most_one_a_second_per_kind(tmp_path):
    # a watchdog of 15 ms against commands every 10 ms, with up to 50 ms of jitter on the
    # telemetry the commands answer: the robot trips and is re-armed many times a second,
    # and telemetry arrives late as often
    out = tmp_path / "o"
    with emulator("circle", "--speed", "1", "--watchdog-ms", "15", "--jitter-ms", "50", "--seed", "2") as emu:
        r = subprocess.run([*TWIN, "hil", "circle", "--port", emu.port, "--duration", "4", "--out", str(out)],
                           capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    link = json.loads((out / "metrics.json").read_text())["link"]
    counts = link["event_counts"]
    assert counts.get("watchdog", 0) >= 5 and counts.get("late_telemetry", 0) >= 5, counts
    lines = [ln for ln in r.stderr.splitlines() if EVENT_LINE.match(ln)]
    assert not error_lines(r.stderr), r.stderr
    span_s = max(e["host_time_s"] for e in link["events"]) - min(e["host_time_s"] for e in link["events"])
    for kind, words in (("watchdog", "watchdog tripped on the robot; re-arming"),
                        ("late_telemetry", "telemetry late by")):
        mine = [ln for ln in lines if words in ln]
        # one line per kind per second at most, each saying how many it stands for
        assert 1 <= len(mine) <= span_s + 1, (kind, mine)
        held = [int(m.group(1)) for m in (re.search(r"and (\d+) more since", ln) for ln in mine) if m]
        assert held, mine  # at this rate every line after the first held some back
        assert len(mine) + sum(held) <= counts[kind]
        assert re.match(r"^twin hil: \d+\.\d\d s ", mine[0]), mine[0]
    # the totals, as before, in the summary
    assert re.search(rf"events: .*{counts['watchdog']} watchdog", r.stdout), r.stdout


def _events(link: dict, kind: str) -> list[dict]:
    return [e for e in link["events"] if e["kind"] == kind]


@pytest.mark.realtime
def test_a_robot_that_reboots_during_reconnect_goes_on_from_where_it_was(tmp_path, capsys):
    session, rrd, out = tmp_path / "s.twinsession", tmp_path / "h.rrd", tmp_path / "o"
    assert main(["hil", "circle", "--duration", "8", "--speed", "2", "--reboot-at", "3", "--reconnect", "5",
                 "--record", str(session), "--rrd", str(rrd), "--out", str(out), "--json"]) == 0
    captured = capsys.readouterr()
    m = json.loads(captured.out[captured.out.index("{"):])
    link = m["link"]
    (jump,) = _events(link, "clock_jump")
    # the robot's clock restarted near 0; the run's went on, past the gap
    assert jump["robot_time_s"] < jump["previous_robot_time_s"] and jump["run_time_s"] > 3.0
    assert "went back" in jump["text"] and "encoder counters restarted" in jump["text"]
    assert link["reconnects"] == 1 and m["duration_s"] == 8.0
    # the shadow restarts with the robot's firmware and goes on from its odometry (it drifted
    # 17.5 mm when it ran on through the reboot: docs/hil.md; a loaded CI run left 17 counts
    # of encoder divergence at 0.57 mm, so the position is what is held here)
    assert "the shadow" in jump["text"] and "goes on from there" in jump["text"]
    assert m["shadow"]["position_divergence_max_m"] < 0.001
    assert re.search(r"^twin hil: \d+\.\d\d s the robot's clock went back", captured.err, re.M), captured.err
    # the gains as the robot holds them, without the noise of f32 widened to double
    assert m["gains"]["kp"] == 0.0127 and m["gains"]["ki"] == 0.1573
    log = _csv(out / "timeseries.csv")
    # the reference time runs on (no traceback at the end); odometry does not leap when the
    # counters restart; the robot tracks again after the gap
    assert np.all(np.diff(log["t"]) > 0) and log["t"][-1] == pytest.approx(8.0)
    assert np.max(np.hypot(np.diff(log["x_odom"]), np.diff(log["y_odom"]))) < 0.01
    assert m["path_error_final_m"] < 0.1
    # in the session file and the Rerun log
    _, records, _ = read_session(session)
    assert [d["kind"] for k, _, d in records if k == EVENT].count("clock_jump") == 1
    texts = [v[0] for v in read_rrd(rrd)["/events/link"]["columns"]["TextLog:text"]]
    assert any(t.startswith("clock_jump: the robot's clock went back") for t in texts), texts
    # and replay does what the live host did
    assert main(["replay", str(session), "--json"]) == 0
    again = json.loads(last_json(capsys))
    assert {k: v for k, v in again.items() if k not in WALL_KEYS} == {k: v for k, v in m.items() if k not in WALL_KEYS}


@pytest.mark.realtime
def test_a_robot_that_reboots_without_reconnect_ends_the_run_with_one_line(tmp_path):
    r = subprocess.run([*TWIN, "hil", "circle", "--duration", "8", "--speed", "2", "--reboot-at", "2"],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 1, r.stderr
    lines = error_lines(r.stderr)
    assert len(lines) == 1 and "no telemetry for 250 ms" in lines[0] and "Traceback" not in r.stderr, r.stderr


@pytest.mark.realtime
@pytest.mark.parametrize("jump_s, words", [("100", "jumped by +100"), ("-1.5", "went back")])
def test_a_robot_clock_that_jumps_is_an_event_and_the_run_goes_on(tmp_path, capsys, jump_s, words):
    out = tmp_path / "o"
    assert main(["hil", "circle", "--duration", "6", "--speed", "2", "--clock-jump-at", "2", "--clock-jump-s", jump_s,
                 "--out", str(out), "--json"]) == 0
    captured = capsys.readouterr()
    m = json.loads(captured.out[captured.out.index("{"):])
    (jump,) = _events(m["link"], "clock_jump")
    assert words in jump["text"], jump
    assert f"the robot's clock {words}" in captured.err
    assert jump["run_time_s"] == pytest.approx(2.0, abs=0.05)
    # the whole run, not an end at the jump: a row every period to the end, no leap in t
    log = _csv(out / "timeseries.csv")
    assert len(log["t"]) == 601 and np.max(np.diff(log["t"])) < 0.0101 and np.min(np.diff(log["t"])) > 0.0099
    # a forward jump within one link is no restart: odometry keeps its counters
    assert "counters restarted" not in jump["text"] or jump_s.startswith("-")
    # and tracking as though the clock had not jumped: where the sim ends (a centimetre, as
    # the HIL-against-sim test allows)
    assert main(["sim", "circle", "--duration", "6", "--json"]) == 0
    sim = json.loads(last_json(capsys))
    assert abs(m["path_error_final_m"] - sim["path_error_final_m"]) < 0.01, (m["path_error_final_m"], sim)


def _frames_until_finished(core, times_s):
    """Feed the real host core TELEMETRY of an armed robot at these robot times; the
    index of the frame it ends on, or None."""
    for i, ts in enumerate(times_s):
        tel = protocol.Telemetry(robot_time_us=round(ts * 1e6), counts_left=0, counts_right=0, w_left=0.0,
                                 w_right=0.0, duty_left=0.0, duty_right=0.0, last_command_seq=0,
                                 status=protocol.STATUS_ARMED, crc_failures=0,
                          overruns=0, stale_commands=0)
        if core.on_frame(tel, host_time_s=i * 0.01, seq=i) is core.FINISHED:
            return i
    return None


def test_a_clock_that_keeps_jumping_cannot_time_the_reference():
    from hil.host import HostCore
    from twin.core.scenario import load_scenario

    info = protocol.Info(layout_hash=protocol.LAYOUT_HASH, fw_major=0, fw_minor=4, fw_patch=0, encoder_cpr=6400,
                  firmware_rate_hz=200, telemetry_rate_hz=100, watchdog_ms=200, kp=0.0127, ki=0.1573, kd=0.0,
                  wheel_limit_rad_s=9.9, supply_voltage_v=12.0)
    steady = [k * 0.01 for k in range(100)]
    once = HostCore(load_scenario("circle"), info, duration_s=10.0, shadow=False)
    assert _frames_until_finished(once, [*steady, *(50.0 + k * 0.01 for k in range(200))]) is None
    assert once.failure is None and len(once.clock_events) == 1
    twice = HostCore(load_scenario("circle"), info, duration_s=10.0, shadow=False)
    # a second jump 0.5 s of reference time after the first
    end = _frames_until_finished(twice, [*steady, *(50.0 + k * 0.01 for k in range(50)), 7.0, 7.01])
    assert end == 150 and "keeps jumping" in twice.failure


def _queued_bytes(path: str) -> int:
    fd = os.open(path, os.O_RDONLY | os.O_NOCTTY | os.O_NONBLOCK)
    try:
        return int.from_bytes(fcntl.ioctl(fd, termios.FIONREAD, b"\0\0\0\0"), sys.byteorder)
    finally:
        os.close(fd)


def test_telemetry_nobody_reads_is_unread_not_an_overrun():
    with emulator("line", "--speed", "10") as emu:
        # a host runs, stops its robot and goes away; the robot streams on into the pty
        assert subprocess.run([*TWIN, "hil", "line", "--port", emu.port, "--duration", "1"],
                              capture_output=True, timeout=60).returncode == 0
        deadline, last, still = time.monotonic() + 60, -1, 0
        while still < 5:  # until the buffer is full: nothing more fits
            assert time.monotonic() < deadline, "the pty never filled"
            n = _queued_bytes(emu.port)
            still = still + 1 if n == last and n > 0 else 0
            last = n
            time.sleep(0.1)
    rep = emulator_report(emu)
    assert rep["unread_while_no_host"] > 0 and rep["overruns"] == 0, rep
