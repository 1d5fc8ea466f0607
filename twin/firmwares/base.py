"""What the firmware plug-ins share (the interface itself is in `twin.firmwares`)."""

from __future__ import annotations

from typing import Any


class LastCountsDriver:
    """The host in the same process, for a firmware whose host reads the counters as the
    firmware last sampled them (a TELEMETRY frame's, an `e` at most one loop pass old)
    and sends rad/s setpoints through the firmware's own `command`, where its units are
    converted."""

    def __init__(self, fw: Any) -> None:
        self.fw = fw
        self.send = fw.command

    def counts(self, plant: Any) -> tuple[Any, Any]:
        c = self.fw.counts
        return c[0], c[1]
