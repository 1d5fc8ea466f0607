"""ROSArduinoBridge both ways: the firmware model's integer PID by hand, its parser, the
emulator behind real ptys and socat driven with diffdrive_arduino's bytes and timing, and
the host-side client."""

from __future__ import annotations

import numpy as np
import pytest

from twin.firmwares.ros_arduino_bridge import (
    PidState,
    RosArduinoBridge,
    RosArduinoBridgeBatch,
    RosArduinoBridgeConfig,
    SpeedToTicks,
    atoi,
    c_div,
    do_pid,
    update_pid,
)

# the exact integer PID -----------------------------------------------------------------


def test_c_division_truncates_toward_zero_where_python_floors():
    assert [c_div(a, b) for a, b in ((7, 2), (-7, 2), (7, -2), (-7, -2), (-72, 50), (0, 3))] == [3, -3, -3, 3, -1, 0]
    assert (-72) // 50 == -2  # what a Python port of doPID would get wrong
    got = c_div(np.array([7, -7, 7, -7, -72]), np.array([2, 2, -2, -2, 50]))
    assert got.tolist() == [3, -3, -3, 3, -1]
    assert c_div(5, 0) == 0 and c_div(np.array([5]), np.array([0])).tolist() == [0]


def test_do_pid_by_hand_at_the_default_gains():
    # target 10 ticks/frame, 4 counted: Perror 6; (20*6 - 12*(4-0) + 0) / 50 = 72 / 50 = 1
    s, sat = do_pid(PidState(target=10, encoder=1004, prev_enc=1000), 20, 12, 0, 50)
    assert s == PidState(target=10, encoder=1004, prev_enc=1004, prev_input=4, iterm=0, output=1) and not sat
    # next frame 9 counted: Perror 1; (20 - 12*(9-4)) / 50 = -40 / 50 = 0 in C (-1 floored)
    s, _ = do_pid(s._replace(encoder=1013), 20, 12, 0, 50)
    assert (s.prev_input, s.output) == (9, 1)


def test_do_pid_negative_speeds_truncate_toward_zero():
    # mirror image: Perror -6; (20*-6 - 12*(-4-0)) / 50 = -72 / 50 = -1 (floor would be -2)
    s, _ = do_pid(PidState(target=-10, encoder=-4, prev_enc=0), 20, 12, 0, 50)
    assert (s.prev_input, s.output) == (-4, -1)
    # a kick of -49 / 50 is 0: nothing happens, where floor gives -1
    s, _ = do_pid(PidState(target=0, encoder=-7, prev_enc=-6, prev_input=0, output=100), 7, 0, 0, 50)
    assert s.output == 100  # 7 * 1 = 7 -> 7/50 = 0
    s, _ = do_pid(PidState(target=-7, encoder=0, prev_enc=0, prev_input=0, output=100), 7, 0, 0, 50)
    assert s.output == 100  # 7 * -7 = -49 -> -49/50 = 0 in C, -1 in Python


def test_integer_division_leaves_a_dead_band_of_two_ticks_per_frame():
    # Kp*e < Ko: |e| <= 2 never moves the output at 20/50, so the wheel may sit 2 ticks off
    for e in (-2, -1, 1, 2):
        s, _ = do_pid(PidState(target=e, encoder=0, prev_enc=0, output=80), 20, 0, 0, 50)
        assert s.output == 80
    s, _ = do_pid(PidState(target=3, encoder=0, prev_enc=0, output=80), 20, 0, 0, 50)
    assert s.output == 81


def test_clamp_and_iterm_only_while_unsaturated():
    s, sat = do_pid(PidState(target=100, encoder=0, prev_enc=0, output=250, iterm=5), 20, 0, 3, 50)
    # (2000 + 5) / 50 = 40; 290 clamps to 255, ITerm keeps 5
    assert sat and (s.output, s.iterm) == (255, 5)
    s, sat = do_pid(PidState(target=-100, encoder=0, prev_enc=0, output=-250, iterm=5), 20, 0, 3, 50)
    assert sat and (s.output, s.iterm) == (-255, 5)
    s, sat = do_pid(PidState(target=10, encoder=0, prev_enc=0, output=0, iterm=5), 20, 0, 3, 50)
    assert not sat and (s.output, s.iterm) == (4, 35)  # (200 + 5) / 50 = 4; ITerm += 3*10


def test_int_variables_wrap_at_16_bits_as_on_an_avr():
    # ITerm is an int: 32760 + 1*10 wraps to -32766 on an AVR, stays on a 32-bit build
    s, _ = do_pid(PidState(target=10, encoder=0, prev_enc=0, iterm=32760), 0, 0, 1, 1000)
    assert s.iterm == -32766
    s, _ = do_pid(PidState(target=10, encoder=0, prev_enc=0, iterm=32760), 0, 0, 1, 1000, int_bits=32)
    assert s.iterm == 32770
    # Kd*(input - PrevInput) is int * int: 12 * 3000 = 36000 wraps to -29536
    s, _ = do_pid(PidState(target=3000, encoder=3000, prev_enc=0, prev_input=0), 0, 12, 0, 1, max_pwm=10**9)
    assert s.output == 29536


def test_atoi_as_c_reads_it():
    assert [atoi(x) for x in (b"12", b"-12", b"+7", b"12abc", b"abc", b"", b"4:5", b"40000")] == [
        12, -12, 7, 12, 0, 0, 4, 40000 - 65536]


def test_update_pid_resets_once_when_not_moving():
    z = np.zeros(2, dtype=np.int64)
    s = PidState(np.array([5, 5]), z, z, np.array([3, 0]), np.array([9, 9]), np.array([40, 41]))
    enc = np.array([100, 200])
    s2, set_motors, _ = update_pid(s, enc, np.array(False), 20, 12, 0, 50)
    assert not set_motors
    assert s2.prev_enc.tolist() == [100, 200] and s2.output.tolist() == [0, 0] and s2.target.tolist() == [0, 0]
    # PrevInput is now 0: the next frame leaves everything but Encoder alone (PrevEnc stays)
    s3, _, _ = update_pid(s2, np.array([150, 260]), np.array(False), 20, 12, 0, 50)
    assert s3.prev_enc.tolist() == [100, 200] and s3.encoder.tolist() == [150, 260]


# the firmware's timing ------------------------------------------------------------------


def _run(fw: RosArduinoBridge, ms_from: int, ms_to: int, counts=lambda ms: (0, 0)) -> None:
    for ms in range(ms_from, ms_to):
        fw.tick(*counts(ms), now_s=ms / 1e3)


def test_pid_frames_fall_when_millis_passes_next_pid():
    fw = RosArduinoBridge()
    _run(fw, 0, 34)
    assert fw.frames == 0  # millis() 33 is not > nextPID 33
    _run(fw, 34, 35)
    assert fw.frames == 1
    _run(fw, 35, 1001)
    assert fw.frames == 30  # frames at 34, 67, ..., 991: 33 ms apart, 30.3 Hz


def test_auto_stop_two_seconds_after_the_last_m():
    fw = RosArduinoBridge()
    _run(fw, 0, 500)
    fw.run_line(b"m 20 20", now_s=0.5)
    # the wheels do not turn here, so the PID winds the PWM up
    _run(fw, 500, 2501)
    assert fw.armed and fw.duty[0] > 0
    _run(fw, 2501, 2502)  # millis() - lastMotorCommand = 2001 > 2000
    assert not fw.armed and fw.duty == [0.0, 0.0] and fw.watchdog_tripped


def test_commands_as_run_command_answers_them():
    fw = RosArduinoBridge(RosArduinoBridgeConfig(encoder_cpr=3436))
    fw.tick(1234, -56, now_s=0.0)
    assert fw.run_line(b"e", now_s=0.0) == b"1234 -56\r\n"
    assert fw.run_line(b"r", now_s=0.0) == b"OK\r\n"
    fw.tick(1240, -50, now_s=0.001)
    assert fw.run_line(b"e", now_s=0.001) == b"6 6\r\n"  # counts since the reset
    assert fw.run_line(b"b", now_s=0.0) == b"57600\r\n"
    assert fw.run_line(b"u 30:10:1:40", now_s=0.0) == b"OK\r\n" and (fw.kp, fw.kd, fw.ki, fw.ko) == (30, 10, 1, 40)
    assert fw.run_line(b"m 5 0", now_s=0.0) == b"OK\r\n" and fw.armed
    assert fw.run_line(b"m 0 0", now_s=0.0) == b"OK\r\n" and not fw.armed
    assert fw.run_line(b"o 300 -100", now_s=0.0) == b"OK\r\n"
    assert fw.duty == [1.0, -100 / 255] and not fw.armed  # setMotorSpeed clamps to 255
    for bad in (b"", b"q", b"a 3", b"p", b" e"):
        assert fw.run_line(bad, now_s=0.0) == b"Invalid Command\r\n", bad


def test_parser_quirks_of_loop():
    fw = RosArduinoBridge()
    fw.run_line(b"m 1 2 3", now_s=0.0)  # a third argument joins the second
    assert fw.pid.target.tolist() == [1, 23]
    fw.run_line(b"m  7 8", now_s=0.0)  # two spaces: argv1 empty, argv2 "78"
    assert fw.pid.target.tolist() == [0, 78]
    assert fw.run_line(b"xe", now_s=0.0).count(b" ") == 1  # the last letter is the command
    fw.run_line(b"m " + b"9" * 40 + b" 1", now_s=0.0)  # overlong: kept to 15 bytes, counted
    assert fw.parser.overflows == 25


def test_without_use_base_only_b_answers():
    fw = RosArduinoBridge(RosArduinoBridgeConfig(use_base=False))
    assert fw.run_line(b"b", now_s=0.0) == b"57600\r\n"
    for c in (b"e", b"m 1 1", b"r", b"u 1:2:3:4", b"o 1 1"):
        assert fw.run_line(c, now_s=0.0) == b"Invalid Command\r\n"


def test_speed_to_ticks_carries_the_fraction():
    conv = SpeedToTicks(3436, 0.033)
    want = 1.3 / (2 * np.pi / 3436) * 0.033  # 23.44 ticks per frame
    sent = [conv(1.3, -1.3) for _ in range(100)]
    assert abs(np.mean([s[0] for s in sent]) - want) < 0.01
    assert abs(np.mean([s[1] for s in sent]) + want) < 0.01
    trunc = SpeedToTicks(3436, 0.033, carry=False)
    assert trunc(1.3, -1.3) == (23, -23)


def test_the_batch_runs_the_same_pid_as_one_board():
    rng = np.random.default_rng(3)
    n = 4
    cfg = RosArduinoBridgeConfig()
    boards = [RosArduinoBridge(cfg) for _ in range(n)]
    batch = RosArduinoBridgeBatch(n, cfg)
    counts = np.zeros((n, 2), dtype=np.int64)
    for ms in range(0, 3000):
        t = ms / 1e3
        if ms % 100 == 0 and ms < 1500:
            tl, tr = rng.integers(-40, 40, n), rng.integers(-40, 40, n)
            tl[0] = tr[0] = 0
            for i, b in enumerate(boards):
                b.set_speeds_ticks(int(tl[i]), int(tr[i]), now_s=t)
            batch.set_speeds_ticks(tl, tr, now_s=t)
        # wheels that follow the PWM roughly, with noise: only the agreement matters
        counts += (batch.pwm // 8 + rng.integers(-1, 2, (n, 2))).astype(np.int64)
        for i, b in enumerate(boards):
            b.tick(int(counts[i, 0]), int(counts[i, 1]), now_s=t)
        batch.tick(counts[:, 0], counts[:, 1], now_s=t)
        assert [b.pwm for b in boards] == batch.pwm.tolist(), ms
        assert [b.armed for b in boards] == batch.moving.tolist(), ms
