"""Receiver log and trajectory readers: bytes in, FixArray out.

`read_log(path)` / `parse_log_bytes(data)` find the format from the content (NMEA 0183, u-blox
UBX, a mix of NMEA + UBX + RTCM3, CSV of fixes, TUM trajectory) and return (FixArray,
InputReport). `StreamDecoder` does the same incrementally for live receiver bytes.
See docs/inputs.md for the accepted formats and the error reasons.
"""

from navtest.logio.reader import detect_format, parse_csv_bytes, parse_log_bytes, read_log
from navtest.logio.report import InputReport
from navtest.logio.stream import EpochAssembler, StreamDecoder
from navtest.logio.tum import TumTrajectory, parse_tum_bytes, read_tum, write_tum

__all__ = [
    "EpochAssembler",
    "InputReport",
    "StreamDecoder",
    "TumTrajectory",
    "detect_format",
    "parse_csv_bytes",
    "parse_log_bytes",
    "parse_tum_bytes",
    "read_log",
    "read_tum",
    "write_tum",
]
