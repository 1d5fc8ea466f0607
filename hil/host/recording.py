"""`twin calibrate`: a recorded HIL session into `twin.studies.calibrate` (the fit itself lives there).

    recs = [recording_from_session(Path("excite.twinsession"))]
    cal = twin.studies.calibrate.calibrate(recs, model=model_of(recs_meta))

A session becomes a `twin.studies.calibrate.Recording` from its TELEMETRY frames: the robot's
clock, its encoder counters and the duty it applied, one frame per firmware tick (so the
session must have been recorded with telemetry at the firmware rate: `twin hil --excite`
does that against the emulator; a real robot's INFO says whether it does), from the
host's control start on. The encoder resolution comes from the robot's INFO; the supply
voltage (which turns duty into volts) from the session scenario's model.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from hil import protocol
from hil.host.replay import check_our_protocol, first_info, parsed_frames, scenario_from_meta
from hil.session import EVENT, RX, SessionError, read_session
from twin.core.model import load_robot
from twin.core.scenario import Scenario
from twin.studies.calibrate import CalibrationError, Recording


def recording_from_session(path: Path) -> tuple[Recording, Scenario]:
    """The session's TELEMETRY as a Recording, and the scenario it ran. CalibrationError
    (one line, exit 2) for a file that is not a usable session."""
    try:
        meta, records, truncated = read_session(path)
    except SessionError as e:
        raise CalibrationError(str(e)) from None
    try:
        check_our_protocol(path, meta, what="twin calibrate")
        scenario = scenario_from_meta(meta)
        frames = parsed_frames(records, meta)
        info = first_info(path, frames)
    except SessionError as e:
        raise CalibrationError(str(e)) from None
    started = False
    rows = []
    for kind, _t, item in frames:
        if kind == EVENT and item.get("kind") == "control_start":
            started = True
        elif started and kind == RX and isinstance(item.message, protocol.Telemetry):
            m = item.message
            rows.append((m.robot_time_us, m.counts_left, m.counts_right, m.duty_left, m.duty_right))
    if info.telemetry_rate_hz != info.firmware_rate_hz:
        raise CalibrationError(
            f"{path}: telemetry at {info.telemetry_rate_hz} Hz under a {info.firmware_rate_hz} Hz firmware sees one "
            "applied duty in every few; record with telemetry at the firmware rate (twin hil --excite does)")
    if len(rows) < 3:
        raise CalibrationError(f"{path} holds {len(rows)} TELEMETRY frames after the control start: nothing to fit")
    a = np.array(rows, dtype=float)
    t_us = a[:, 0].astype(np.int64)
    # a frame lost on the way leaves a gap the fit cannot bridge: keep the run up to it
    gaps = np.nonzero(np.diff(t_us) % (1 << 32) != round(1e6 / info.firmware_rate_hz))[0]
    end = int(gaps[0]) + 1 if len(gaps) else len(a)
    supply = load_robot(scenario.model).numerics["supply_voltage_v"]
    name = path.name + (" (torn)" if truncated else "") + (f" (to the first lost frame, {end} of {len(a)})"
                                                          if end < len(a) else "")
    rec = Recording.from_telemetry(name, t_us[:end], a[:end, 1].astype(np.int64), a[:end, 2].astype(np.int64),
                                   a[:end, 3], a[:end, 4], encoder_cpr=info.encoder_cpr, supply_voltage_v=supply)
    return rec, scenario


def write_report(cal, recs: list[Recording], model: str, out_dir: Path) -> list[Path]:
    """report.png: each session's measured wheel angles and speeds against the nominal
    model's and the calibrated model's open-loop predictions (the fit's own view), and
    the residuals; report.json: the figures. Returns the paths written."""
    import json

    from twin.errors import require
    from twin.outputs.files import atomic_write
    from twin.studies.calibrate import predict_open_loop, write_calibrated

    require("matplotlib", "plot", "the calibration report")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fitted = write_calibrated(cal, out_dir / "calibrated.xml")
    fig, axes = plt.subplots(3, len(recs), figsize=(7 * len(recs), 9), squeeze=False, sharex="col")
    summary = []
    for j, rec in enumerate(recs):
        meas = rec.angles_rad()
        before, after = predict_open_loop(model, rec), predict_open_loop(fitted[0], rec)
        t = rec.time_s
        ax = axes[0, j]
        for i, side in enumerate(("left", "right")):
            ax.plot(t, meas[:, i], lw=2.5, alpha=0.35, label=f"{side}, measured")
            ax.plot(t, before[:, i], lw=0.8, ls="--", label=f"{side}, nominal model")
            ax.plot(t, after[:, i], lw=0.8, label=f"{side}, calibrated")
        ax.set_ylabel("wheel angle (rad)")
        ax.set_title(rec.name, fontsize=9)
        ax.legend(fontsize=7, ncols=3, loc="upper left")
        ax = axes[1, j]
        dt = np.diff(t)[:, None]
        for arr, style, what in ((meas, dict(lw=2.5, alpha=0.35), "measured (0.1 s mean)"),
                                 (after, dict(lw=0.8), "calibrated")):
            w = np.diff(arr, axis=0) / dt
            box = np.ones(max(1, round(0.1 / rec.period_s)))
            w = np.column_stack([np.convolve(w[:, i], box / box.size, mode="same") for i in (0, 1)])
            ax.plot(t[1:], w[:, 0], **style, label=f"left, {what}")
        ax.set_ylabel("left wheel speed (rad/s)")
        ax.legend(fontsize=7, loc="upper left")
        ax = axes[2, j]
        counts = rec.encoder_cpr / (2 * np.pi)
        ax.plot(t, (before - meas)[:, 0] * counts, lw=0.8, ls="--", label="nominal - measured")
        ax.plot(t, (after - meas)[:, 0] * counts, lw=0.8, label="calibrated - measured")
        ax.set_ylabel("left residual (counts)")
        ax.set_xlabel("robot time (s)")
        ax.legend(fontsize=7, loc="upper left")
        summary.append({"session": rec.name,
                        "rms_counts_nominal": float(np.sqrt(np.mean(((before - meas) * counts) ** 2))),
                        "rms_counts_calibrated": float(np.sqrt(np.mean(((after - meas) * counts) ** 2)))})
    fig.tight_layout()
    png = out_dir / "report.png"
    fig.savefig(png, dpi=110)
    plt.close(fig)
    report = out_dir / "report.json"
    atomic_write(report, lambda f: f.write(json.dumps({"calibration": cal.as_dict(), "sessions": summary},
                                                      indent=2, default=str) + "\n"))
    return [*fitted, png, report]
