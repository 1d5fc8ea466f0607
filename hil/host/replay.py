"""`twin replay`: a recorded HIL session turned back into its log, metrics and Rerun recording.

    core, result = replay(Path("runs/s.twinsession"), sinks=[...])

The session file (`hil.session`) holds every frame the host sent and received. Replay
takes the scenario from the session's header (recorded as data), takes the robot's INFO from the first
one received, and feeds `hil.host.HostCore` the received frames the live host acted on:
those after the `control_start` event and outside each `gap_start` .. `gap_end` window,
which the host writes atomically with emptying its queue (`Link.mark`). GAINS_ACK frames
update the shadow's gains wherever they appear, as they did live. The core is
deterministic, so the log and the metrics come out as the live run's (wall-time figures
aside); what replay cannot know is the live link statistics, which the live metrics hold.
"""

from __future__ import annotations

from pathlib import Path

from hil import protocol
from hil.host import HostCore
from hil.session import EVENT, RX, TX, SessionError, outcome, read_session
from twin.core.scenario import Scenario, from_dict
from twin.errors import ScenarioError


def scenario_from_meta(meta: dict, robot: str | None = None) -> Scenario:
    """The scenario the session ran: its header holds it as plain data, includes and
    overrides already applied, so the files it came from are not needed. `robot` replays
    it on another robot file (the host's kinematics, the shadow's robot)."""
    raw = meta.get("scenario")
    if not isinstance(raw, dict):
        raise SessionError("the session header does not say which scenario ran")
    if robot:
        raw = {**{k: v for k, v in raw.items() if k != "model"}, "robot": robot}
    try:
        return from_dict(raw)
    except ScenarioError as e:
        raise SessionError(f"the session's scenario is not valid here: {e}") from None


def parsed_frames(records, meta: dict) -> list[tuple[int, float, object]]:
    """The session's records with each RX and TX body parsed into a Frame in the layout it
    was recorded in (bodies that do not parse left out) and events kept as they are."""
    frames = []
    layout = meta.get("layout_hash", protocol.LAYOUT_HASH)
    for kind, t, data in records:
        if kind in (RX, TX):
            f = protocol.parse_body(data, layout=layout)
            if f is not None:
                frames.append((kind, t, f))
        elif kind == EVENT:
            frames.append((kind, t, data))
    return frames


def check_our_protocol(path: Path, meta: dict, *, what: str) -> None:
    """SessionError unless the session was recorded in this host's protocol, in its layout
    or an earlier one (hil.protocol.EARLIER_LAYOUTS); `what` names the command for a
    ROSArduinoBridge session it cannot read."""
    if meta.get("dialect") == "ros_arduino_bridge":
        raise SessionError(f"{path} is a ROSArduinoBridge session: {what} needs a session of this project's "
                           "protocol (ROSArduinoBridge reports counts, not the duty the robot applied)")
    layout = meta.get("layout_hash")
    if meta.get("protocol_version") != protocol.PROTOCOL_VERSION or (
            layout != protocol.LAYOUT_HASH and layout not in protocol.EARLIER_LAYOUTS):
        shown = f"{layout:#010x}" if isinstance(layout, int) else repr(layout)
        raise SessionError(f"{path} was recorded with protocol version {meta.get('protocol_version')} "
                           f"(layout {shown}); this twin reads version {protocol.PROTOCOL_VERSION}, layout "
                           f"{protocol.LAYOUT_HASH:#010x} and the earlier ones of docs/protocol.md: a newer "
                           "twin's session, to replay with that twin")


def first_info(path: Path, frames) -> protocol.Info:
    """The robot's first INFO among (kind, t, Frame) items, or SessionError: the session
    holds no handshake."""
    for kind, _t, f in frames:
        if kind == RX and isinstance(f.message, protocol.Info):
            return f.message
    raise SessionError(f"{path} holds no INFO frame from the robot: the handshake never completed")


def replay(path: Path, *, sinks=(), robot: str | None = None) -> tuple[HostCore, object, bool]:
    """(core, result, truncated). Raises SessionError for a file that is not a usable session."""
    meta, records, truncated = read_session(path)
    if meta.get("dialect") == "ros_arduino_bridge":
        return _replay_text(path, meta, records, truncated, sinks, robot)
    check_our_protocol(path, meta, what="twin replay")
    scenario = scenario_from_meta(meta, robot)
    frames = parsed_frames(records, meta)
    info = first_info(path, frames)
    setpoints = None
    if meta.get("excite"):  # the characterisation routine it drove, rebuilt from its header
        from twin.core.model import load_robot
        from twin.studies.excite import excitation

        ex = meta["excite"]
        setpoints = excitation(float(ex["duration_s"]), in_place=bool(ex["in_place"]),
                               wheel_speed_max_rad_s=load_robot(scenario.model).numerics["wheel_speed_max_rad_s"])
    core = HostCore(scenario, info, duration_s=float(meta["duration_s"]), wall_t0=float(meta["started_wall"]),
                    start_on_armed=not meta.get("passive", False), shadow=bool(meta.get("shadow", True)),
                    source="replay", setpoints=setpoints)
    for s in sinks:
        s.on_start(core.record)
    in_control = False
    last_t = 0.0
    for kind, t, item in frames:
        last_t = t
        if kind == EVENT:
            what = item.get("kind")
            if what in ("control_start", "gap_end"):
                in_control = True
                if what == "gap_end":
                    core.new_link()
            elif what == "gap_start":
                in_control = False
            for s in sinks:  # as the live host logged them
                s.log_event(f"{what}: {item.get('text', '')}")
            continue
        m = item.message
        if kind == TX:
            core.on_sent(m, item.seq)  # the COMMANDs the robot will report applying
            continue
        if not in_control and not isinstance(m, protocol.GainsAck):
            continue  # gains acknowledged count wherever they came, as they did live
        out = core.on_frame(m, host_time_s=t, seq=item.seq)
        core.clock_events.clear()  # the live host's events are in the file, logged as they come
        if out is HostCore.FINISHED:
            break
        if out is not None:
            core.publish(sinks)
    return _finish(core, sinks, last_t, truncated, meta, outcome(records))


def _replay_text(path: Path, meta: dict, records: list, truncated: bool, sinks, robot: str | None = None
                 ) -> tuple[HostCore, object, bool]:
    """A ROSArduinoBridge session: each `e` sent after the control start and its reply are
    one sample, at the request's recorded time (the live host's very number); a `u` with
    its `OK` sets the gains, as it did live."""
    from hil.host import RobotLink, RobotSample

    scenario = scenario_from_meta(meta, robot)
    link_meta = meta.get("link") or {}
    link = RobotLink(dict(link_meta.get("firmware_settings") or {}), link_meta.get("control_rate_hz"))
    core = HostCore(scenario, link, duration_s=float(meta["duration_s"]), wall_t0=float(meta["started_wall"]),
                    start_on_armed=False, shadow=bool(meta.get("shadow", True)), source="replay")
    for s in sinks:
        s.on_start(core.record)
    in_control, pending, last_t = False, None, 0.0
    speed = float(meta.get("speed", 1.0))  # robot seconds per host second, as the live host took them
    for kind, t, data in records:
        last_t = t
        if kind == EVENT:
            in_control = in_control or data.get("kind") == "control_start"
            continue
        if kind == TX:
            pending = (t, bytes(data).strip())
            continue
        if kind != RX or pending is None:
            continue
        t_req, line = pending
        pending = None
        reply = bytes(data).decode("ascii", "replace").strip()
        if line.startswith(b"u ") and reply == "OK":
            kp, kd, ki, ko = (int(x) for x in line[2:].split(b":"))
            core.set_gains(kp=kp, kd=kd, ki=ki, ko=ko)
        if not in_control or line != b"e":
            continue
        try:
            left, right = (int(x) for x in reply.split(" "))
        except ValueError:
            raise SessionError(f"{path}: a reply to 'e' that does not parse: {reply!r}") from None
        t_robot = t_req * speed
        out = core.on_sample(RobotSample(t_robot, left, right), host_time_s=t_robot)
        if out is HostCore.FINISHED:
            break
        if out is not None:
            core.publish(sinks)
    return _finish(core, sinks, last_t, truncated, meta, outcome(records))


def _finish(core: HostCore, sinks, last_t: float, truncated: bool, meta: dict,
            end: dict | None) -> tuple[HostCore, object, bool]:
    result = core.result(wall_time_s=last_t)
    m, n = result.metrics, core.rows
    # how the session ended, as its END record says (None: torn, or a format-1 file)
    m["replay"] = {"truncated": truncated, "outcome": end["outcome"] if end else None,
                   "outcome_text": end["text"] if end else None, "planned_s": float(meta["duration_s"])}
    # what the live run left out of its scenario (a disturbance after its end), as it said
    m["disturbances_not_applied"] = meta.get("disturbances_not_applied", [])
    held = float(core.log["t"][n - 1]) if n else 0.0
    if held < m["duration_s"] - 1.0 / core.control_rate_hz:
        # a file cut short holds less than the run was meant to last: say what it holds,
        # and the speed it was recorded at over that
        m["duration_s"] = held
        m["real_time_factor"] = held / last_t if last_t > 0 else None
    if core.failure is not None:
        m["ended"] = core.failure
    for s in sinks:
        s.on_finish(core.record, result)
    return core, result, truncated
