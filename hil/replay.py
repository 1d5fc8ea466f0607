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

from twin.errors import ScenarioError
from twin.scenario import Scenario, from_dict

from . import protocol as P
from .host import HostCore
from .session import EVENT, RX, SessionError, read_session


def scenario_from_meta(meta: dict) -> Scenario:
    """The scenario the session ran: its header holds it as plain data, includes and
    overrides already applied, so the files it came from are not needed."""
    raw = meta.get("scenario")
    if not isinstance(raw, dict):
        raise SessionError("the session header does not say which scenario ran")
    try:
        return from_dict(raw)
    except ScenarioError as e:
        raise SessionError(f"the session's scenario is not valid here: {e}") from None


def replay(path: Path, *, sinks=()) -> tuple[HostCore, object, bool]:
    """(core, result, truncated). Raises SessionError for a file that is not a usable session."""
    meta, records, truncated = read_session(path)
    if meta.get("protocol_version") != P.PROTOCOL_VERSION or meta.get("layout_hash") != P.LAYOUT_HASH:
        raise SessionError(f"{path} was recorded with protocol version {meta.get('protocol_version')} "
                           f"(layout {meta.get('layout_hash')}); this twin reads version {P.PROTOCOL_VERSION}")
    scenario = scenario_from_meta(meta)
    frames = []
    info = None
    for kind, t, data in records:
        if kind == RX:
            f = P.parse_body(data)
            if f is None:
                continue
            if info is None and isinstance(f.message, P.Info):
                info = f.message
            frames.append((kind, t, f))
        elif kind == EVENT:
            frames.append((kind, t, data))
    if info is None:
        raise SessionError(f"{path} holds no INFO frame from the robot: the handshake never completed")
    core = HostCore(scenario, info, duration_s=float(meta["duration_s"]), wall_t0=float(meta["started_wall"]),
                    start_on_armed=not meta.get("passive", False), shadow=bool(meta.get("shadow", True)),
                    source="replay")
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
            elif what == "gap_start":
                in_control = False
            for s in sinks:  # as the live host logged them
                s.log_event(f"{what}: {item.get('text', '')}")
            continue
        m = item.message
        if not in_control and not isinstance(m, P.GainsAck):
            continue  # gains acknowledged count wherever they came, as they did live
        out = core.on_frame(m, host_time_s=t)
        if out is HostCore.FINISHED:
            break
        if out is not None:
            core.publish(sinks)
    result = core.result(wall_time_s=last_t)
    for s in sinks:
        s.on_finish(core.record, result)
    return core, result, truncated
