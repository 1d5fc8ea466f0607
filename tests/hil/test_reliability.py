"""Reliability: a soak over a faulty link, the link faults, interrupts, and numerical faults.

Real processes and pseudo-terminals throughout; detection times are read from the
session file's own timestamps (the last frame received against the error event).
"""

from __future__ import annotations

import json
import signal
import subprocess
import time
from pathlib import Path

import pytest
from helpers import TWIN, error_lines, finish_emulator, needs_firmware, start_emulator, wait_for_control, wait_until

from hil import protocol
from hil.session import END, EVENT, RX, outcome, read_session
from twin.cli import main


def _json(out: str) -> dict:
    return json.loads(out[out.index("{"):])


@pytest.mark.slow
def test_soak_over_a_faulty_link_counts_every_fault_on_both_sides(capsys, record_property):
    # --speed 5: a firmware tick is 1 ms of wall time; at 10 (0.5 ms) the host's answer to
    # a frame delayed by the 5 ms jitter lands ticks late often enough that one CI-style
    # run of the clean baseline and the faulty one could differ at their last instant
    base = ["hil", "hypotrochoid", "--duration", "60", "--speed", "5", "--json"]
    assert main(base) == 0
    clean = _json(capsys.readouterr().out)
    assert main([*base, "--drop", "0.01", "--corrupt", "0.01", "--jitter-ms", "5", "--seed", "3"]) == 0
    faulty = _json(capsys.readouterr().out)
    link, emu = faulty["link"], faulty["link"]["emulator"]
    # the run completes, and tracks within twice the clean link's error
    assert faulty["duration_s"] == 60.0
    for key in ("lateral_error_mean_last_20s_m", "path_error_mean_last_20s_m", "rho_final_m"):
        assert faulty[key] <= 2 * clean[key], (key, faulty[key], clean[key])
    # robot to host: every frame the emulator dropped or garbled (up to the last one the
    # host saw) is a sequence gap at the host, and every garbled one a rejected frame
    last = link["rx_seq_last"]
    lost = sorted(s for s in emu["dropped_out_seqs"] + emu["corrupted_out_seqs"] if s <= last)
    garbled = [s for s in emu["corrupted_out_seqs"] if s <= last]
    assert len(lost) > 60 and len(garbled) > 30
    assert link["seq_gaps"] == len(lost)
    assert link["resyncs"] == len(garbled)
    # host to robot: the same (up to the last frame the robot saw), counted by the
    # emulator's own decoder
    faulted_in = [s for s in emu["dropped_in_seqs"] + emu["corrupted_in_seqs"] if s <= emu["rx_seq_last"]]
    assert emu["rx_seq_gaps"] == len(faulted_in) > 30
    assert emu["rx_crc_failures"] == emu["corrupted_in"]
    for name, value in (("robot_to_host_lost", len(lost)), ("robot_to_host_garbled", len(garbled)),
                        ("host_seq_gaps", link["seq_gaps"]), ("host_rejected", link["resyncs"]),
                        ("host_to_robot_dropped", emu["dropped_in"]), ("host_to_robot_garbled", emu["corrupted_in"]),
                        ("robot_seq_gaps", emu["rx_seq_gaps"]), ("robot_rejected", emu["rx_crc_failures"]),
                        ("lateral_error_mean_last_20s_m", {"faulty": faulty["lateral_error_mean_last_20s_m"],
                                                           "clean": clean["lateral_error_mean_last_20s_m"]})):
        record_property(name, value)


def _detection_s(session: Path) -> tuple[float, str]:
    _, records, _ = read_session(session)
    last_rx = max(t for k, t, _ in records if k == RX)
    err = [(t, d) for k, t, d in records if k == EVENT and d["kind"] == "error"]
    assert err, "no error event in the session"
    return err[-1][0] - last_rx, err[-1][1]["text"]


FAULTS = [
    ("killed", [], "the port went away"),
    ("port closed", ["--close-at", "3"], "the port went away"),
    ("robot silent", ["--silent-at", "3"], "no telemetry for 250 ms"),
    ("garbage", ["--garbage-at", "3"], "only garbage"),
]


@pytest.mark.realtime
@pytest.mark.parametrize("name, emu_args, words", FAULTS, ids=[f[0] for f in FAULTS])
def test_link_faults_end_the_run_within_a_second_with_one_line(tmp_path, name, emu_args, words, record_property):
    session = tmp_path / "s.twinsession"
    emu, port = start_emulator("circle", "--speed", "2", *emu_args)
    host = subprocess.Popen([*TWIN, "hil", "circle", "--duration", "30", "--port", port, "--record", str(session)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        if name == "killed":
            wait_for_control(session)
            emu.kill()
        _, err = host.communicate(timeout=30)
    finally:
        if host.poll() is None:
            host.kill()
        finish_emulator(emu)
    assert host.returncode == 1, err
    lines = error_lines(err)  # a late frame before the fault may have its own line
    assert len(lines) == 1 and "Traceback" not in err and words in lines[0], err
    took, text = _detection_s(session)
    assert took <= 1.0, (name, took)
    record_property("detected_after_last_frame_s", took)
    record_property("line", text)
    # the session replays everything up to the fault
    r = subprocess.run([*TWIN, "replay", str(session), "--json"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    m = _json(r.stdout)
    # whole: its end record says the link was lost, and why, in the host's own line
    assert m["replay"]["truncated"] is False and m["replay"]["outcome"] == "link_lost"
    assert words in m["replay"]["outcome_text"], m["replay"]
    _, records, _ = read_session(session)
    tel = [protocol.parse_body(d) for k, _, d in records if k == RX]
    assert any(f is not None and isinstance(f.message, protocol.Telemetry) for f in tel)


@pytest.mark.realtime
@pytest.mark.parametrize("firmware", ["dspic", "c"])
def test_a_silent_host_trips_the_robots_watchdog_within_its_period(tmp_path, firmware):
    needs_firmware(firmware)
    session = tmp_path / "s.twinsession"
    emu, port = start_emulator("circle", "--speed", "1", "--firmware", firmware)
    host = subprocess.Popen([*TWIN, "hil", "circle", "--duration", "30", "--port", port, "--record", str(session)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        wait_for_control(session)
        host.send_signal(signal.SIGSTOP)  # the host hangs: no more commands
        time.sleep(0.6)  # the hang itself, past the 200 ms watchdog: a duration under test
        host.kill()
        host.wait(timeout=10)
    finally:
        if host.poll() is None:
            host.kill()
        _, err = finish_emulator(emu)
    lines = [ln for ln in err.splitlines() if "watchdog" in ln]
    assert lines, err
    # "emulator: t=3.215 s watchdog: motors stopped, last valid command at 3.010 s"
    t_stop = float(lines[0].split("t=")[1].split()[0])
    t_last = float(lines[0].rsplit("at ", 1)[1].split()[0])
    # the line prints whole milliseconds; subtracting the parsed decimals leaves float
    # noise (1.66 - 1.46 = 0.19999999999999996), so compare in those milliseconds
    assert 200 <= round((t_stop - t_last) * 1e3) <= 205, lines[0]


@pytest.mark.realtime
@pytest.mark.parametrize("sig, code", [(signal.SIGINT, 130), (signal.SIGTERM, 143)])
def test_interrupting_a_hil_run_commands_the_robot_to_zero_first(tmp_path, sig, code):
    session = tmp_path / "s.twinsession"
    emu, port = start_emulator("circle", "--speed", "1")
    host = subprocess.Popen([*TWIN, "hil", "circle", "--duration", "30", "--port", port, "--record", str(session),
                             "--out", str(tmp_path / "o")], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        wait_for_control(session)
        host.send_signal(sig)
        _, err = host.communicate(timeout=15)
        time.sleep(0.5)  # longer than the watchdog: had the host not stopped it, it would trip
    finally:
        if host.poll() is None:
            host.kill()
        _, emu_err = finish_emulator(emu)
    assert host.returncode == code, err
    assert len(error_lines(err)) == 1
    assert "disarmed by the host" in emu_err and "watchdog" not in emu_err, emu_err
    # the last frame the host sent is the stop: COMMAND(0, 0) without ENABLE
    _, records, _ = read_session(session)
    last_tx = [protocol.parse_body(d) for k, _, d in records if k == 3][-1]
    assert isinstance(last_tx.message, protocol.Command) and last_tx.message.flags == 0
    # and then its end record, after that stop: interrupted
    assert outcome(records)["outcome"] == "interrupted" and records[-1][0] == END
    assert not (tmp_path / "o" / "metrics.json").exists()


def test_sigterm_mid_sim_leaves_no_complete_looking_files(tmp_path):
    rrd, out = tmp_path / "h.rrd", tmp_path / "o"
    # 600 s simulated: about 6 s of wall time, so the signal lands inside the run
    p = subprocess.Popen([*TWIN, "sim", "hypotrochoid", "--duration", "600", "--rrd", str(rrd), "--out", str(out)],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    # inside the run: its recording has begun
    wait_until(lambda: (tmp_path / "h.partial.rrd").exists(), "the run to start", timeout_s=60)
    p.send_signal(signal.SIGTERM)
    _, err = p.communicate(timeout=30)
    assert p.returncode == 143, err
    assert "terminated" in err and len(err.strip().splitlines()) == 1
    assert not rrd.exists() and not (out / "metrics.json").exists() and not (out / "timeseries.csv").exists()
    assert (tmp_path / "h.partial.rrd").exists()


@pytest.mark.parametrize("scenario, override, diverges", [
    ("circle", "timing.physics_timestep_s=0.005", False),  # implicitfast holds at 5 ms
    ("circle", "controller.K1=1e9", False),  # saturation bounds the law
    ("circle", "firmware.kp=1e6", False),  # the duty saturates at +-1
    ("shove", "disturbances.0.force_n=[1e12, 0.0]", True),
])
def test_numerical_faults_are_reported_with_their_time_or_stay_bounded(tmp_path, capsys, scenario, override,
                                                                      diverges):
    out = tmp_path / "o"
    rc = main(["sim", scenario, "--duration", "10", "--set", override, "--out", str(out), "--json"])
    assert (rc == 2) == diverges
    captured = capsys.readouterr()
    if rc == 0:
        # saturation keeps an absurd gain bounded: finite numbers, no NaN written
        m = json.loads(captured.out)
        assert all(v is None or abs(v) < 1e6 for v in (m["V_max"], m["max_abs_v1_m_s"], m["max_abs_omega1_rad_s"]))
        assert "nan" not in (out / "timeseries.csv").read_text().lower()
    else:
        assert rc == 2
        line = captured.err.strip().splitlines()
        assert len(line) == 1 and "diverged at t = 3.005 s" in line[0], line
        assert not (out / "metrics.json").exists()
