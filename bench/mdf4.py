"""ASAM MDF4 measurement files of a run: each test's DAQ channels, and its CAN log as bus logging.

What rig engineers hand around and open in asammdf, CANape or their DAQ software:

- :func:`recording_to_mf4`: one test recording (:mod:`bench.recorder`) as an MDF 4.10 file
  written with asammdf: one channel group on the DAQ's time base, each channel with its SI
  unit and a comment saying what it measures, float32 as recorded; master channel ``time``
  [s] from the acquisition's start. Samples the DAQ link lost (gaps) stay NaN and
  carry MDF4 invalidation bits, never filled in. The file header holds the test's
  parameters (test, protocol, configuration, meta, rate, git revision, the DAQ link's
  report) as the header comment's ``common_properties``, start time from the recording.
- :func:`can_log_to_mf4`: the test's CAN log (the ``.blf`` the runner writes after each
  drive) as MDF4 bus logging (ASAM ``CAN_DataFrame`` groups) through python-can's
  :class:`can.io.MF4Writer`, which asammdf reads back as frames or decodes with the DBC.

CSV export stays (:func:`bench.recorder.to_csv`); this module is the MDF4 side of
``sbds-bench export RUN --mf4``.
"""

from __future__ import annotations

import dataclasses
import datetime
import json
import os
import time
import xml.etree.ElementTree as ET
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import asammdf
import can
import numpy as np

from bench.recorder import read_test_recording
from protocols.daq_channels import CHANNELS
from protocols.errors import RecordError

#: MDF version written (4.10: invalidation bits, bus logging, read by CANape 11+ and asammdf).
MDF_VERSION = "4.10"
#: asammdf's compression: 0 none, 1 deflate, 2 transposed deflate. None by default: the
#: files open fastest everywhere and are float32 anyway (see the README's figures).
DEFAULT_COMPRESSION = 0
#: Name asammdf gives the master (time) channel.
TIME_CHANNEL = "time"


def daq_channel_info(name: str) -> tuple[str, str]:
    """Unit and one-line description of DAQ channel ``name``, from the contract's table
    (:data:`protocols.daq_channels.CHANNELS`); a name it does not know gets no unit and
    says so."""
    channel = CHANNELS.get(name)
    if channel is None:
        return "", f"{name}: not a channel of the DAQ contract (protocols/daq_channels.py)"
    return channel.unit, channel.description


@dataclasses.dataclass(frozen=True)
class Mf4Export:
    """What one export wrote.

    Attributes
    ----------
    path : Path
    rows : int
        Samples per channel (DAQ), or frames (CAN log).
    channels : int
        Data channels (DAQ; 0 for a CAN log).
    size_bytes : int
    seconds : float
        Time the export took (read, convert, write).
    """

    path: Path
    rows: int
    channels: int
    size_bytes: int
    seconds: float


def _properties_xml(parent: ET.Element, values: Mapping[str, Any]) -> None:
    """MDF4 ``common_properties``: nested mappings as ``tree``, everything else as text."""
    for key, value in values.items():
        if isinstance(value, Mapping):
            _properties_xml(ET.SubElement(parent, "tree", name=str(key)), value)
        else:
            text = value if isinstance(value, str) else json.dumps(value)
            ET.SubElement(parent, "e", name=str(key)).text = text


def header_comment(description: str, properties: Mapping[str, Any]) -> str:
    """An MDF4 header comment (``HDcomment`` XML): a description and typed-as-text properties."""
    root = ET.Element("HDcomment")
    ET.SubElement(root, "TX").text = description
    _properties_xml(ET.SubElement(root, "common_properties"), properties)
    return ET.tostring(root, encoding="unicode")


def _tmp(out: Path) -> Path:
    # Written to a temporary name first: a half-written file never takes the real name.
    return out.with_name(out.name + ".tmp" + out.suffix)


def recording_to_mf4(rec_path: str | os.PathLike[str], out_path: str | os.PathLike[str], *,
                     compression: int = DEFAULT_COMPRESSION) -> Mf4Export:
    """Write one test recording's DAQ channels as an MDF4 file (see the module docstring).

    Parameters
    ----------
    rec_path : path
        A ``tests/NAME.rec`` recording.
    out_path : path
        The ``.mf4`` file to write (replaced if it exists).
    compression : int
        asammdf's compression, 0..2.

    Returns
    -------
    Mf4Export

    Raises
    ------
    RecordError
        Not a test recording, or one without any DAQ block.
    ValueError
        ``compression`` outside 0..2.
    """
    if compression not in (0, 1, 2):
        raise ValueError(f"compression {compression}; allowed: 0 (none), 1 (deflate), 2 (transposed deflate)")
    start = time.perf_counter()
    rec = read_test_recording(rec_path)
    if rec.samples is None:
        raise RecordError(f"{rec_path}: no DAQ samples recorded; nothing to export")
    header, samples = rec.header, rec.samples
    out = Path(out_path)
    mdf = asammdf.MDF(version=MDF_VERSION)
    started = header.get("started_unix_s")
    if isinstance(started, (int, float)):
        mdf.header.start_time = datetime.datetime.fromtimestamp(started, tz=datetime.timezone.utc)
    properties = {"test": header.get("test", ""), "protocol": header.get("protocol", ""),
                  "rate_hz": samples.rate_hz, "git_revision": header.get("git_revision") or "",
                  "configuration": header.get("configuration", {}), "meta": header.get("meta", {}),
                  "daq_link": (rec.report or {}).get("summary", "no DAQ link report (the recording was cut short)"),
                  "source": os.path.basename(rec_path)}
    title = f"SBDS HIL bench test {header.get('test')} ({header.get('protocol')}), DAQ at {samples.rate_hz:g} Hz"
    mdf.header.comment = header_comment(title, properties)
    invalid = ~samples.valid
    timestamps = samples.time_s
    signals = []
    for name in samples.channels:
        unit, description = daq_channel_info(name)
        signals.append(asammdf.Signal(samples.data[name], timestamps, name=name, unit=unit, comment=description,
                                      invalidation_bits=invalid if invalid.any() else None))
    mdf.append(signals, comment=f"DAQ of test {header.get('test')}", common_timebase=True)
    tmp = _tmp(out)
    written = Path(mdf.save(tmp, overwrite=True, compression=compression))
    mdf.close()
    written.replace(out)
    return Mf4Export(out, int(samples.valid.size), len(samples.channels), out.stat().st_size,
                     time.perf_counter() - start)


def can_log_to_mf4(log_path: str | os.PathLike[str], out_path: str | os.PathLike[str]) -> Mf4Export:
    """Write a python-can log (the run's ``.blf``, or ``.asc``) as MDF4 bus logging.

    Raises
    ------
    RecordError
        The log cannot be read (not a CAN log, damaged).
    """
    start = time.perf_counter()
    out = Path(out_path)
    tmp = _tmp(out)
    frames = 0
    writer = can.io.MF4Writer(tmp)
    try:
        try:
            for msg in can.LogReader(log_path):
                writer.on_message_received(msg)
                frames += 1
        except (OSError, ValueError, can.CanError) as exc:
            raise RecordError(f"{log_path}: not a readable CAN log: {exc}".splitlines()[0]) from exc
    finally:
        writer.stop()
    tmp.replace(out)
    return Mf4Export(out, frames, 0, out.stat().st_size, time.perf_counter() - start)


def read_mf4_channels(path: str | os.PathLike[str]) -> dict[str, np.ndarray]:
    """Every channel of a DAQ MDF4 file as arrays (the master as :data:`TIME_CHANNEL`);
    samples with their invalidation bit set read NaN."""
    with asammdf.MDF(path) as mdf:
        out: dict[str, np.ndarray] = {}
        for group in mdf.groups:
            for channel in group.channels:
                if channel.name in out or channel.name == TIME_CHANNEL:
                    continue
                signal = mdf.get(channel.name, raw=False, ignore_invalidation_bits=True)
                values = np.asarray(signal.samples)
                if signal.invalidation_bits is not None:
                    values = np.where(np.asarray(signal.invalidation_bits), np.nan, values)
                out[channel.name] = values
                out.setdefault(TIME_CHANNEL, np.asarray(signal.timestamps))
    return out
