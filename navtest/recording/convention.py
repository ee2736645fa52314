"""The navtest MCAP convention: names, topics and the Foxglove LocationFix message.

Profile "", library "navtest"; one channel per Zenoh key expression (topic = the exact key);
message_encoding "msgpack"; schema name "navtest.<type>" with encoding "jsonschema" and data =
json of `navtest.schema.json_schema(cls)`; message data = the exact payload bytes as received;
log_time = receipt time (ns since the Unix epoch), publish_time = the sender's `t_pub_ns`;
sequence = the message's `seq` (mod 2**32) when it has one. The recorder adds one channel per
rover with Foxglove's `foxglove.LocationFix` JSON schema (topic `foxglove/<trial>/<rover>`), so
the recording opens on Foxglove's map.
"""

from __future__ import annotations

import json
import math
from typing import Any

MAGIC = b"\x89MCAP0\r\n"
PROFILE = ""
LIBRARY = "navtest"
MESSAGE_ENCODING = "msgpack"
SCHEMA_ENCODING = "jsonschema"
LOCATION_FIX_SCHEMA_NAME = "foxglove.LocationFix"
#: small chunks: a crash loses at most the chunk in progress (also flushed on a timer)
DEFAULT_CHUNK_SIZE = 256 * 1024


def schema_name(msg_type: str) -> str:
    """The MCAP schema name of a navtest message type ("fix" -> "navtest.fix")."""
    return f"navtest.{msg_type}"


def location_fix_topic(trial: str, rover: str) -> str:
    """Topic of a rover's Foxglove LocationFix channel in a recording."""
    return f"foxglove/{trial}/{rover}"


#: JSON Schema of Foxglove's `foxglove.LocationFix` (fields as Foxglove documents them).
LOCATION_FIX_JSON_SCHEMA: dict[str, Any] = {
    "title": LOCATION_FIX_SCHEMA_NAME,
    "description": "A navigation satellite fix for any Global Navigation Satellite System",
    "type": "object",
    "properties": {
        "timestamp": {
            "type": "object",
            "title": "time",
            "properties": {"sec": {"type": "integer"}, "nsec": {"type": "integer"}},
        },
        "frame_id": {"type": "string"},
        "latitude": {"type": "number", "description": "Latitude in degrees"},
        "longitude": {"type": "number", "description": "Longitude in degrees"},
        "altitude": {"type": "number", "description": "Altitude in meters"},
        "position_covariance": {
            "type": "array",
            "items": {"type": "number"},
            "minItems": 9,
            "maxItems": 9,
            "description": "Position covariance (m^2) defined relative to a tangential plane "
            "through the reported position (ENU), row-major",
        },
        "position_covariance_type": {
            "type": "integer",
            "description": "0 unknown, 1 approximated, 2 diagonal known, 3 known",
        },
    },
}


def peek_type(d: Any) -> str | None:
    """The "type" of a decoded navtest message map, or None."""
    if isinstance(d, dict):
        t = d.get("type")
        if isinstance(t, str):
            return t
    return None


def location_fix_json(fix: dict[str, Any], frame_id: str) -> bytes | None:
    """A `foxglove.LocationFix` JSON message for a decoded fix map (None when unusable).

    Covariance: diagonal from the receiver's horizontal accuracy when given (east/north
    sigma = h_acc_m, up = 2 * h_acc_m, type 2), else approximated from HDOP (type 1, an
    assumed 1.5 m UERE), else unknown (type 0)."""
    try:
        t_ns = int(fix["t_gnss_ns"])
        lat = float(fix["lat_deg"])
        lon = float(fix["lon_deg"])
    except (KeyError, TypeError, ValueError):
        return None
    h = fix.get("h_m")
    alt = float(h) if isinstance(h, int | float) and math.isfinite(h) else 0.0
    cov = [0.0] * 9
    cov_type = 0
    h_acc = fix.get("h_acc_m")
    hdop = fix.get("hdop")
    if isinstance(h_acc, int | float) and math.isfinite(h_acc) and h_acc >= 0:
        cov[0] = cov[4] = float(h_acc) ** 2
        cov[8] = (2.0 * float(h_acc)) ** 2
        cov_type = 2
    elif isinstance(hdop, int | float) and math.isfinite(hdop) and hdop >= 0:
        sigma = 1.5 * float(hdop)
        cov[0] = cov[4] = sigma**2
        cov[8] = (2.0 * sigma) ** 2
        cov_type = 1
    msg = {
        "timestamp": {"sec": t_ns // 1_000_000_000, "nsec": t_ns % 1_000_000_000},
        "frame_id": frame_id,
        "latitude": lat,
        "longitude": lon,
        "altitude": alt,
        "position_covariance": cov,
        "position_covariance_type": cov_type,
    }
    return json.dumps(msg, separators=(",", ":")).encode()
