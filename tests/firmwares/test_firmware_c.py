"""The C reference firmware (firmware/core) against the protocol document and the Python firmware.

Built for this host with its C compiler (`twin.firmwares.c`); every test here skips, saying
so, where there is none. Real bytes, real ptys, real MuJoCo; nothing is mocked.
"""

from __future__ import annotations

import ctypes
import json
import math
import subprocess
from pathlib import Path

import numpy as np
import pytest
from cobs import cobs
from hypothesis import given, settings
from hypothesis import strategies as st

from hil import protocol
from twin.core.config import model_config
from twin.firmwares.dspic import DsPicFirmware

try:
    from twin.firmwares.c import CFirmware, CFirmwareUnavailable, load_library

    LIB = load_library()
except CFirmwareUnavailable as e:  # no cc: the module says why and runs nothing
    pytest.skip(f"{e} (.ci/run installs it)", allow_module_level=True)

from helpers import doc_examples, fuzz_pieces

F32 = np.float32


def c_cobs_decode(run: bytes) -> bytes | None:
    buf = (ctypes.c_uint8 * max(1, len(run))).from_buffer_copy(run or b"\0")
    n = LIB.fw_cobs_decode(buf, len(run))
    return None if n < 0 else bytes(buf[:n])


def c_cobs_encode(body: bytes) -> bytes:
    out = (ctypes.c_uint8 * (len(body) + 2))()
    n = LIB.fw_cobs_encode(body, len(body), out)
    return bytes(out[:n])


def frames(data: bytes) -> list[protocol.Frame]:
    """Everything the C core sent, through the Python decoder, which must take all of it."""
    dec = protocol.Decoder()
    out = dec.feed(data)
    assert dec.stats.resyncs == 0 and dec.buffered == 0, dec.stats
    return out


# -- framing and the document's example frames ---------------------------------------------


def test_crc_cobs_and_layout_hash_are_the_protocols():
    assert LIB.fw_crc16(b"123456789", 9) == 0x29B1
    fw = CFirmware(model_config())
    fw.receive(protocol.encode(protocol.Hello(protocol.LAYOUT_HASH), 0), now_s=0.0)
    (info,) = frames(fw.transmit())
    assert info.message.layout_hash == protocol.LAYOUT_HASH
    rng = np.random.default_rng(5)
    for n in [0, 1, 2, 53, 54, 253, 254]:
        for _ in range(20):
            body = rng.integers(0, 3, n, dtype=np.uint8).tobytes()  # many zeros
            assert c_cobs_encode(body) == cobs.encode(body)
            assert c_cobs_decode(cobs.encode(body)) == body


def test_the_documents_example_frames_decode_and_the_answers_are_the_documents_bytes():
    ex = {name: (kv, body, wire) for name, kv, body, wire in doc_examples()}
    for _name, (_kv, body, wire) in ex.items():
        assert c_cobs_decode(wire[1:-1]) == body and c_cobs_encode(body) == wire[1:-1]
        fw = CFirmware(model_config())
        assert fw.receive(wire, now_s=0.0) == 1  # every type is a valid frame to the decoder
    fw = CFirmware(model_config(), telemetry_rate_hz=100)
    fw.receive(ex["HELLO"][2], now_s=0.0)
    (info,) = frames(fw.transmit())
    assert info.seq == 0 and info.message.encoder_cpr == 6400 and info.message.firmware_rate_hz == 200
    assert info.message.telemetry_rate_hz == 100 and info.message.watchdog_ms == 200
    assert info.message.kp == F32(0.0127) and info.message.ki == F32(0.1573)
    fw.receive(ex["COMMAND"][2], now_s=0.001)
    assert fw.setpoint_rad_s == [1.5, -0.75] and fw.armed and fw.commands_applied == 1
    # the robot's answers, byte for byte as the document prints them: GAINS_ACK seq 1
    # (after INFO's seq 0) to SET_GAINS seq 2, and PONG seq 2 at robot time 5 s
    fw.receive(ex["SET_GAINS"][2], now_s=0.002)
    assert fw.transmit() == ex["GAINS_ACK"][2]
    fw.receive(ex["PING"][2], now_s=5.0)
    assert fw.transmit() == ex["PONG"][2]
    assert fw.rx_stats["frames"] == 4 and fw.dropped_frames == 0


def test_telemetry_carries_the_tick_and_the_counters():
    fw = CFirmware(model_config(), telemetry_rate_hz=100)
    fw.receive(protocol.encode(protocol.Hello(protocol.LAYOUT_HASH), 0), now_s=0.0)
    fw.transmit()
    fw.tick(0, 0, now_s=0.0)  # a telemetry tick: the first after init
    fw.receive(protocol.encode(protocol.Command(1.0, float("nan"), protocol.ENABLE | protocol.ARM), 5), now_s=0.001)
    fw.receive(protocol.encode(protocol.Command(1.0, 1.0, protocol.ENABLE), 5), now_s=0.002)  # stale
    fw.receive(b"\x00\x05\x01\x02\x03\x00", now_s=0.003)  # short
    fw.tick(7, -3, now_s=0.005)  # not a telemetry tick
    fw.tick(2**31 - 1 + 10, -20, now_s=0.010)  # counts past the i32 wrap
    tel = [f.message for f in frames(fw.transmit()) if isinstance(f.message, protocol.Telemetry)]
    assert len(tel) == 2
    t = tel[1]
    assert t.robot_time_us == 10_000 and t.counts_left == -(2**31) + 9 and t.counts_right == -20
    assert t.last_command_seq == 5 and t.stale_commands == 1 and t.crc_failures == 1
    assert t.status & protocol.STATUS_ARMED and t.status & protocol.STATUS_COMMAND_REJECTED
    assert t.w_left == fw.measured_rad_s[0] and t.duty_left == fw.duty[0] and t.duty_right == fw.duty[1]
    assert fw.setpoint_rad_s == [0.0, 0.0]  # the NaN pair: both wheels stop
    fw.tick(0, 0, now_s=0.015)
    fw.tick(0, 0, now_s=0.020)
    (t2,) = [f.message for f in frames(fw.transmit())]
    assert not t2.status & protocol.STATUS_COMMAND_REJECTED  # reported once, then cleared


# -- fuzzing: the same corpus as hil/protocol.py's, counts held to the Python decoder's --------


def _corpus(total: int, seed: int = 2026) -> bytes:
    """test_fuzz.test_seeded_stress's stream: valid frames, mutated frames, garbage."""
    return b"".join(piece for _, _, piece in fuzz_pieces(total, np.random.default_rng(seed)))


def _feed_both(stream: bytes, rng) -> tuple[CFirmware, protocol.Decoder, int]:
    fw = CFirmware(model_config(), telemetry_rate_hz=100)
    dec = protocol.Decoder()
    sent = bytearray()
    i, t = 0, 0.0
    while i < len(stream):
        n = int(rng.integers(1, 4096))
        fw.receive(stream[i:i + n], now_s=t)
        dec.feed(stream[i:i + n])
        fw.tick(int(t * 1000), -int(t * 1000), now_s=t)
        sent += fw.transmit()
        i += n
        t += 0.005
    return fw, dec, len(frames(bytes(sent)))


def test_the_fuzz_corpus_through_the_c_core_counts_as_the_python_decoder_does(request, record_property):
    total = 50_000_000 if request.config.getoption("--slow") else 1_200_000
    stream = _corpus(total)
    fw, dec, n_sent = _feed_both(stream, np.random.default_rng(7))
    assert fw.rx_stats == dec.stats.as_dict()
    assert fw.rx_stats["frames"] > 1000 and fw.rx_stats["cobs_errors"] > 100 and fw.rx_stats["oversize"] > 0
    s = dec.stats
    assert fw.dropped_frames == (s.oversize + s.cobs_errors + s.crc_failures + s.version_mismatch + s.unknown_type
                                 + s.bad_length)
    assert n_sent > 100  # it answered (INFO, GAINS_ACK, PONG, TELEMETRY), all of it well-formed
    record_property("bytes", len(stream))
    record_property("rx_stats", fw.rx_stats)


@settings(max_examples=300, deadline=None)
@given(data=st.binary(max_size=600), cuts=st.lists(st.integers(1, 80), max_size=20))
def test_any_bytes_in_any_chunking_count_as_the_python_decoder_does(data, cuts):
    fw = CFirmware(model_config())
    dec = protocol.Decoder()
    i = 0
    for c in [*cuts, len(data)]:
        fw.receive(data[i:i + c], now_s=0.0)
        dec.feed(data[i:i + c])
        i += c
    assert fw.rx_stats == dec.stats.as_dict()
    frames(fw.transmit())


def test_every_single_byte_value_stream_and_a_frame_after():
    fw = CFirmware(model_config())
    dec = protocol.Decoder()
    for b in range(256):
        fw.receive(bytes([b]) * 1000, now_s=0.0)
        dec.feed(bytes([b]) * 1000)
    fw.transmit()
    fw.receive(protocol.encode(protocol.Ping(token=42), 1), now_s=0.0)
    dec.feed(protocol.encode(protocol.Ping(token=42), 1))
    (pong,) = frames(fw.transmit())
    assert pong.message.token == 42 and fw.rx_stats == dec.stats.as_dict()


# -- the wheel PID: the Python firmware's duties, to f32 rounding ----------------------------


def _drive(fws, n_ticks: int, seed: int, *, kd: float = 0.0):
    """The same counts, commands and times into each firmware; their duties per tick.

    The counts come from a first-order wheel driven by the Python firmware's own duty,
    so the loop visits saturation, reversals and the anti-windup clamp; setpoints are
    f32 values, as they arrive over the wire."""
    rng = np.random.default_rng(seed)
    rate = 200.0
    out = np.zeros((n_ticks, len(fws), 2))
    sat = np.zeros((n_ticks, len(fws), 2), dtype=bool)
    pos = np.zeros(2)
    w = np.zeros(2)
    sp = (0.0, 0.0)
    for k in range(n_ticks):
        t = k / rate
        if k % 400 == 0:  # 2 s steps: the integral (0.7 s) reaches the clamp on the big ones
            sp = tuple(float(F32(x)) for x in rng.uniform(-14, 14, 2))
        if k % 20 == 0:  # the host's commands, at 10 Hz
            for fw in fws:
                fw.command(sp[0], sp[1], now_s=t + 0.001)
        if k == n_ticks // 2:  # a blocked wheel: the clamp's case
            w[:] = 0.0
        counts = [math.floor(p * 6400 / (2 * math.pi)) for p in pos]
        for j, fw in enumerate(fws):
            out[k, j] = fw.tick(counts[0], counts[1], now_s=t)
            sat[k, j] = fw.saturated
        duty = out[k, 0]
        w += (duty * 10.4 - w) * (1 / rate) / 0.05  # 10.4 rad/s at full duty, 50 ms
        if n_ticks // 2 <= k < n_ticks // 2 + 300:
            w[:] = 0.0
        pos += w / rate
    return out, sat


def test_duties_equal_the_python_firmwares_to_the_bit():
    """The Python firmware is the C core's float32 arithmetic (controllers.pid.pid_step on
    float32, the same operations in the same order): the same duty every tick, and the same
    saturation flags, through saturation, reversals, the clamp and a blocked wheel."""
    for kd in (0.0, 0.002):
        cfg = model_config(kd=kd)
        out, sat = _drive([DsPicFirmware(cfg, compiled=False), CFirmware(cfg)], 4000, seed=3, kd=kd)
        assert np.array_equal(out[:, 0], out[:, 1]), (kd, np.argmax(np.any(out[:, 0] != out[:, 1], axis=1)))
        saturating = np.abs(out[:, 0]) >= 1.0
        assert saturating.sum() > 100 and (~saturating).sum() > 100  # both regimes visited
        assert np.array_equal(sat[:, 0], sat[:, 1])


@pytest.mark.parametrize("scenario", ["hypotrochoid", pytest.param("lissajous", marks=pytest.mark.slow)])
@pytest.mark.parametrize("plant", ["compiled", "python"])
def test_twin_sim_on_the_c_firmware_is_the_dspic_run_to_the_bit(scenario, plant, monkeypatch):
    """`--set firmware.kind=c` (firmware/core/fw.c through ctypes, its wire included) and the
    dspic firmware give the same run, every logged column to the bit: on the compiled plant
    (both the C tick), and with TWIN_NO_C (dspic the Python specification, c still the C
    core, both under the Python plant). The Lissajous carries its blocked wheel (Python's
    tick while the hand holds it)."""
    from twin.core.scenario import load_scenario
    from twin.core.sim import Simulation

    if plant == "python":
        monkeypatch.setenv("TWIN_NO_C", "1")
    runs = []
    for kind in ("dspic", "c"):
        sim = Simulation(load_scenario(scenario, ["duration_s=75.0" if scenario == "lissajous" else "duration_s=20.0",
                                                  f'firmware.kind="{kind}"']))
        assert sim.firmware.kind == kind
        assert sim.firmware.compiled == (kind == "c" or plant == "compiled")
        runs.append(sim.run())
    a, b = runs
    for col in a.log:
        assert np.array_equal(a.log[col][: a.record.rows], b.log[col][: b.record.rows], equal_nan=True), col


def _state(fw) -> tuple:
    """Everything of one robot's firmware state both firmwares expose, as plain numbers."""
    pid = [tuple(float(x) for x in fw.pid_state(i)) for i in (0, 1)] if hasattr(fw, "pid_state") else \
        [tuple(float(x) for x in s) for s in fw.pid_states]
    return (fw.ticks, tuple(fw.counts), tuple(fw.measured_rad_s), tuple(fw.duty), tuple(fw.setpoint_rad_s),
            tuple(bool(x) for x in fw.saturated), bool(fw.armed), bool(fw.watchdog_tripped), fw.last_command_s,
            *pid)


def test_the_python_firmware_is_the_c_core_struct_for_struct_over_random_ticks(record_property):
    """20 000 random ticks into both, each compared whole after every tick: random counts
    (a step of up to a wheel's top speed, now and then a jump), setpoints from the wire's
    float32 range and beyond the PID's reach, commands with and without ARM and ENABLE at
    random instants, silences past the watchdog, new gains (kd > 0 among them). Every
    branch of the tick is counted, and each must be visited."""
    rng = np.random.default_rng(11)
    cfg = model_config()
    py, c = DsPicFirmware(cfg, compiled=False), CFirmware(cfg)
    assert not py.compiled and c.compiled
    counts = np.zeros(2, dtype=np.int64)
    t_us = 0
    seen = dict.fromkeys(("trip", "disarm", "arm", "sat_hi", "sat_lo", "clamp_hi", "clamp_lo", "kd", "armed_tick",
                          "unarmed_tick"), 0)
    for k in range(20_000):
        t_us += 5000
        now = t_us * 1e-6
        r = rng.random()
        if r < 0.15 or k < 3:
            arm, enable = bool(rng.random() < 0.7), bool(rng.random() < 0.93)
            sp = [float(F32(x)) for x in rng.normal(0, 6, 2) * (5 if rng.random() < 0.1 else 1)]
            at = now - float(rng.integers(0, 5000)) * 1e-6  # between ticks, as a frame lands
            was = py.armed
            for fw in (py, c):
                fw.command(sp[0], sp[1], now_s=at, arm=arm, enable=enable)
            seen["arm"] += (not was) and py.armed
            seen["disarm"] += was and not py.armed
        elif r < 0.16:
            gains = [float(F32(x)) for x in (rng.uniform(0, 0.05), rng.uniform(0, 0.5), rng.choice([0.0, 0.003]))]
            seen["kd"] += gains[2] > 0
            for fw in (py, c):
                fw.set_gains(*gains)
        elif r < 0.17:
            t_us += int(rng.integers(150_000, 400_000))  # a silence: the watchdog's case
            now = t_us * 1e-6
        step = rng.normal(0, 30, 2) if rng.random() < 0.98 else rng.normal(0, 3000, 2)
        counts += np.round(step).astype(np.int64)
        before = py.armed
        integ = [s.integral for s in py.pid_states]
        for fw in (py, c):
            fw.tick(int(counts[0]), int(counts[1]), now_s=now)
        seen["trip"] += before and py.watchdog_tripped and not py.armed
        seen["armed_tick"] += py.armed
        seen["unarmed_tick"] += not py.armed
        seen["sat_hi"] += max(py.duty) >= 1.0
        seen["sat_lo"] += min(py.duty) <= -1.0
        after = [s.integral for s in py.pid_states]
        for i in (0, 1):  # the clamp held the integral while the duty sat at a limit
            seen["clamp_hi"] += py.armed and py.duty[i] >= 1.0 and after[i] <= integ[i]
            seen["clamp_lo"] += py.armed and py.duty[i] <= -1.0 and after[i] >= integ[i]
        a, b = _state(py), _state(c)
        assert a == b, (k, a, b)
    record_property("branches_visited", seen)
    assert all(v > 0 for v in seen.values()), seen


# -- the watchdog and the ARM latch, tick by tick against the Python firmware ----------------


def _script():
    """(time, action) pairs: arm and drive, go silent, setpoints without ARM, re-arm, stop.
    Commands land between ticks (t + 1 ms), so no gap is exactly the watchdog's."""
    ev = [(0.0101, ("cmd", 3.0, -2.0, True, True))]
    ev += [(0.0101 + 0.05 * i, ("cmd", 3.0, -2.0, False, True)) for i in range(1, 20)]
    # silent from 0.96 s: trips 200 ms later
    ev += [(1.5 + 0.05 * i, ("cmd", 2.0, 2.0, False, True)) for i in range(10)]  # no ARM: stays off
    ev += [(2.0011, ("cmd", 2.0, 2.0, True, True))]  # ARM: back on, WATCHDOG cleared
    ev += [(2.0011 + 0.05 * i, ("cmd", 2.0, 2.0, False, True)) for i in range(1, 10)]
    ev += [(2.5011, ("cmd", 2.0, 2.0, True, False))]  # no ENABLE: stop and disarm
    ev += [(2.6011, ("cmd", 2.0, 2.0, False, True))]  # ENABLE without ARM: stays disarmed
    return ev


def _run_script(fw) -> list[tuple]:
    ev = _script()
    rows = []
    j = 0
    for k in range(700):
        t = k * 0.005
        while j < len(ev) and ev[j][0] <= t:
            tt, (_, wl, wr, arm, enable) = ev[j]
            fw.command(wl, wr, now_s=tt, arm=arm, enable=enable)
            j += 1
        dl, dr = fw.tick(10 * k, -7 * k, now_s=t)
        rows.append((round(t, 6), fw.armed, fw.watchdog_tripped, dl, dr, int(fw.armed) | int(fw.watchdog_tripped) << 1))
    return rows


def test_watchdog_and_latch_behave_as_the_python_firmwares():
    py, c = _run_script(DsPicFirmware(model_config(), compiled=False)), _run_script(CFirmware(model_config()))
    for a, b in zip(py, c, strict=True):
        assert a[:3] == b[:3] and a[5] == b[5], (a, b)
        assert a[3] == pytest.approx(b[3], abs=1e-5) and a[4] == pytest.approx(b[4], abs=1e-5), (a, b)
    armed = [r[1] for r in c]
    trip = next(r for r in c if r[2])
    assert trip[0] == pytest.approx(0.9601 + 0.2, abs=0.005)  # the first tick past 200 ms of silence
    assert not any(r[1] for r in c if 1.17 < r[0] < 2.0)  # setpoints without ARM never re-arm
    assert any(armed) and not armed[-1]
    assert all(r[3] == 0.0 and r[4] == 0.0 for r in c if not r[1])


def test_the_watchdog_counts_whole_microseconds_and_trips_only_past_its_period():
    fw = CFirmware(model_config(watchdog_s=0.2))
    fw.command(1.0, 1.0, now_s=1.0)
    fw.tick(0, 0, now_s=1.2)  # exactly 200 000 us: not yet
    assert fw.armed
    fw.tick(0, 0, now_s=1.200001)
    assert not fw.armed and fw.watchdog_tripped and fw.duty == [0.0, 0.0]
    assert fw.status == protocol.STATUS_WATCHDOG  # no SAT bits left over while disarmed


# -- software in the loop: the C core behind a real pty, against the real host -----------------


def test_sil_handshake_gains_latch_and_stale_commands_over_a_pty():
    from helpers import await_frame, emulator, telemetry_after

    from hil.link import Link

    with emulator("line", "--speed", "2", "--firmware", "c") as emu, Link.open(emu.port) as link:
        link.send(protocol.Hello(layout_hash=protocol.LAYOUT_HASH))
        info = await_frame(link, protocol.Info).message
        assert (info.layout_hash, info.fw_major, info.fw_minor) == (protocol.LAYOUT_HASH, 0, 7)
        assert info.encoder_cpr == 6400 and info.firmware_rate_hz == 200 and info.telemetry_rate_hz == 100
        seq = link.send(protocol.SetGains(kp=0.2, ki=0.1573, kd=0.0))
        ack = await_frame(link, protocol.GainsAck).message
        assert ack.acked_seq == seq and ack.result == protocol.GAINS_OK and ack.kp == F32(0.2)
        t = await_frame(link, protocol.Telemetry).message.robot_time_us * 1e-6
        link.send(protocol.Command(5.0, 5.0, protocol.ENABLE | protocol.ARM))
        m = telemetry_after(link, t + 0.05)
        assert m.status & protocol.STATUS_ARMED and m.duty_left > 0.2  # kp 0.2 on a 5 rad/s step
        # silence: the watchdog brakes and latches; setpoints without ARM leave it so
        m = telemetry_after(link, m.robot_time_us * 1e-6 + 0.3)
        assert not m.status & protocol.STATUS_ARMED and m.status & protocol.STATUS_WATCHDOG and m.duty_left == 0.0
        for _ in range(10):
            link.send(protocol.Command(4.0, 4.0, protocol.ENABLE))
            m = await_frame(link, protocol.Telemetry).message
        assert not m.status & protocol.STATUS_ARMED and m.status & protocol.STATUS_WATCHDOG
        last = link.send(protocol.Command(4.0, 4.0, protocol.ENABLE | protocol.ARM))
        link.tx_seq.next_out = 0  # replay an old sequence number
        link.send(protocol.Command(9.0, 9.0, protocol.ENABLE))
        m = telemetry_after(link, m.robot_time_us * 1e-6 + 0.05)
        assert m.status & protocol.STATUS_ARMED and not m.status & protocol.STATUS_WATCHDOG
        assert m.stale_commands == 1 and m.last_command_seq == last


def _hil_run(tmp_path, capsys, scenario: str, firmware: str, duration: str, speed: str):
    """(metrics, log) of one `twin hil` run, or (None, the error line) when its link failed."""
    from helpers import last_json

    from twin.cli import main

    out = tmp_path / f"{scenario}-{firmware}"
    out.parent.mkdir(parents=True, exist_ok=True)
    rc = main(["hil", scenario, "--duration", duration, "--speed", speed, "--firmware", firmware,
               "--out", str(out), "--json"])
    if rc == 1:  # the link failed mid-run: on a loaded machine, the emulator starved
        return None, capsys.readouterr().err.strip()
    assert rc == 0, capsys.readouterr().err
    m = json.loads(last_json(capsys))
    log = np.genfromtxt(out / "timeseries.csv", delimiter=",", names=True)
    return m, log


def _same_tracking(tmp_path, capsys, scenario: str, duration: str, speed: str, record_property) -> float:
    runs = {}
    for fw in ("dspic", "c"):
        # a run in which the machine stalled the host past the watchdog (two cores shared
        # by several test runs do) compares a braked robot, not a firmware: run it again
        for attempt in range(3):
            m, log = _hil_run(tmp_path / f"{attempt}", capsys, scenario, fw, duration, speed)
            if m is None:
                record_property(f"{fw}_run_{attempt}_retried", f"the link failed ({log})")
            elif np.any(log["status"].astype(int) & protocol.STATUS_WATCHDOG):
                record_property(f"{fw}_run_{attempt}_retried", "the host stalled past the watchdog (late warnings "
                                f"{m['link']['late_warnings']})")
            else:
                break
        else:
            pytest.fail(f"{fw}: 3 runs out of 3 were cut short by a stalled process (the machine is overloaded)")
        link = m["link"]
        assert link["seq_gaps"] == 0 and link["crc_failures"] == 0 and link["resyncs"] == 0, (fw, link)
        assert link["emulator"]["rx_crc_failures"] == 0 and link["emulator"]["stale_commands"] == 0, (fw, link)
        runs[fw] = log
    a, b = runs["dspic"], runs["c"]
    d = math.hypot(a["x"][-1] - b["x"][-1], a["y"][-1] - b["y"][-1])
    return d


@pytest.mark.realtime
def test_sil_tracks_like_the_python_firmware(tmp_path, capsys, record_property):
    """The host against `twin emulate --firmware c` and against the Python firmware: the
    same law, plant and timing, so the same path to well under a millimetre. Speed 2, so a
    loaded machine's stall of the host (100 ms of wall time) is needed to trip a watchdog."""
    d = _same_tracking(tmp_path, capsys, "hypotrochoid", "20", "2", record_property)
    record_property("c_from_python_firmware_m", d)
    assert d < 1e-3


@pytest.mark.slow
def test_sil_runs_the_papers_hypotrochoid_like_the_python_firmware(tmp_path, capsys, record_property):
    """A whole lap of the hypotrochoid (63 s: p = 0.2 and q = 0.3 rad/s repeat after 2 pi /
    0.1) over SIL at speed 2 (so a loaded machine rarely starves a run), the C core and the
    Python firmware: a minute. The two firmwares are equal to the bit (the twin sim tests
    above, the Lissajous with its blocked wheel among them), so what this adds is the
    real-time link's timing over the whole curve; the experiment's other laps, and the
    Lissajous's 100 s, would add nothing but time to CI's 15 minutes."""
    d = _same_tracking(tmp_path, capsys, "hypotrochoid", "63", "2", record_property)
    record_property("c_from_python_firmware_m", d)
    assert d < 1e-3


def test_the_receive_path_under_asan_and_ubsan_keeps_its_promises(tmp_path):
    """firmware/fuzz/fuzz_rx.c, the libFuzzer target, under gcc's sanitizers and its own
    mutating driver (`make -C firmware fuzz` runs libFuzzer itself where clang is)."""
    import shutil

    from twin.firmwares.fwcore import find_compiler

    root = Path(__file__).resolve().parents[2] / "firmware"
    exe = tmp_path / "fuzz_rx"
    r = subprocess.run([find_compiler(), "-std=c99", "-O1", "-g", "-fsanitize=address,undefined",
                        "-fno-sanitize-recover=all", "-o", str(exe), str(root / "fuzz" / "fuzz_rx.c"),
                        str(root / "core" / "fw.c")], capture_output=True, text=True, timeout=120)
    if r.returncode != 0 and "sanitize" in r.stderr:
        pytest.skip(f"this compiler has no ASan/UBSan runtime: {r.stderr.strip().splitlines()[-1]}")
    assert r.returncode == 0, r.stderr
    assert shutil.which(str(exe))
    run = subprocess.run([str(exe), "20000", "3"], capture_output=True, text=True, timeout=300)
    assert run.returncode == 0 and "no promise broken" in run.stdout, run.stdout + run.stderr
