"""Worst-case CAN bus load of the DBC's frame set.

Worst-case length of a classic frame with an 11-bit ID and ``n`` data bytes, with bit
stuffing (Tindell/Davis): ``8n + 47 + floor((34 + 8n - 1) / 4)`` bits. The load is the sum
of bits x rate over every message, divided by the bitrate. The command frame follows the
control rate; every other message its DBC GenMsgCycleTime. RELIABILITY.md requires at most
50 % of the bitrate (default 1 Mbit/s).
"""

from __future__ import annotations

import dataclasses

from cantools.database.can import Database

from protocols.can_codec import load_database
from protocols.errors import ConfigError

#: Default bitrate of the vehicle bus (bit/s).
DEFAULT_BITRATE = 1_000_000
#: Default control loop rate (Hz): the command frame's GenMsgCycleTime of 2 ms.
DEFAULT_CONTROL_RATE_HZ = 500.0
#: Highest load the configured frame set may put on the bus.
MAX_LOAD_FRACTION = 0.5
#: The message sent once per control period.
COMMAND_MESSAGE = "ControllerCommand"


def worst_case_frame_bits(data_bytes: int) -> int:
    """Worst-case bits on the wire of one classic CAN frame with an 11-bit ID.

    Parameters
    ----------
    data_bytes : int
        Payload length n (0..8).

    Returns
    -------
    int
        ``8n + 47 + floor((34 + 8n - 1) / 4)`` (stuff bits included, interframe space too).

    Raises
    ------
    ConfigError
        ``data_bytes`` outside 0..8.
    """
    if not 0 <= data_bytes <= 8:
        raise ConfigError(f"{data_bytes} data bytes; allowed: 0..8 (classic CAN)")
    return 8 * data_bytes + 47 + (34 + 8 * data_bytes - 1) // 4


@dataclasses.dataclass(frozen=True)
class FrameLoad:
    """Contribution of one message to the bus load."""

    name: str
    bits: int
    rate_hz: float

    @property
    def bits_per_s(self) -> float:
        """Worst-case bits per second of this message."""
        return self.bits * self.rate_hz


@dataclasses.dataclass(frozen=True)
class BusLoad:
    """Worst-case load of a frame set at one bitrate."""

    frames: tuple[FrameLoad, ...]
    bitrate: int
    control_rate_hz: float

    @property
    def bits_per_s(self) -> float:
        """Worst-case bits per second of the whole frame set."""
        return sum(f.bits_per_s for f in self.frames)

    @property
    def fraction(self) -> float:
        """Load as a fraction of the bitrate (0.5 = 50 %)."""
        return self.bits_per_s / self.bitrate

    def table(self) -> str:
        """A small text table for reports and test output."""
        lines = [f"bus load at {self.bitrate / 1000:g} kbit/s, control {self.control_rate_hz:g} Hz:"]
        for f in self.frames:
            lines.append(f"  {f.name:<22} {f.bits:4d} bit x {f.rate_hz:7.1f} Hz = {f.bits_per_s / 1000:7.2f} kbit/s")
        lines.append(f"  total {self.bits_per_s / 1000:.2f} kbit/s = {100 * self.fraction:.1f} %")
        return "\n".join(lines)


def bus_load(control_rate_hz: float = DEFAULT_CONTROL_RATE_HZ, bitrate: int = DEFAULT_BITRATE,
             db: Database | None = None) -> BusLoad:
    """Worst-case load of every DBC message at a control rate and bitrate.

    Parameters
    ----------
    control_rate_hz : float
        Control loop rate; sets the rate of the command frame.
    bitrate : int
        Bus bitrate (bit/s).
    db : Database, optional
        Defaults to the packaged DBC.

    Returns
    -------
    BusLoad

    Raises
    ------
    ConfigError
        Non-positive rate or bitrate, or a message without a cycle time.
    """
    if not control_rate_hz > 0:
        raise ConfigError(f"control rate {control_rate_hz} Hz; allowed: > 0 Hz")
    if not bitrate > 0:
        raise ConfigError(f"bitrate {bitrate}; allowed: > 0 bit/s")
    db = db or load_database()
    frames = []
    for m in db.messages:
        if m.name == COMMAND_MESSAGE:
            rate = control_rate_hz
        elif m.cycle_time:
            rate = 1000.0 / m.cycle_time
        else:
            raise ConfigError(f"message {m.name} has no GenMsgCycleTime; allowed: a cycle in ms > 0",
                              key=m.name)
        frames.append(FrameLoad(m.name, worst_case_frame_bits(m.length), rate))
    return BusLoad(tuple(frames), bitrate, control_rate_hz)
