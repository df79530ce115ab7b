"""The DH5929N's role: channels sampled after every plant step, cut into numbered blocks.

The acquisition clock is the plant clock: a sample is taken after each plant step the
exciter plays (10 kHz at the 1e-4 s step; an integer divisor of it on request, by taking
every d-th step), so the DAQ and the plant can never drift apart, in lockstep or real
time alike; while the rig is idle no samples are taken. The samples are rows the plant
wrote while it stepped (the kernel's rows for the station, :mod:`firmware_sim.kernel`),
handed over once per period (:meth:`Acquisition.take_rows`). Sample ``i`` of an acquisition is
stamped ``t = i / rate_hz`` from its START; blocks of ``block_samples`` samples (default
1000 = 0.1 s) carry sequence numbers 0, 1, 2 ... as :class:`protocols.daq_wire.SampleBlock`.
When a drive ends or the acquisition stops, the samples gathered so far go out as a
shorter block, so nothing sampled is held back.

Channels: :mod:`protocols.daq_channels` (names, units and what each measures); a
configured channel the mounted specimen does not have reads NaN.

The acquisition itself is transport-free; :class:`firmware_sim.instruments.DaqServer`
carries its control messages and blocks.
"""

from __future__ import annotations

import collections
import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from protocols.daq_channels import CHANNELS, SUSPENSION_CHANNELS
from protocols.daq_wire import MAX_FRAME_BYTES, SampleBlock
from protocols.errors import SbdsError

#: The station channels named otherwise in the firmware's rows (``FirmwareSim.columns``).
ROW_COLUMN_OF = {"exciter_disp": "zr_m", "motor_current": "current_a", "motor_voltage": "dc_voltage_v",
                 "energy_in": "mechanical_in_j", "energy_stored": "stored_j", "heat_total": "heat_j",
                 "heat_rh": "rh_j", "heat_rb": "rb_j", "heat_rm": "motor_copper_j"}
#: Samples per block by default (0.1 s at 10 kHz, the DH5929N's transfer size as set up here).
DEFAULT_BLOCK_SAMPLES = 1000
#: Completed blocks held for the transport before the oldest are dropped (and counted).
MAX_PENDING_BLOCKS = 256


def station_columns(row_columns: Mapping[str, int]) -> dict[str, int]:
    """Column of every station channel (:data:`SUSPENSION_CHANNELS`) in the firmware's rows."""
    return {name: row_columns[ROW_COLUMN_OF.get(name, name)] for name in SUSPENSION_CHANNELS}


class DaqRequestError(SbdsError, ValueError):
    """A DAQ control request is refused; the server replies with an ``error`` message.

    Parameters
    ----------
    code : int
        One of the ``ERR_*`` codes of this module.
    message : str
        What is wrong and what is allowed, one line.
    """

    def __init__(self, code: int, message: str) -> None:
        super().__init__(message)
        self.code = code
        self.message = message


#: Error codes of ``error`` replies on the DAQ link.
ERR_BAD_REQUEST = 1      #: unknown or malformed control message
ERR_UNKNOWN_CHANNEL = 2  #: a channel name the rig does not have
ERR_BAD_RATE = 3         #: rate not the plant rate divided by an integer
ERR_BUSY = 4             #: configure while acquiring
ERR_BAD_BLOCK_SIZE = 5   #: block_samples out of range


def check_channels(channels: Sequence[str]) -> tuple[str, ...]:
    """Validate a channel selection.

    Raises
    ------
    DaqRequestError
        Empty, repeated or unknown names (``ERR_UNKNOWN_CHANNEL`` names the allowed ones).
    """
    names = tuple(channels)
    if not names or len(set(names)) != len(names) or not all(isinstance(c, str) for c in names):
        raise DaqRequestError(ERR_BAD_REQUEST, "channels must be one or more distinct names")
    unknown = [c for c in names if c not in CHANNELS]
    if unknown:
        raise DaqRequestError(ERR_UNKNOWN_CHANNEL, f"unknown channel {unknown[0]!r}; allowed: "
                              f"{', '.join(CHANNELS)}")
    return names


class Acquisition:
    """Channel selection, sampling and block cutting of the simulated DH5929N.

    Runs in the simulation loop's thread: :meth:`take_rows` with the rows of the plant
    steps of each period, :meth:`end_of_run` when a drive ends, :meth:`take_blocks` to
    hand blocks on.

    Parameters
    ----------
    plant_rate_hz : float
        Samples per second of the plant (1 / dt).
    block_samples : int
        Samples per block.
    noise_rms : mapping, optional
        Channel -> white noise RMS added to every sample (unit of the channel); seeded.
    seed : int
        Noise seed (each acquisition starts the noise from it: the noise of a test does not
        depend on the tests before it).
    max_pending_blocks : int
        Blocks held for the transport; beyond it the oldest are dropped (counted in
        :attr:`blocks_overflowed`, and seen as a gap by the bench).
    """

    def __init__(self, plant_rate_hz: float, *, block_samples: int = DEFAULT_BLOCK_SAMPLES,
                 noise_rms: dict[str, float] | None = None, seed: int = 0,
                 max_pending_blocks: int = MAX_PENDING_BLOCKS) -> None:
        self.plant_rate_hz = float(plant_rate_hz)
        self.channels: tuple[str, ...] | None = None  # None: the mounted specimen's own
        self.divisor = 1
        self.block_samples = self._check_block_samples(block_samples, 1)
        self.noise_rms = dict(noise_rms or {})
        if self.noise_rms:
            check_channels(tuple(self.noise_rms))
        if not all(math.isfinite(v) and v >= 0 for v in self.noise_rms.values()):
            raise DaqRequestError(ERR_BAD_REQUEST, f"noise_rms {self.noise_rms}; allowed: finite values >= 0")
        self.seed = seed
        self._rng = np.random.default_rng(seed)
        self.max_pending_blocks = max_pending_blocks
        self.acquiring = False
        self.next_seq = 0
        self.samples_taken = 0
        self.blocks_overflowed = 0
        self._pending: collections.deque[SampleBlock] = collections.deque()
        self._active: tuple[str, ...] = ()
        self._rows = np.zeros((0, 0))
        self._n = 0
        self._tick = 0
        self._block_t0_s = 0.0
        self._map_key: Mapping[str, int] | None = None
        self._take: np.ndarray = np.zeros(0, dtype=int)
        self._missing: np.ndarray = np.zeros(0, dtype=bool)
        self._has_missing = False
        self._noise = np.zeros(0)
        self._has_noise = False

    @property
    def rate_hz(self) -> float:
        """Samples per second of the acquisition."""
        return self.plant_rate_hz / self.divisor

    def _check_block_samples(self, block_samples: Any, n_channels: int) -> int:
        if isinstance(block_samples, bool) or not isinstance(block_samples, int) or block_samples < 1:
            raise DaqRequestError(ERR_BAD_BLOCK_SIZE, f"block_samples={block_samples!r}; allowed: an integer >= 1")
        # Frame size: 4 bytes a value plus the map; keep well inside the link's frame cap.
        limit = (MAX_FRAME_BYTES - 65536) // (4 * n_channels)
        if block_samples > limit:
            raise DaqRequestError(ERR_BAD_BLOCK_SIZE, f"block_samples={block_samples} with {n_channels} channels "
                                  f"exceeds the frame cap; allowed: 1..{limit}")
        return block_samples

    def configure(self, channels: Sequence[str], rate_hz: float, block_samples: int | None = None) -> None:
        """Select channels, rate and block size (only while not acquiring).

        Raises
        ------
        DaqRequestError
            Acquiring (``ERR_BUSY``), unknown channel, a rate that is not the plant rate
            divided by an integer, or a block size out of range.
        """
        if self.acquiring:
            raise DaqRequestError(ERR_BUSY, "configure only while stopped; send stop first")
        names = check_channels(channels)
        divisor = self.plant_rate_hz / float(rate_hz) if rate_hz > 0 else math.inf
        if not (math.isfinite(divisor) and divisor >= 1 and abs(divisor - round(divisor)) < 1e-9):
            raise DaqRequestError(ERR_BAD_RATE, f"rate_hz={rate_hz!r}; allowed: {self.plant_rate_hz:g} Hz divided "
                                  "by a whole number (e.g. 10000, 5000, 2000, 1000)")
        size = self.block_samples if block_samples is None else block_samples
        self.block_samples = self._check_block_samples(size, len(names))
        self.channels = names
        self.divisor = int(round(divisor))

    def start(self, source_channels: Sequence[str]) -> None:
        """Start an acquisition: sequence numbers and the sample clock restart at 0.

        Parameters
        ----------
        source_channels : sequence of str
            The mounted specimen's channels, used when none were configured.
        """
        self._active = self.channels if self.channels is not None else tuple(source_channels)
        self._rows = np.empty((self.block_samples, len(self._active)))
        self._noise = np.array([self.noise_rms.get(c, 0.0) for c in self._active])
        self._has_noise = bool(self._noise.any())
        self._map_key = None
        self._n = 0
        self._tick = 0
        self._rng = np.random.default_rng(self.seed)  # every acquisition draws the same noise
        self.next_seq = 0
        self.samples_taken = 0
        self._pending.clear()
        self.acquiring = True

    def stop(self) -> None:
        """Stop acquiring; the samples gathered so far go out as a last, shorter block."""
        if self.acquiring:
            self.end_of_run()
        self.acquiring = False

    def status(self) -> dict[str, Any]:
        """State for a ``status`` reply."""
        return {"state": "running" if self.acquiring else "stopped",
                "channels": list(self._active if self.acquiring else (self.channels or ())),
                "rate_hz": self.rate_hz, "block_samples": self.block_samples, "next_seq": self.next_seq,
                "samples": self.samples_taken, "blocks_overflowed": self.blocks_overflowed}

    def take_rows(self, rows: np.ndarray, columns: Mapping[str, int]) -> None:
        """Sample the rows of the plant steps just run (every ``divisor``-th step).

        Parameters
        ----------
        rows : ndarray
            One row per plant step, in step order.
        columns : mapping
            Channel name -> its column in ``rows`` (the mounted specimen's channels).
        """
        if not self.acquiring or len(rows) == 0:
            return
        if self._map_key is not columns:
            self._bind(columns)
        first = self.divisor - 1 - self._tick  # the step that completes the divisor
        self._tick = (self._tick + len(rows)) % self.divisor
        picked = rows[first::self.divisor, :][:, self._take]
        if self._has_missing:
            picked[:, self._missing] = np.nan
        if self._has_noise:
            picked += self._rng.normal(0.0, 1.0, picked.shape) * self._noise
        while len(picked):
            if self._n == 0:
                self._block_t0_s = self.samples_taken / self.rate_hz
            take = min(len(picked), self.block_samples - self._n)
            self._rows[self._n:self._n + take] = picked[:take]
            picked = picked[take:]
            self._n += take
            self.samples_taken += take
            if self._n == self.block_samples:
                self._emit()

    def _bind(self, columns: Mapping[str, int]) -> None:
        self._missing = np.array([c not in columns for c in self._active], dtype=bool)
        self._has_missing = bool(self._missing.any())
        self._take = np.array([columns.get(c, 0) for c in self._active], dtype=int)
        self._map_key = columns

    def end_of_run(self) -> None:
        """The drive ended: send what was sampled as a (shorter) block."""
        if self.acquiring and self._n:
            self._emit()

    def _emit(self) -> None:
        block = SampleBlock(seq=self.next_seq, t0_s=self._block_t0_s, rate_hz=self.rate_hz,
                            channels=self._active, samples=self._rows[:self._n].astype(np.float32))
        self.next_seq += 1
        self._n = 0
        if len(self._pending) >= self.max_pending_blocks:
            self._pending.popleft()
            self.blocks_overflowed += 1
        self._pending.append(block)

    def take_blocks(self) -> list[SampleBlock]:
        """The blocks completed since the last call, oldest first."""
        blocks = list(self._pending)
        self._pending.clear()
        return blocks
