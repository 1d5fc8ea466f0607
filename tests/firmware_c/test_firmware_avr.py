"""The ATmega328P build of the C firmware: it compiles, fits, and keeps its rates (firmware/README.md).

Needs Debian's gcc-avr, avr-libc and simavr (.ci/run installs them); each test skips,
naming the missing tool, where they are not installed.
"""

from __future__ import annotations

import re
import shutil
import subprocess
from pathlib import Path

import pytest

FIRMWARE = Path(__file__).resolve().parents[2] / "firmware"
F_CPU = 16_000_000


def _need(*tools: str) -> None:
    missing = [t for t in tools if shutil.which(t) is None]
    if missing:
        pytest.skip(f"{', '.join(missing)} not installed (Debian: gcc-avr, avr-libc, simavr; .ci/run installs them)")
    if shutil.which("make") is None:
        pytest.skip("make not installed (Debian: make; .ci/run installs it)")


def _make(target: str, build: Path) -> str:
    r = subprocess.run(["make", "-s", "-C", str(FIRMWARE), target, f"BUILD={build}"], capture_output=True,
                       text=True, timeout=300)
    assert r.returncode == 0, r.stdout + r.stderr
    return r.stdout + r.stderr  # simavr prints the simulated UART on either, by version


def test_the_328p_image_builds_and_fits(tmp_path, record_property):
    _need("avr-gcc", "avr-size", "avr-objcopy")
    out = _make("avr", tmp_path)
    program = int(re.search(r"Program:\s+(\d+) bytes", out).group(1))
    data = int(re.search(r"Data:\s+(\d+) bytes", out).group(1))
    record_property("flash_bytes_of_32768", program)
    record_property("static_ram_bytes_of_2048", data)
    assert program <= 32768 - 2048  # room left for the largest (2 KB) bootloader
    assert data <= 1024  # half the RAM left for the stack (the deepest call takes about 250 bytes)
    assert (tmp_path / "avr" / "diffbot_fw.hex").stat().st_size > 0


def test_simavr_cycle_counts_keep_the_papers_rates_with_room(tmp_path, record_property):
    _need("avr-gcc", "simavr")
    out = _make("avr-timing", tmp_path)
    line = re.sub(r"\x1b\[[0-9;]*m", "", out)  # simavr colours its UART's output
    fig = {k: int(v) for k, v in re.findall(r"(\w+)=(\d+)", line)}
    record_property("simavr_cycles", fig)
    # the harness ran the real path: a TELEMETRY on the wire is header, payload and CRC,
    # one COBS code byte and two delimiters
    from hil import protocol

    assert fig["armed"] == 1 and fig["telemetry_bytes"] == protocol.Telemetry.LAYOUT.size + 9
    period = F_CPU / 200  # the paper's 200 Hz firmware, 100 Hz telemetry
    per_telemetry = fig["telemetry"] + fig["rx_command"]
    load = (200 * fig["tick_pi_max"] + 100 * per_telemetry) / F_CPU
    assert fig["tick_pi_max"] + per_telemetry < 0.5 * period, fig  # a period's work in half a period
    assert load < 0.25, load  # without the encoder interrupts: README.md adds those
    # the README's figures are this build's (avr-gcc 5.4.0 here; another compiler moves them)
    readme = (FIRMWARE / "README.md").read_text()
    if "avr-gcc 5.4.0" in subprocess.run(["avr-gcc", "--version"], capture_output=True, text=True).stdout \
            .replace("(GCC) ", ""):
        assert f"tick_pi_max={fig['tick_pi_max']}" in readme and f"telemetry={fig['telemetry']}" in readme
