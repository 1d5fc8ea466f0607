"""Hardware in the loop against the emulator, over real pseudo-terminals (and socat)."""

from __future__ import annotations

import csv
import json
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from helpers import (
    TWIN,
    WALL_KEYS,
    await_frame,
    emulator,
    emulator_report,
    error_lines,
    last_json,
    needs_firmware,
    needs_socat,
    telemetry_after,
    telemetry_until,
    wait_link_drained,
    wait_until,
)

from hil import protocol
from hil.link import Link
from hil.session import read_session
from twin.cli import main


def test_handshake_and_set_gains_really_change_the_pids():
    with emulator("line", "--speed", "2") as emu, Link.open(emu.port) as link:
        link.send(protocol.Hello(layout_hash=protocol.LAYOUT_HASH))
        info = await_frame(link, protocol.Info).message
        assert info.layout_hash == protocol.LAYOUT_HASH and info.encoder_cpr == 6400
        assert info.firmware_rate_hz == 200 and info.watchdog_ms == 200
        assert info.kp == pytest.approx(0.0127) and info.ki == pytest.approx(0.1573)

        def first_duty() -> float:
            link.mark(lambda: None)  # forget queued frames: only what follows the step counts
            seq = link.send(protocol.Command(5.0, 5.0, protocol.ENABLE | protocol.ARM))
            # from the frame that reports the step applied (however late it arrived), a few
            # PID ticks into it
            while (m := await_frame(link, protocol.Telemetry).message).last_command_seq != seq:
                pass
            m = telemetry_after(link, m.robot_time_us * 1e-6 + 0.02)
            link.send(protocol.Command(0.0, 0.0, 0))
            return m.duty_left

        duty_paper = first_duty()
        seq = link.send(protocol.SetGains(kp=0.2, ki=0.1573, kd=0.0))
        ack = await_frame(link, protocol.GainsAck).message
        assert ack.acked_seq == seq and ack.result == protocol.GAINS_OK and ack.kp == pytest.approx(0.2)
        link.send(protocol.Hello(layout_hash=protocol.LAYOUT_HASH))
        assert await_frame(link, protocol.Info).message.kp == pytest.approx(0.2)  # the gains in force
        # the step again from rest: both wheels' counters still for two frames running
        still = 0
        while still < 2:
            m = await_frame(link, protocol.Telemetry).message
            still = still + 1 if m.w_left == 0.0 and m.w_right == 0.0 else 0
        duty_new = first_duty()
        # same step, a proportional gain 16x higher: the duty a few ticks in is far larger
        assert duty_new > 4 * duty_paper > 0
        bad = link.send(protocol.SetGains(kp=float("nan"), ki=0.0, kd=0.0))
        ack = await_frame(link, protocol.GainsAck).message
        assert ack.acked_seq == bad and ack.result == protocol.GAINS_REJECTED and ack.kp == pytest.approx(0.2)


def test_watchdog_stops_the_wheels_and_stays_latched():
    with emulator("line", "--speed", "2") as emu, Link.open(emu.port) as link:
        link.send(protocol.Hello(layout_hash=protocol.LAYOUT_HASH))
        await_frame(link, protocol.Info)
        t0 = await_frame(link, protocol.Telemetry).message.robot_time_us * 1e-6
        last = None
        while True:  # drive for 1 s of robot time, one command per telemetry frame
            m = await_frame(link, protocol.Telemetry).message
            link.send(protocol.Command(4.0, 4.0, protocol.ENABLE | protocol.ARM))
            last = m.robot_time_us * 1e-6
            if last > t0 + 1.0:
                break
        assert m.status & protocol.STATUS_ARMED
        # the host goes silent
        stopped_at = None
        while stopped_at is None:
            m = await_frame(link, protocol.Telemetry).message
            if not m.status & protocol.STATUS_ARMED:
                stopped_at = m.robot_time_us * 1e-6
                assert m.status & protocol.STATUS_WATCHDOG and m.duty_left == 0.0 and m.duty_right == 0.0
        assert stopped_at - last <= 0.25, stopped_at - last
        # setpoints without ARM do not re-arm it: the latch
        for _ in range(20):
            m = await_frame(link, protocol.Telemetry).message
            link.send(protocol.Command(4.0, 4.0, protocol.ENABLE))
        assert not m.status & protocol.STATUS_ARMED and m.status & protocol.STATUS_WATCHDOG and m.duty_left == 0.0
        link.send(protocol.Command(4.0, 4.0, protocol.ENABLE | protocol.ARM))
        m = await_frame(link, protocol.Telemetry).message
        m = await_frame(link, protocol.Telemetry).message
        assert m.status & protocol.STATUS_ARMED and not m.status & protocol.STATUS_WATCHDOG


def test_stale_commands_are_counted_not_applied():
    with emulator("line", "--speed", "2") as emu, Link.open(emu.port) as link:
        link.send(protocol.Hello(layout_hash=protocol.LAYOUT_HASH))
        await_frame(link, protocol.Info)
        link.send(protocol.Command(1.0, 1.0, protocol.ENABLE | protocol.ARM))
        link.tx_seq.next_out = 0  # replay an old sequence number
        link.send(protocol.Command(9.0, 9.0, protocol.ENABLE))
        # wait for the frame that reports the stale one (older frames may be queued)
        seen = []
        wait_until(lambda: seen.append(await_frame(link, protocol.Telemetry).message) or seen[-1].stale_commands >= 1,
                   "a TELEMETRY counting the stale COMMAND", timeout_s=5, every_s=0)
        assert seen[-1].last_command_seq == 1


def _final_xy(csv_path: Path) -> tuple[float, float]:
    with open(csv_path, newline="") as f:
        rows = list(csv.DictReader(f))
    return float(rows[-1]["x"]), float(rows[-1]["y"])


@pytest.mark.realtime
def test_hil_hypotrochoid_ends_within_a_centimetre_of_sim(tmp_path, capsys):
    assert main(["sim", "hypotrochoid", "--duration", "20", "--out", str(tmp_path / "sim")]) == 0
    # --speed 2: a firmware tick is 2.5 ms of wall time, room for a COMMAND to land on the
    # tick after its TELEMETRY even on a busy machine (at 5 it is 1 ms, and one late
    # COMMAND moved the end by 12 mm in a clean CI run)
    assert main(["hil", "hypotrochoid", "--duration", "20", "--speed", "2", "--out", str(tmp_path / "hil"),
                 "--record", str(tmp_path / "s.twinsession"), "--json"]) == 0
    metrics = json.loads(last_json(capsys))
    xs, ys = _final_xy(tmp_path / "sim" / "timeseries.csv")
    xh, yh = _final_xy(tmp_path / "hil" / "timeseries.csv")
    assert np.hypot(xs - xh, ys - yh) < 0.01, (xs, ys, xh, yh)
    link = metrics["link"]
    assert link["seq_gaps"] == 0 and link["crc_failures"] == 0 and link["control_rate_hz"] == 100
    assert metrics["shadow"]["position_divergence_max_m"] < 0.01
    # the shadow's encoder angles against the robot's, in counts: 1 at most in every run of
    # docs/hil.md's table, quiet or under a CPU hog, since each COMMAND is applied at the
    # tick the robot reports (before command_ticks, one CI run reached 14)
    assert metrics["shadow"]["encoder_divergence_max_counts"] <= 2
    # the replay gives the live run's numbers
    assert main(["replay", str(tmp_path / "s.twinsession"), "--json", "--out", str(tmp_path / "replay")]) == 0
    replayed = json.loads(last_json(capsys))
    assert {k: v for k, v in replayed.items() if k not in WALL_KEYS} == \
        {k: v for k, v in metrics.items() if k not in WALL_KEYS}
    live = np.genfromtxt(tmp_path / "hil" / "timeseries.csv", delimiter=",", names=True)
    again = np.genfromtxt(tmp_path / "replay" / "timeseries.csv", delimiter=",", names=True)
    for col in ("t", "x", "y", "X2", "wL_cmd", "wR_meas", "x_shadow", "wall_time_s"):
        assert np.array_equal(live[col], again[col], equal_nan=True), col


@pytest.mark.realtime
def test_the_shadow_keeps_its_quiet_figure_under_a_cpu_hog(record_property):
    """Two busy processes on the machine's 2 cores beside the host and the emulator at
    --speed 5 (a firmware tick is 1 ms of wall time): COMMANDs come late, and the shadow
    applies each at the tick the robot did. docs/hil.md: 0.144 to 0.152 mm under the hog,
    0.142 to 0.150 mm without, against 1.6 to 8.0 mm before command_ticks."""
    hogs = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(2)]
    try:
        with emulator("hypotrochoid", "--speed", "5") as emu:
            r = subprocess.run([*TWIN, "hil", "hypotrochoid", "--port", emu.port, "--duration", "20", "--json"],
                               capture_output=True, text=True, timeout=120)
    finally:
        for h in hogs:
            h.kill()
            h.wait()
    assert r.returncode == 0, r.stderr
    shadow = json.loads(r.stdout[r.stdout.index("{"):])["shadow"]
    record_property("shadow", shadow)
    assert shadow["position_divergence_max_m"] < 0.001 and shadow["encoder_divergence_max_counts"] <= 2, shadow


@pytest.mark.realtime
@pytest.mark.parametrize("firmware", ["dspic", "c"])
def test_injected_faults_are_counted_on_both_sides(firmware):
    """The faults act on the robot's frames on their way out and the host's on their way
    in, whichever firmware speaks them (the C one: software in the loop)."""
    needs_firmware(firmware)
    with emulator("line", "--speed", "4", "--drop", "0.05", "--corrupt", "0.05", "--seed", "7",
                  firmware=firmware) as emu:
        link = Link.open(emu.port)
        link.send(protocol.Hello(layout_hash=protocol.LAYOUT_HASH))
        await_frame(link, protocol.Info)

        def answer(m) -> None:  # a COMMAND back for every TELEMETRY
            if isinstance(m, protocol.Telemetry):
                link.send(protocol.Command(1.0, 1.0, protocol.ENABLE | protocol.ARM))

        telemetry_until(link, 8.0, on_frame=answer)  # 800 frames
        emu.send_signal(signal.SIGTERM)
        emu.wait(timeout=10)
        wait_link_drained(link)
        st = link.stats()
        link.close()
    rep = emulator_report(emu)
    lost = rep["dropped"] + rep["corrupted"]
    assert rep["dropped"] > 10 and rep["corrupted"] > 10
    # every corrupted frame is rejected by some check (CRC, COBS, length), none passes
    rejected = st.decoder["crc_failures"] + st.decoder["cobs_errors"] + st.decoder["bad_length"]
    assert rep["corrupted"] <= rejected <= 2 * rep["corrupted"]
    # what the host saw lost by sequence number is what was dropped or corrupted
    # (a loss in the very last frames cannot show as a gap: nothing follows it)
    assert lost - 2 <= st.seq_gaps <= lost
    telemetry_received = st.frames_received - 1  # the INFO
    assert telemetry_received + lost == rep["telemetry_sent"]
    # the way in: every frame the line garbled is one the firmware dropped and counted
    assert rep["corrupted_in"] > 10 and rep["rx_crc_failures"] == rep["corrupted_in"]
    assert rep["rx_frames"] + rep["dropped_in"] + rep["corrupted_in"] == rep["frames_in"]


@pytest.mark.realtime
def test_a_run_over_a_noisy_link_goes_on(tmp_path, capsys):
    rc = main(["hil", "circle", "--duration", "6", "--speed", "5", "--drop", "0.02", "--corrupt", "0.02",
               "--json"])
    assert rc == 0
    m = json.loads(last_json(capsys))
    assert m["link"]["seq_gaps"] > 0 and m["link"]["crc_failures"] + m["link"]["resyncs"] > 0
    assert m["duration_s"] == 6.0


@pytest.mark.realtime
@pytest.mark.parametrize("fault, words", [("--silent-at", "no telemetry for 250 ms"),
                                          ("--close-at", "the port went away")])
def test_host_exits_with_one_line_when_the_robot_goes_away(tmp_path, fault, words):
    session = tmp_path / "s.twinsession"
    with emulator("circle", "--speed", "2", fault, "3") as emu:
        t0 = time.monotonic()
        r = subprocess.run([sys.executable, "-m", "twin.cli", "hil", "circle", "--duration", "30", "--port", emu.port,
                            "--record", str(session)], capture_output=True, text=True, timeout=60)
        elapsed = time.monotonic() - t0
    assert r.returncode == 1, r.stderr
    lines = error_lines(r.stderr)  # a late frame before the fault may have its own line
    assert len(lines) == 1 and "Traceback" not in r.stderr and words in lines[0], r.stderr
    assert elapsed < 3.0 / 2 + 5.0  # 1.5 s of wall time to the fault, then detection and exit
    meta, records, truncated = read_session(session)
    assert meta["duration_s"] == 30 and not truncated
    rx = [protocol.parse_body(d) for k, _, d in records if k == 2]
    tel = [f.message for f in rx if f is not None and isinstance(f.message, protocol.Telemetry)]
    assert tel and tel[-1].robot_time_us > 2.5e6  # the file holds the run up to the fault


def test_a_port_that_does_not_exist_or_is_busy_is_one_line_exit_2(tmp_path, capsys):
    assert main(["hil", "circle", "--port", str(tmp_path / "ttyUSB9")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "does not exist" in err[0]
    with emulator("circle") as emu:
        import serial

        held = serial.Serial(emu.port, exclusive=True)
        try:
            assert main(["hil", "circle", "--port", emu.port, "--duration", "1"]) == 2
        finally:
            held.close()
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and emu.port in err[0]


@pytest.mark.realtime
@needs_socat
def test_reconnect_after_the_link_is_cut_and_restored(tmp_path, capsys):
    robot, host = tmp_path / "robot", tmp_path / "host"

    def start_socat():
        p = subprocess.Popen(["socat", f"pty,raw,echo=0,link={robot}", f"pty,raw,echo=0,link={host}"],
                             stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        wait_until(lambda: robot.exists() and host.exists(), "socat's ptys", timeout_s=5, every_s=0.02)
        return p

    socat = start_socat()
    session = tmp_path / "s.twinsession"
    with emulator("circle", "--speed", "2", port=str(robot)):
        cmd = [sys.executable, "-m", "twin.cli", "hil", "circle", "--duration", "12", "--port", str(host),
               "--reconnect", "10", "--record", str(session), "--json"]
        hostp = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        try:
            from helpers import wait_for_control

            wait_for_control(session, seconds_of_control=2.0)
            socat.terminate()
            socat.wait(timeout=5)
            time.sleep(0.6)  # the cable is out
            socat = start_socat()
            out, err = hostp.communicate(timeout=60)
        finally:
            if hostp.poll() is None:
                hostp.kill()
            socat.terminate()
            socat.wait(timeout=5)
    assert hostp.returncode == 0, err
    m = json.loads(out[out.index("{"):])
    link = m["link"]
    assert link["reconnects"] >= 1
    # the gap in plain sight: counted and listed with both clocks; the round trip
    # measured again on the new link; the robot's own counters reported
    assert link["event_counts"]["gap_start"] == link["reconnects"] and link["rtt_ms_median"] is not None
    gap = next(e for e in link["events"] if e["kind"] == "gap_start")
    assert gap["host_time_s"] > 0 and gap["robot_time_s"] is not None and gap["robot_time_s"] > 0
    assert set(link["robot"]) == {"crc_failures", "overruns", "stale_commands"}
    _, records, _ = read_session(session)
    kinds = [d["kind"] for k, _, d in records if k == 4]
    assert "gap_start" in kinds and "gap_end" in kinds
    # tracking resumed after the gap and ran to the end on the same session file
    assert m["duration_s"] == 12.0 and m["path_error_final_m"] < 0.2
    t_last = max(f.message.robot_time_us for f in (protocol.parse_body(d) for k, _, d in records if k == 2)
                 if f is not None and isinstance(f.message, protocol.Telemetry))
    t_first = min(f.message.robot_time_us for f in (protocol.parse_body(d) for k, _, d in records if k == 2)
                  if f is not None and isinstance(f.message, protocol.Telemetry))
    assert (t_last - t_first) * 1e-6 >= 12.0


def test_hil_recording_mirrors_on_the_sim_paths_and_replays_the_same(tmp_path):
    from helpers import read_rrd

    live_rrd, again_rrd, session = tmp_path / "live.rrd", tmp_path / "again.rrd", tmp_path / "s.twinsession"
    assert main(["hil", "circle", "--duration", "4", "--speed", "5", "--rrd", str(live_rrd),
                 "--record", str(session), "--out", str(tmp_path / "o")]) == 0
    assert main(["replay", str(session), "--rrd", str(again_rrd)]) == 0
    live, again = read_rrd(live_rrd), read_rrd(again_rrd)
    for path in ("/plots/states/X2", "/plots/wheels/left/measured", "/plots/wheels/left/shadow",
                 "/plots/divergence/position", "/world/robot/bodies/chassis", "/world/shadow/trail",
                 "/world/shadow/robot/bodies/chassis"):
        assert live[path]["timelines"] == {"sim_time", "robot_time", "wall_time"}, path
        assert len(live[path]["t"]) == len(again[path]["t"]) > 100, path
    x2 = [np.array([v[0] for v in r["/plots/states/X2"]["columns"]["Scalars:scalars"]]) for r in (live, again)]
    assert np.array_equal(x2[0], x2[1])
    assert len(x2[0]) == 401  # 4 s at 100 Hz, both ends
    texts = [v[0] for v in live["/events/link"]["columns"]["TextLog:text"]]
    assert texts == [v[0] for v in again["/events/link"]["columns"]["TextLog:text"]]
    # the mirror's chassis follows the robot's odometry: it moves, and ends where the log does
    xyz = np.array(live["/world/robot/bodies/chassis"]["columns"]["Transform3D:translation"],
                   dtype=float).reshape(-1, 3)
    assert np.ptp(xyz[:, 0]) > 0.1
    # the shadow is drawn from its own MJCF: its chassis moves as the shadow's trail does,
    # a body of its own beside the mirror's (within a centimetre of it on this short run)
    sxyz = np.array(live["/world/shadow/robot/bodies/chassis"]["columns"]["Transform3D:translation"],
                    dtype=float).reshape(-1, 3)
    assert len(sxyz) == len(xyz) and np.ptp(sxyz[:, 0]) > 0.1
    assert np.max(np.hypot(*(sxyz[:, :2] - xyz[:, :2]).T)) < 0.01
    assert any(p.startswith("/world/shadow/robot/visual_geometries/") for p in live)
    # HIL knows the robot's odometry, named so; no true trail, no currents no one measured
    for missing in ("/world/trail/true", "/plots/pose/position/x", "/plots/pose/position/y",
                    "/plots/pose/heading/theta", "/plots/motors/current/left", "/plots/motors/current/right"):
        assert missing not in live and missing not in again, missing
    odo = np.genfromtxt(tmp_path / "o" / "timeseries.csv", delimiter=",", names=True)
    for leaf, col in (("position/x_odometry", "x_odom"), ("position/y_odometry", "y_odom"),
                      ("heading/theta_odometry", "theta_odom")):
        got = np.array([v[0] for v in live[f"/plots/pose/{leaf}"]["columns"]["Scalars:scalars"]])
        assert np.allclose(got, odo[col]), leaf
    assert len(live["/world/trail/odometry"]["t"]) > 100 and "/plots/motors/duty/left" in live


def test_passive_host_listens_and_sends_nothing(capsys):
    with emulator("circle", "--speed", "4") as emu:
        assert main(["hil", "circle", "--port", emu.port, "--passive", "--duration", "2", "--json"]) == 0
    m = json.loads(last_json(capsys))
    # HELLO and the PINGs only: no COMMAND, so the robot never armed and never moved
    assert m["link"]["frames_sent"] == 1 + 5
    assert m["max_wheel_speed_rad_s"] == 0.0


def test_replay_of_a_torn_or_foreign_file(tmp_path, capsys):
    session = tmp_path / "s.twinsession"
    assert main(["hil", "line", "--duration", "2", "--speed", "5", "--record", str(session)]) == 0
    capsys.readouterr()
    torn = tmp_path / "torn.twinsession"
    raw = session.read_bytes()
    torn.write_bytes(raw[: len(raw) - 7])  # an unplug mid-record
    assert main(["replay", str(torn), "--json"]) == 0
    m = json.loads(last_json(capsys))
    assert m["replay"]["truncated"] is True and m["duration_s"] == 2.0
    # cut at half way: the replay says how much run the file holds, and the speed over that
    half = tmp_path / "half.twinsession"
    # inside a record near the half: a cut on a record boundary is a whole shorter session
    # (the format has no end record), which one CI run in some dozens hit at len // 2
    from hil.session import MAGIC, RECORD
    pos = len(MAGIC)
    while pos < len(raw) // 2:
        pos += RECORD.size + RECORD.unpack_from(raw, pos)[2]
    half.write_bytes(raw[: pos + RECORD.size // 2])
    assert main(["replay", str(half), "--json", "--out", str(tmp_path / "h")]) == 0
    m = json.loads(last_json(capsys))
    held = np.genfromtxt(tmp_path / "h" / "timeseries.csv", delimiter=",", names=True)["t"][-1]
    # the CSV writes 9 significant digits (twin.outputs.files): 0.9500000000000001 s reads 0.95
    assert m["replay"]["truncated"] is True and 0.5 < float(f"{m['duration_s']:.9g}") == held < 1.7
    assert m["real_time_factor"] == pytest.approx(held / m["wall_time_s"])
    # cut on a record boundary (an unplug between two writes, kill -9): torn all the same,
    # since its end record never came, and the replay says how far it goes
    assert m["replay"]["outcome"] is None
    boundary = tmp_path / "boundary.twinsession"
    boundary.write_bytes(raw[:pos])
    assert main(["replay", str(boundary), "--out", str(tmp_path / "b")]) == 0
    out = capsys.readouterr().out
    assert re.search(r"the session is torn at \d+\.\d s of 2 s: boundary.twinsession has no end record", out), out
    assert main(["replay", str(session), "--json"]) == 0
    whole = json.loads(last_json(capsys))["replay"]
    assert whole["truncated"] is False and whole["outcome"] == "completed"
    for name, content in (("other.twinsession", b"TWIN-SESSION 9\n" + raw[15:]), ("junk.twinsession", b"hello"),
                          ("empty.twinsession", b"")):
        f = tmp_path / name
        f.write_bytes(content)
        assert main(["replay", str(f), "--out", str(tmp_path / "o")]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and str(f) in err[0], err
    assert not (tmp_path / "o" / "metrics.json").exists()
    assert main(["replay", str(tmp_path / "missing.twinsession")]) == 2


def test_the_replay_figure_of_a_hil_session_draws_odometry_and_the_shadow(tmp_path):
    from hil.host.replay import replay
    from twin.outputs.figure import summary_figure

    session = tmp_path / "s.twinsession"
    assert main(["hil", "line", "--duration", "2", "--speed", "5", "--record", str(session)]) == 0
    core, result, _ = replay(session)
    fig = summary_figure(result.log, core.rows, result.metrics, core.scenario)
    labels = [t.get_text() for t in fig.axes[0].get_legend().get_texts()]
    assert "robot A, odometry" in labels and "shadow twin (predicted)" in labels, labels
    assert not any("true" in lb for lb in labels), labels
    # and the sim's figure keeps its true path
    from twin.core.scenario import load_scenario
    from twin.core.sim import Simulation

    sc = load_scenario("line")
    run = Simulation(sc)
    res = run.run()
    sim_labels = [t.get_text() for t in summary_figure(res.log, run.rows, res.metrics, sc).axes[0]
                  .get_legend().get_texts()]
    assert "robot A, true" in sim_labels and "shadow twin (predicted)" not in sim_labels
