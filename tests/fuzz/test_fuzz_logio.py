"""Fuzz target: the receiver-log reader (`navtest evaluate`'s input path), bytes of a file ->
fixes + report. Only ParseError (an unknown format, a TUM/CSV that cannot be read as a whole)
may escape; every fix it returns is in range; the report is valid JSON."""

from __future__ import annotations

import json

import numpy as np
from hypothesis import strategies as st

from navtest.errors import ParseError
from navtest.frame import LocalFrame, Origin
from navtest.logio import parse_log_bytes
from navtest.logio.report import MAX_EXAMPLES
from tests.fuzz.fuzzing import fuzz_tests, mutated, seed_files
from tests.fuzz.inputs import csv_text, nmea_text, tum_text

SEEDS = seed_files("gpsd/*", "pynmeagps/*", "pyubx2/*", "pyrtcm/*", "nmea-others/*")
FRAME = LocalFrame(Origin(41.76, 123.42, 40.0))

_inputs = [st.binary(max_size=3000), nmea_text(), csv_text(), tum_text()]
if SEEDS:
    _inputs.append(mutated(SEEDS))
INPUTS = st.tuples(st.one_of(_inputs), st.booleans())


def receiver_log(case: tuple[bytes, bool]) -> None:
    data, with_frame = case
    try:
        fixes, rep = parse_log_bytes(data, "fuzz.log", frame=FRAME if with_frame else None)
    except ParseError as e:
        assert e.reason and str(e)
        return
    assert len(fixes) == rep.epochs
    assert rep.bytes_total == len(data) or rep.format == "empty"
    lat, lon = fixes.lat_deg, fixes.lon_deg
    assert not (np.abs(lat[np.isfinite(lat)]) > 90.0).any(), lat
    assert not (np.abs(lon[np.isfinite(lon)]) > 180.0).any(), lon
    assert not np.isinf(lat).any() and not np.isinf(lon).any()
    assert ((fixes.quality >= 0) & (fixes.quality <= 9)).all()
    assert (fixes.sats >= -1).all()
    assert len(rep.error_examples) <= MAX_EXAMPLES
    json.dumps(rep.to_json())


test_receiver_log, test_receiver_log_ci, test_receiver_log_long = fuzz_tests(INPUTS, receiver_log)
