"""Nothing a user does loses their work, and a lost user gets a hint (issue 25's cases).

Each test is the user's exact command: an output path that cannot be written is refused in
one line, exit 2, before any work; a write that fails after the work still prints the
result; a recorded session is never replaced silently; a host that meets the other
dialect, or silence, says so. The full disk is a real one: a tmpfs mounted full.
"""

from __future__ import annotations

import json
import os
import subprocess
import tty
from pathlib import Path

import pytest
from helpers import TWIN, WALL_KEYS, emulator, error_lines, last_json

from twin.cli import main


def _one_line(err: str) -> str:
    lines = error_lines(err)
    assert len(lines) == 1, err
    assert "Traceback" not in err, err
    return lines[0]


@pytest.mark.parametrize("argv, flag", [
    (["sim", "circle", "--duration", "150", "--rrd", "/proc/x.rrd"], "--rrd"),
    (["sim", "circle", "--duration", "150", "--plot", "/proc/x.png"], "--plot"),
    (["tune", "circle", "--budget", "4", "--save", "/proc/t.toml"], "--save"),
    (["hil", "circle", "--duration", "150", "--record", "/proc/x.twinsession"], "--record"),
    (["calibrate", "none.twinsession", "--out", "/proc/cal.xml"], "--out"),
    (["sim", "circle", "--duration", "150", "--out", "/proc/runs"], "/proc/runs"),
])
def test_an_unwritable_output_is_refused_before_any_work(argv, flag, capsys):
    # /proc takes no new file, even for root (for whom os.access says yes): the check must
    # make one; a 150 s run reaching its end first would be the loss this test catches
    assert main(argv) == 2
    captured = capsys.readouterr()
    assert flag in _one_line(captured.err)
    assert captured.out == ""  # nothing ran: no summary


def test_missing_folders_of_outputs_are_created(tmp_path, capsys):
    save = tmp_path / "newdir4" / "t.toml"
    assert main(["tune", "circle", "--duration", "3", "--budget", "4", "--save", str(save)]) == 0
    assert save.is_file() and "K1" in save.read_text()
    assert str(save) in capsys.readouterr().out
    png, rrd = tmp_path / "a" / "b" / "s.png", tmp_path / "c" / "s.rrd"
    assert main(["sim", "line", "--duration", "1", "--plot", str(png), "--rrd", str(rrd)]) == 0
    assert png.is_file() and rrd.is_file()


def test_a_refused_run_leaves_no_folder_it_made(tmp_path, capsys):
    # the folder for --plot is made before the run; a run refused after it takes it away
    png = tmp_path / "new" / "s.png"
    assert main(["sim", "line", "--duration", "1", "--plot", str(png), "--grpc-port", "0", "--connect"]) == 2
    capsys.readouterr()
    assert not (tmp_path / "new").exists()


@pytest.fixture
def full_disk(tmp_path):
    """A folder on a filesystem with room for a new, empty file and not one byte more:
    the outputs' check passes before the run, and the write after it fails (ENOSPC)."""
    if os.geteuid() != 0:
        pytest.skip("mounting a full tmpfs needs root (CI runs as root)")
    where = tmp_path / "full"
    where.mkdir()
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=4k", "tmpfs", str(where)], capture_output=True, text=True)
    if r.returncode != 0:
        pytest.skip(f"this machine does not let root mount a tmpfs: {r.stderr.strip()}")
    try:
        fd = os.open(where / "filler", os.O_WRONLY | os.O_CREAT)
        try:
            while True:
                os.write(fd, b"x" * 512)
        except OSError:  # ENOSPC: full
            pass
        finally:
            os.close(fd)
        yield where
    finally:
        subprocess.run(["umount", str(where)], check=True)


def test_tuned_gains_survive_a_write_that_fails_at_the_end(full_disk, capsys):
    save = full_disk / "t.toml"
    assert main(["tune", "circle", "--duration", "3", "--budget", "4", "--save", str(save), "--json"]) == 2
    captured = capsys.readouterr()
    line = _one_line(captured.err)
    assert "--save" in line and "printed above" in line, line
    best = json.loads(captured.out)["best"]["params"]
    assert set(best) == {"K1", "K2"} and all(v > 0 for v in best.values())
    assert not save.exists()  # no partial file either: atomic_write removed its temporary
    assert [p.name for p in full_disk.iterdir()] == ["filler"]


@pytest.mark.realtime
def test_a_recorded_session_is_never_replaced_silently(tmp_path):
    session = tmp_path / "s.twinsession"
    first = subprocess.run([*TWIN, "hil", "line", "--speed", "10", "--duration", "1", "--record", str(session)],
                           capture_output=True, text=True, timeout=120)
    assert first.returncode == 0, first.stderr
    assert f"wrote {session}" in first.stdout or f", {session}" in first.stdout  # listed with what it wrote
    before = session.read_bytes()
    again = subprocess.run([*TWIN, "hil", "line", "--speed", "10", "--duration", "1", "--record", str(session)],
                           capture_output=True, text=True, timeout=120)
    assert again.returncode == 2
    assert "--force" in _one_line(again.stderr)
    assert session.read_bytes() == before
    forced = subprocess.run([*TWIN, "hil", "line", "--speed", "10", "--duration", "1", "--record", str(session),
                             "--force"], capture_output=True, text=True, timeout=120)
    assert forced.returncode == 0, forced.stderr
    assert session.read_bytes() != before


def test_an_excitation_too_short_is_one_line(capsys):
    assert main(["hil", "circle", "--excite", "--duration", "1"]) == 2
    line = _one_line(capsys.readouterr().err)
    assert line.startswith("twin: --duration") and "5 s" in line, line


@pytest.mark.realtime
def test_an_excitation_run_prints_what_it_measured(tmp_path):
    session = tmp_path / "ex.twinsession"
    r = subprocess.run([*TWIN, "hil", "circle", "--excite", "--duration", "6", "--speed", "5", "--record",
                        str(session)], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert "excitation: 6.0 s" in r.stdout and "wheel speed measured" in r.stdout, r.stdout
    assert "on the path" not in r.stdout  # the tracking summary means nothing here
    # 6 s is too little to fit: the line says what calibrate will say, by calibrate's own check
    assert "twin calibrate would refuse this session" in r.stdout and "excites too little" in r.stdout, r.stdout


@pytest.fixture
def silent_pty():
    master, slave = os.openpty()
    tty.setraw(slave)
    try:
        yield os.ttyname(slave)
    finally:
        os.close(master)
        os.close(slave)


@pytest.mark.realtime
def test_our_host_against_rosarduinobridge_names_the_dialect():
    with emulator("circle", firmware="ros_arduino_bridge") as emu:
        r = subprocess.run([*TWIN, "hil", "circle", "--port", emu.port, "--duration", "2"], capture_output=True,
                           text=True, timeout=60)
    assert r.returncode == 2
    assert "add --firmware ros_arduino_bridge" in _one_line(r.stderr)


@pytest.mark.realtime
def test_the_rosarduinobridge_host_against_ours_names_the_dialect():
    with emulator("circle") as emu:
        r = subprocess.run([*TWIN, "hil", "circle", "--port", emu.port, "--duration", "2", "--firmware",
                            "ros_arduino_bridge"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2
    assert "leave out --firmware ros_arduino_bridge" in _one_line(r.stderr)


@pytest.mark.realtime
def test_a_silent_port_is_tried_at_every_baud(silent_pty):
    r = subprocess.run([*TWIN, "hil", "circle", "--port", silent_pty, "--duration", "2"], capture_output=True,
                       text=True, timeout=60)
    assert r.returncode == 1
    line = _one_line(r.stderr)
    assert "no answer to HELLO" in line and "57600" in line and "921600" in line, line


@pytest.mark.realtime
def test_calibrating_a_rosarduinobridge_session_says_what_it_is(tmp_path, capsys):
    session = tmp_path / "rab.twinsession"
    r = subprocess.run([*TWIN, "hil", "line", "--firmware", "ros_arduino_bridge", "--speed", "5", "--duration", "1",
                        "--record", str(session)], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert main(["calibrate", str(session)]) == 2
    line = _one_line(capsys.readouterr().err)
    assert "ROSArduinoBridge session" in line and "None" not in line, line


def test_an_emulator_refuses_a_port_a_host_holds(silent_pty):
    import serial

    held = serial.Serial(silent_pty, exclusive=True)  # as twin hil opens its port
    try:
        for kind in ("dspic", "ros_arduino_bridge"):
            r = subprocess.run([*TWIN, "emulate", "line", "--port", silent_pty, "--firmware", kind, "--duration", "1"],
                               capture_output=True, text=True, timeout=60)
            assert r.returncode == 2, (kind, r.stderr)
            assert "holds it exclusively" in _one_line(r.stderr)
    finally:
        held.close()


@pytest.mark.parametrize("kind", ["dspic", "ros_arduino_bridge"])
def test_an_emulator_reports_and_exits_130_on_ctrl_c(kind):
    import signal

    p = subprocess.Popen([*TWIN, "emulate", "line", "--firmware", kind], stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True)
    try:
        # its handlers are in place before it prints the port: Ctrl-C may come at once
        assert p.stdout.readline().startswith("PORT ")
        p.send_signal(signal.SIGINT)
        _out, err = p.communicate(timeout=30)
    finally:
        if p.poll() is None:
            p.kill()
    assert p.returncode == 130, err
    assert "robot_time_s" in err and "Traceback" not in err, err


def _rab_run(speed: str, tmp_path: Path, n: int) -> dict:
    out = tmp_path / f"run{n}"
    r = subprocess.run([*TWIN, "hil", "circle", "--firmware", "ros_arduino_bridge", "--speed", speed,
                        "--duration", "12", "--json", "--out", str(out)], capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == 0, r.stderr
    return json.loads(r.stdout)


#: how far a 12 s circle at 2x may land from one at 1x: the host polls the board on its own
#: clock, so a period early or late moves the run a little. Measured with `twin hil circle
#: --firmware ros_arduino_bridge --duration 12 --speed 1|2`, five runs of each on an idle
#: 2-core machine: lateral_error_final_m 141.0 to 142.3 mm at 1x and 140.9 to 142.5 mm at
#: 2x, path_error_mean_last_20s_m 168.7 to 169.2 mm and 168.9 to 169.4 mm; in a clean-clone
#: CI run, 4 of 734 polls late at 2x, the path error 1.6 mm apart. The host on the wall
#: clock against a faster board (the bug this test was written for) moved the final lateral
#: error by 823 mm. 5 mm is three times the loaded spread and a hundred and sixtieth of it.
#: 2x, not 5x: at 5x the host has 6.6 ms a period, and a loaded machine misses dozens (44
#: of 734 in one run here, 172.0 mm), which makes it another run rather than the same run.
RAB_SPEED_SPREAD_M = {"lateral_error_final_m": 5e-3, "path_error_mean_last_20s_m": 5e-3}


@pytest.mark.realtime
def test_rosarduinobridge_at_speed_2_equals_speed_1(tmp_path, record_property):
    # the host runs on the board's clock, N times the wall clock at --speed N: in robot
    # time it polls at the board's frame rate whatever N, and the run is the 1x run
    one, fast = _rab_run("1", tmp_path, 0), _rab_run("2", tmp_path, 1)
    record_property("late_periods_1x", one["link"]["late_periods"])
    record_property("late_periods_2x", fast["link"]["late_periods"])
    for run in (one, fast):
        # the schedule is the board's frame, in robot time: the polls made and the periods a
        # late host let go (a loaded machine's, counted) make the asked rate; a host on the
        # wall clock at 2x makes half of it
        link = run["link"]
        asked, span = link["control_rate_hz_asked"], run["duration_s"]
        scheduled = link["control_rate_hz"] + link["skipped_periods"] / span
        assert abs(scheduled - asked) < 0.03 * asked, link
    for k, spread in RAB_SPEED_SPREAD_M.items():
        record_property(f"{k}_1x", one[k])
        record_property(f"{k}_2x", fast[k])
        assert abs(fast[k] - one[k]) <= spread, (k, one[k], fast[k], one["link"], fast["link"])
    # the wheel limit holds at either speed (it was 11.5 rad/s at 5x)
    assert max(one["max_wheel_speed_rad_s"], fast["max_wheel_speed_rad_s"]) <= 9.9


@pytest.mark.realtime
def test_rab_replay_takes_the_speed_of_its_session(tmp_path, capsys):
    # a session recorded at --speed 5 replays to the live run: its robot times are the
    # host's times 5 times over, as the live host took them
    session = tmp_path / "s.twinsession"
    assert main(["hil", "line", "--firmware", "ros_arduino_bridge", "--speed", "5", "--duration", "3",
                 "--record", str(session), "--json"]) == 0
    live = json.loads(last_json(capsys))
    assert live["duration_s"] == pytest.approx(3.0, abs=0.1)  # robot time: 3 s, not 3 / 5
    assert main(["replay", str(session), "--json"]) == 0
    replayed = json.loads(last_json(capsys))
    assert {k: v for k, v in replayed.items() if k not in WALL_KEYS} == \
        {k: v for k, v in live.items() if k not in WALL_KEYS}


def test_an_argument_error_reads_as_a_sentence(capsys):
    # the flag and the rule with a space between ("--backendray needs ..." was one)
    assert main(["tune", "circle", "--chunk", "0"]) == 2
    assert _one_line(capsys.readouterr().err) == "twin: --chunk must be >= 1, got 0"


def test_the_install_hint_fits_a_source_checkout():
    from twin.errors import install_hint

    root = Path(__file__).resolve().parents[2]
    # these tests run from the checkout: pip install 'diffbot-twin[plot]' would fetch the
    # package from an index rather than install this tree's extra
    assert install_hint("plot") == f"pip install '{root}[plot]' (this source checkout)"


def test_tune_will_not_save_over_the_scenario_it_tunes(tmp_path, capsys):
    scenario = tmp_path / "mine.toml"
    scenario.write_text('include = "circle"\nduration_s = 3.0\n')
    before = scenario.read_text()
    assert main(["tune", str(scenario), "--budget", "4", "--save", str(scenario)]) == 2
    assert "is the scenario being tuned" in _one_line(capsys.readouterr().err)
    assert scenario.read_text() == before


@pytest.mark.realtime
def test_a_failed_connect_leaves_no_session_to_refuse(tmp_path, silent_pty):
    # the robot never answered: the file holds nothing of it, so the same command may run
    # again without --force (no file is there to refuse it)
    session = tmp_path / "s.twinsession"
    r = subprocess.run([*TWIN, "hil", "line", "--port", silent_pty, "--duration", "1", "--record", str(session)],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 1 and "no answer to HELLO" in _one_line(r.stderr), r.stderr
    assert not session.exists()


def test_a_runs_summary_survives_a_write_that_fails_at_the_end(full_disk, capsys):
    out = full_disk / "run"
    assert main(["sim", "line", "--duration", "1", "--out", str(out), "--json"]) == 2
    captured = capsys.readouterr()
    line = _one_line(captured.err)
    assert "--out" in line and "printed above" in line, line
    assert json.loads(captured.out)["duration_s"] == 1.0  # the metrics, printed whole
    assert not (out / "timeseries.csv").exists() and not (out / "metrics.json").exists()
