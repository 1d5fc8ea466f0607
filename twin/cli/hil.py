"""The HIL commands of `twin`: `emulate`, `hil`, `replay` (docs/hil.md).

    twin emulate hypotrochoid --speed 5           # prints "PORT /dev/pts/N", then serves it
    twin hil hypotrochoid --speed 5 --record s.twinsession --rrd h.rrd
    twin hil lissajous --port /dev/ttyUSB0 --gains 0.0127,0.1573,0
    twin replay s.twinsession --json

Over 400 lines: the three HIL commands share their checks, the emulator they start and the
outputs they write; apart, each would import the others' halves.
"""

from __future__ import annotations

import argparse
import copy
import json
import math
import signal
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

from twin.cli.common import add_output_args, add_robot_arg, fraction_arg, positive_arg, run_scenario, runnable_raw
from twin.core.scenario import from_dict
from twin.errors import ScenarioError, TwinError
from twin.outputs.lifecycle import finish_outputs, prepare_outputs

DEFAULT_BAUD = 921600  # our protocol's (docs/protocol.md, the baud arithmetic)


def _gains(text: str) -> tuple[float, ...]:
    """kp,ki,kd (our protocol) or kp:kd:ki:ko (ROSArduinoBridge, integers); the firmware
    kind decides which, in cmd_hil."""
    parts = text.replace(":", ",").split(",")
    try:
        vals = tuple(float(p) for p in parts)
    except ValueError:
        vals = ()
    if len(vals) not in (3, 4) or not all(math.isfinite(v) and v >= 0 for v in vals):
        raise argparse.ArgumentTypeError(f"--gains must be kp,ki,kd (three numbers >= 0), or kp:kd:ki:ko for "
                                         f"ros_arduino_bridge (four integers), got '{text}'")
    return vals




#: what `--firmware` names: our protocol's two firmwares, and ROSArduinoBridge's dialect
FIRMWARE_CHOICES = ("dspic", "c", "ros_arduino_bridge")


def _firmware_kind(args: argparse.Namespace, scenario) -> str:
    return args.firmware or scenario.firmware.kind


def _overrides(args: argparse.Namespace) -> list[str]:
    """--set items, with --firmware first as the scenario's firmware kind, so the other
    [firmware] keys are checked against the kind that runs."""
    robot = getattr(args, "robot", None)
    return ([f"robot={robot!r}"] if robot else []) + ([f"firmware.kind={args.firmware!r}"] if args.firmware else []) \
        + list(args.set)


def _add_emulator_args(p: argparse.ArgumentParser, *, for_host: bool) -> None:
    g = p.add_argument_group("the emulated robot" + (" (when --port is not given)" if for_host else ""))
    g.add_argument("--speed", type=positive_arg("--speed"), default=1.0, metavar="N",
                   help="robot time runs N times the wall clock (default 1)")
    g.add_argument("--telemetry-rate", type=positive_arg("--telemetry-rate"), metavar="HZ",
                   help="TELEMETRY frames per second (default: the scenario's control rate)")
    g.add_argument("--firmware-rate", type=positive_arg("--firmware-rate"), metavar="HZ",
                   help="PID and encoder rate (default: the model's, 200 Hz)")
    g.add_argument("--drop", type=fraction_arg("--drop"), default=0.0, metavar="F",
                   help="drop this fraction of frames, each way (telemetry out, commands in)")
    g.add_argument("--corrupt", type=fraction_arg("--corrupt"), default=0.0, metavar="F",
                   help="flip a bit in this fraction of frames, each way")
    g.add_argument("--latency-ms", type=float, default=0.0, metavar="MS", help="delay every frame out by MS")
    g.add_argument("--jitter-ms", type=float, default=0.0, metavar="MS",
                   help="delay every frame out by a further 0..MS, in order")
    g.add_argument("--garbage-at", type=float, metavar="S",
                   help="send random bytes instead of frames, S seconds (robot time) after the first arming")
    g.add_argument("--silent-at", type=float, metavar="S", help="stop all output S seconds after the first arming")
    g.add_argument("--close-at", type=float, metavar="S",
                   help="close the port and exit S seconds after the first arming")
    g.add_argument("--reboot-at", type=float, metavar="S",
                   help="the robot reboots S seconds after the first arming: its clock and encoder counters "
                        "restart at 0, and it is silent until a HELLO")
    g.add_argument("--clock-jump-at", type=float, metavar="S",
                   help="the robot's clock jumps by --clock-jump-s, S seconds after the first arming")
    g.add_argument("--clock-jump-s", type=float, default=100.0, metavar="D",
                   help="how far the clock jumps with --clock-jump-at, forward or (negative) back (default 100)")
    g.add_argument("--seed", type=int, default=0, help="seed of the injected faults")
    g.add_argument("--firmware", choices=FIRMWARE_CHOICES, default=None,
                   help="the robot's firmware: dspic (the paper's), c (the C reference firmware with its own wire, "
                        "needs cc), ros_arduino_bridge (its text protocol); default: the scenario's [firmware] kind")


def register(sub) -> None:
    e = sub.add_parser("emulate", help="the robot behind a serial port: firmware and physics against the wall clock")
    e.add_argument("scenario", nargs="?", default="hypotrochoid",
                   help="the scenario whose robot, initial pose and disturbances to emulate")
    e.add_argument("--port", metavar="PATH", help="an existing device (one end of a socat pair); default: a new pty")
    e.add_argument("--duration", type=positive_arg("--duration"), metavar="S",
                   help="robot time to run (default: until stopped)")
    e.add_argument("--watchdog-ms", type=positive_arg("--watchdog-ms"), metavar="MS",
                   help="stop the motors after MS without a valid COMMAND (default 200)")
    e.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override a scenario key")
    e.add_argument("--json", action="store_true", help="print what was sent and injected as JSON at exit")
    e.add_argument("--reset-on-open", action="store_true",
                   help="ros_arduino_bridge: opening the port resets the board (an Arduino's DTR), then --boot-s "
                        "of bootloader before the first reply")
    e.add_argument("--boot-s", type=positive_arg("--boot-s"), default=1.6, metavar="S",
                   help="ros_arduino_bridge: the bootloader's time after a reset (default 1.6 s, an Uno's)")
    _add_emulator_args(e, for_host=False)
    add_robot_arg(e)
    e.set_defaults(func=cmd_emulate)

    h = sub.add_parser("hil", help="the PC side: the law on this machine, the wheel PIDs on the robot")
    h.add_argument("scenario", nargs="?", default="hypotrochoid", help="a built-in scenario or a .toml file")
    h.add_argument("--port", metavar="URL",
                   help="the robot: /dev/ttyUSB0, /dev/pts/N, socket://host:port, rfc2217://..., spy://...; "
                        "default: start `twin emulate` on a new pty")
    h.add_argument("--baud", type=int, default=DEFAULT_BAUD,
                   help="baud rate for a real serial port (default 921600; ros_arduino_bridge: its 57600)")
    h.add_argument("--duration", type=positive_arg("--duration"), metavar="S",
                   help="run time in s (overrides the scenario)")
    h.add_argument("--gains", type=_gains, metavar="KP,KI,KD",
                   help="send the robot these gains at start: kp,ki,kd (SET_GAINS), or kp:kd:ki:ko for "
                        "ros_arduino_bridge (u, integers)")
    h.add_argument("--excite", action="store_true",
                   help="drive a characterisation routine instead of the law (steps, ramps, spins; "
                        "twin.studies.excite), recorded for twin calibrate; telemetry at the firmware rate "
                        "when it starts the emulator")
    h.add_argument("--in-place", action="store_true", help="with --excite: spins only, the robot stays on the spot")
    h.add_argument("--passive", action="store_true", help="only listen and mirror (a robot driven by something else)")
    h.add_argument("--record", metavar="FILE", help="append every frame to this session file (for twin replay)")
    h.add_argument("--force", action="store_true", help="with --record: replace an existing session file")
    h.add_argument("--reconnect", type=positive_arg("--reconnect"), metavar="S",
                   help="on a lost link, reopen the port for up to S seconds instead of exiting")
    h.add_argument("--telemetry-timeout-ms", type=positive_arg("--telemetry-timeout-ms"), default=250.0, metavar="MS",
                   help="no telemetry for this long is a lost link (default 250)")
    h.add_argument("--no-shadow", action="store_true", help="do not run the physics shadow twin")
    h.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override a scenario key")
    _add_emulator_args(h, for_host=True)
    add_robot_arg(h)
    add_output_args(h)
    h.set_defaults(func=cmd_hil)

    r = sub.add_parser("replay", help="rebuild a recorded HIL session's log, metrics and Rerun recording")
    r.add_argument("session", help="a file written by twin hil --record")
    add_robot_arg(r)
    add_output_args(r)
    r.set_defaults(func=cmd_replay)


def cmd_emulate(args: argparse.Namespace) -> int:
    from hil.robot.emulator import Emulator, EmulatorOptions, RawPort, install_signal_handlers

    scenario = run_scenario(args.scenario, _overrides(args), duration=None)
    if _firmware_kind(args, scenario) == "ros_arduino_bridge":
        return _emulate_text(args, scenario)
    port = None
    if args.port is not None:
        try:
            port = RawPort(args.port)
        except OSError as e:
            raise ScenarioError(f"cannot open {args.port}: {e.strerror}") from None
    opts = EmulatorOptions(speed=args.speed, telemetry_rate_hz=args.telemetry_rate, firmware_rate_hz=args.firmware_rate,
                           watchdog_s=args.watchdog_ms / 1e3 if args.watchdog_ms else None, duration_s=args.duration,
                           drop=args.drop, corrupt=args.corrupt, latency_ms=args.latency_ms,
                           jitter_ms=args.jitter_ms, silent_at_s=args.silent_at, close_at_s=args.close_at,
                           garbage_at_s=args.garbage_at, reboot_at_s=args.reboot_at,
                           clock_jump_at_s=args.clock_jump_at, clock_jump_s=args.clock_jump_s, seed=args.seed)
    if _firmware_kind(args, scenario) == "c":
        from hil.robot.sil import SilEmulator as Emulator  # the C core speaks the wire too, as a board does
    try:
        emu = Emulator(scenario, opts, port=port)
    except ValueError as e:
        raise ScenarioError(str(e)) from None
    install_signal_handlers(emu)
    print(f"PORT {emu.port.path}", flush=True)
    injected = emu.run()
    from dataclasses import asdict

    report = {**asdict(injected), "rx_crc_failures": emu.counters.crc_failures,
              "rx_frames": emu.decoder.stats.frames, "rx_seq_gaps": emu.rx_seq.gaps,
              "rx_seq_last": emu.rx_seq.last_in,
              "stale_commands": emu.counters.stale, "robot_time_s": emu.t}
    _emulator_report(report, json_mode=args.json)
    return _stopped_code(emu.stopped_by)


def _emulator_report(report: dict, *, json_mode: bool) -> None:
    """What an emulator sent and injected, at its exit: JSON on stdout, or one line on stderr."""
    if json_mode:
        print(json.dumps(report), flush=True)
    else:
        short = {k: v for k, v in report.items() if not isinstance(v, list)}
        print("emulator: " + ", ".join(f"{k} {v:g}" if isinstance(v, float) else f"{k} {v}"
                                       for k, v in short.items()), file=sys.stderr)


def _stopped_code(signum: int | None) -> int:
    """An emulator's exit code: 0 at the end of its --duration, 130 after Ctrl-C, 143 after
    SIGTERM (the shell's 128 + the signal), as every command of twin exits."""
    return 0 if signum is None else 128 + int(signum)


def _emulate_text(args: argparse.Namespace, scenario) -> int:
    """`twin emulate --firmware ros_arduino_bridge`: the twin behind a pty speaking
    ROSArduinoBridge's text protocol at its baud's pace (hil.robot.ros_arduino_bridge)."""
    from hil.robot.emulator import install_signal_handlers
    from hil.robot.ros_arduino_bridge import RabEmulator, RabEmulatorOptions

    for name in ("drop", "corrupt", "latency_ms", "jitter_ms"):
        if getattr(args, name):
            raise ScenarioError(f"--{name.replace('_', '-')} acts on our protocol's frames; the ROSArduinoBridge "
                                "emulator has no fault injection (yet)")
    opts = RabEmulatorOptions(speed=args.speed, duration_s=args.duration, reset_on_open=args.reset_on_open,
                              boot_s=args.boot_s, seed=args.seed)
    try:
        emu = RabEmulator(scenario, opts, port_path=args.port)
    except ValueError as e:
        raise ScenarioError(str(e)) from None
    except OSError as e:
        raise ScenarioError(f"cannot open {args.port}: {e.strerror}") from None
    install_signal_handlers(emu)
    print(emu.banner(), file=sys.stderr, flush=True)
    print(f"PORT {emu.port.path}", flush=True)
    stats = emu.run()
    _emulator_report({**stats, "robot_time_s": emu.t}, json_mode=args.json)
    return _stopped_code(emu.stopped_by)


def _start_emulator(args: argparse.Namespace) -> tuple[subprocess.Popen, str]:
    cmd = [sys.executable, "-m", "twin.cli", "emulate", args.scenario, "--speed", repr(args.speed),
           "--seed", str(args.seed)]
    if args.firmware:
        cmd += ["--firmware", args.firmware]
    if args.robot:
        cmd += ["--robot", args.robot]
    for s in args.set:
        cmd += ["--set", s]
    cmd.append("--json")  # its report of what it injected, for the summary
    if args.clock_jump_at is not None:
        cmd += ["--clock-jump-s", repr(args.clock_jump_s)]
    for name in ("telemetry_rate", "firmware_rate", "silent_at", "close_at", "garbage_at", "reboot_at",
                 "clock_jump_at"):
        v = getattr(args, name)
        if v is not None:
            cmd += [f"--{name.replace('_', '-')}", repr(v)]
    for name in ("drop", "corrupt", "latency_ms", "jitter_ms"):
        v = getattr(args, name)
        if v:
            cmd += [f"--{name.replace('_', '-')}", repr(v)]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    line = proc.stdout.readline()
    if not line.startswith("PORT "):
        proc.wait(timeout=10)
        err = (proc.stderr.read() or "").strip().splitlines()
        raise TwinError(f"the emulator did not start: {err[-1] if err else 'no output'}")
    return proc, line.split(" ", 1)[1].strip()


def _stop_emulator(proc: subprocess.Popen | None) -> dict | None:
    """Stop the emulator this host started; its JSON report of what it injected."""
    if proc is None:
        return None
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
    try:
        out, _ = proc.communicate(timeout=5)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, _ = proc.communicate()
    try:
        return json.loads(out.strip().splitlines()[-1])
    except (ValueError, IndexError):
        return None


def cmd_hil(args: argparse.Namespace) -> int:
    """`twin hil`: the inputs checked before anything opens, then the emulator (unless --port), the
    host, its outputs. Long: each check a line, in the order a user's mistakes are met."""
    from hil.host import Host, HostOptions

    # a disturbance of the scenario's that starts after the run's end is left out and
    # said so, as in twin sim
    raw, not_applied = runnable_raw(args.scenario, _overrides(args), duration=args.duration)
    scenario = from_dict(copy.deepcopy(raw))
    kind = _firmware_kind(args, scenario)
    if args.in_place and not args.excite:
        raise ScenarioError("--in-place goes with --excite")
    if kind == "ros_arduino_bridge":
        return _hil_text(args, raw, scenario, not_applied)
    if args.gains is not None and len(args.gains) != 3:
        raise ScenarioError(f"--gains: the {kind} firmware takes kp,ki,kd (three numbers), got {len(args.gains)}")
    setpoints = None
    if args.excite:
        from twin.core.model import load_robot
        from twin.studies.excite import excitation

        num = load_robot(scenario.model).numerics
        try:
            ex = excitation(scenario.duration_s if args.duration else 30.0,
                            wheel_speed_max_rad_s=num["wheel_speed_max_rad_s"], in_place=args.in_place)
        except ValueError as e:  # the library names its argument, duration_s: the user typed --duration
            raise ScenarioError(str(e).removeprefix("duration_s "), arg="duration_s") from None
        scenario = replace(scenario, duration_s=ex.duration_s)
        raw["duration_s"] = ex.duration_s
        setpoints = ex
        if args.telemetry_rate is None and args.port is None:
            # calibration needs every applied duty: one TELEMETRY a firmware tick
            args.telemetry_rate = args.firmware_rate or num["firmware_rate_hz"]
    o = prepare_outputs(args, scenario.name)
    emu = None
    try:
        port = args.port
        if port is None:
            emu, port = _start_emulator(args)
        opts = HostOptions(port=port, duration_s=scenario.duration_s, baudrate=args.baud, gains=args.gains,
                           passive=args.passive, record=o.record,
                           reconnect_s=args.reconnect, telemetry_timeout_s=args.telemetry_timeout_ms / 1e3,
                           shadow=not args.no_shadow,
                           meta={"scenario": raw, "disturbances_not_applied": not_applied,
                                 "excite": {"duration_s": scenario.duration_s, "in_place": args.in_place}
                                 if args.excite else None})
        from hil.host.events import EventLines

        # each event a line on stderr as it happens (rate-limited), the totals in the summary
        host = Host(scenario, opts, sinks=[o.sink] if o.sink else [], setpoints=setpoints, on_event=EventLines())
    except BaseException:
        o.abort()
        _stop_emulator(emu)
        raise
    t0 = time.perf_counter()
    result, report = _run_host(host, o, emu, not_applied)
    link = result.metrics["link"]
    if report is not None:
        link["emulator"] = report
    lines = [
        f"link: {link['frames_received']} frames in, {link['frames_sent']} out, {link['crc_failures']} CRC failures, "
        f"{link['seq_gaps']} lost (sequence gaps), {link['resyncs']} resyncs, {link['reconnects']} reconnects",
        f"control rate {link['control_rate_hz']:g} Hz; telemetry-to-command latency median "
        f"{_ms(link['latency_ms_median'])}, p99 {_ms(link['latency_ms_p99'])}; round trip {_ms(link['rtt_ms_median'])}",
        f"host wall time {time.perf_counter() - t0:.2f} s",
    ]
    counts = {k: v for k, v in link["event_counts"].items() if k not in ("control_start", "gap_start", "gap_end")}
    if counts:
        lines.insert(1, "events: " + ", ".join(f"{v} {k}" for k, v in counts.items()) + " (listed in --json)")
    text = None
    if setpoints is not None:
        from twin.outputs.summary import excitation_summary

        text = excitation_summary(result.log, host.core.rows, setpoints.segments)
        if o.record is not None:
            lines.append(_calibration_line(o.record))
    finish_outputs(args, o, result, host.core.rows, scenario, extra_lines=lines, summary_text=text)
    return 0


def _calibration_line(session: Path) -> str:
    """What `twin calibrate` will make of an excitation session, by the checks it runs."""
    from hil.host.recording import recording_from_session
    from twin.studies.calibrate import CalibrationError, check_excitation

    try:
        rec, _ = recording_from_session(session)
        check_excitation(rec)
    except CalibrationError as e:
        return f"twin calibrate would refuse this session: {e}"
    return f"calibrate the twin to it: twin calibrate {session}"


def _run_host(host, o, emu, not_applied: list) -> tuple:
    """Run a host of either dialect; on any failure the outputs are aborted (a recording
    keeps its partial name) and the emulator this command started is stopped. Returns
    the result (with the scenario's disturbances left out, `not_applied`) and the
    emulator's report."""
    try:
        result = host.run()
    except BaseException:
        o.abort()
        _stop_emulator(emu)
        raise
    result.metrics["disturbances_not_applied"] = not_applied
    return result, _stop_emulator(emu)


def _hil_text(args: argparse.Namespace, raw: dict, scenario, not_applied: list) -> int:
    """`twin hil --firmware ros_arduino_bridge`: the law driving a ROSArduinoBridge board."""
    from hil.host.rab import RabHost, RabHostOptions, as_rab

    for name in ("passive", "excite", "reconnect"):
        if getattr(args, name):
            raise ScenarioError(f"--{name} is for our protocol's robots; ROSArduinoBridge has no such mode here")
    if args.port is not None and args.speed != 1.0:
        # our protocol's robots report their clock; a ROSArduinoBridge board has none to say
        # it runs faster, so the host could only guess
        raise ScenarioError(" sets the emulator this command starts; a board on --port runs at its own pace, and "
                            "ROSArduinoBridge reports no clock to follow: leave --speed out", arg="speed")
    gains = None
    if args.gains is not None:
        if len(args.gains) != 4 or not all(float(g).is_integer() for g in args.gains):
            raise ScenarioError("--gains: ros_arduino_bridge takes kp:kd:ki:ko, four integers (u sends integers), "
                                f"got {':'.join(f'{g:g}' for g in args.gains)}")
        gains = tuple(int(g) for g in args.gains)
    scenario = as_rab(scenario)
    raw = {**raw, "firmware": {**(raw.get("firmware") or {}), "kind": "ros_arduino_bridge"}}
    o = prepare_outputs(args, scenario.name)
    emu = None
    try:
        port = args.port
        if port is None:
            args.firmware = "ros_arduino_bridge"
            emu, port = _start_emulator(args)
        opts = RabHostOptions(port=port, duration_s=scenario.duration_s, gains=gains,
                              baudrate=None if args.baud == DEFAULT_BAUD else args.baud,
                              record=o.record, shadow=not args.no_shadow,
                              timeout_s=max(args.telemetry_timeout_ms / 1e3, 1.0),
                              speed=args.speed if args.port is None else 1.0,
                              meta={"scenario": raw, "disturbances_not_applied": not_applied})
        host = RabHost(scenario, opts, sinks=[o.sink] if o.sink else [])
    except BaseException:
        o.abort()
        _stop_emulator(emu)
        raise
    t0 = time.perf_counter()
    result, _ = _run_host(host, o, emu, not_applied)
    link = result.metrics["link"]
    lines = [f"link: ROSArduinoBridge at {link['baud']} baud, {link['transactions']} transactions, reply median "
             f"{_ms(link['reply_ms_median'])}, p99 {_ms(link['reply_ms_p99'])}; control rate "
             f"{link['control_rate_hz'] or 0:.1f} Hz of {link['control_rate_hz_asked']:.1f} asked, "
             f"{link['late_periods']} periods late",
             f"host wall time {time.perf_counter() - t0:.2f} s"]
    finish_outputs(args, o, result, host.core.rows, scenario, extra_lines=lines)
    return 0


def _ms(v) -> str:
    return "n/a" if v is None else f"{v:.3f} ms"


def cmd_replay(args: argparse.Namespace) -> int:
    from hil.host.replay import replay
    from hil.session import SessionError

    path = Path(args.session)
    if not path.is_file():
        raise ScenarioError(f"session file {path} does not exist")
    o = prepare_outputs(args, path.stem)
    try:
        core, result, _torn = replay(path, sinks=[o.sink] if o.sink else [], robot=args.robot)  # in its metrics
    except SessionError as e:
        o.abort()
        raise ScenarioError(str(e)) from None
    except BaseException:
        o.abort()
        raise
    result.metrics["replay"] = {"session": str(path), **result.metrics["replay"]}
    finish_outputs(args, o, result, core.rows, core.scenario, extra_lines=_session_end_lines(result.metrics, path))
    return 0


def _session_end_lines(m: dict, path: Path) -> list[str]:
    """What a replay says of how its session ended: torn (no END record), or an END that is
    not a completed run."""
    from hil.session import OUTCOMES

    r = m["replay"]
    if r["truncated"]:
        return [f"the session is torn at {m['duration_s']:.1f} s of {r['planned_s']:g} s: {path.name} "
                "has no end record (a crash, kill -9 or an unplug); replayed as far as it goes"]
    if r["outcome"] not in (None, "completed"):
        return [f"the session ended early: {OUTCOMES[r['outcome']]}" + (f" ({r['outcome_text']})" if r["outcome_text"]
                                                                       else "")]
    return []
