"""TUM trajectory files: ``timestamp x y z qx qy qz qw`` per line, space separated.

Lines starting with ``#`` are comments (anywhere in the file); blank lines are skipped. The
format is evo's (``evo_ape tum``): timestamp in seconds, position in metres, orientation as a
unit quaternion in x y z w order. Two extensions, both off unless asked for:

* lat/lon: x y z hold (latitude deg, longitude deg, ellipsoidal height m) when a header comment
  names them (``# timestamp lat lon h`` or ``# timestamp latitude longitude height``) or when the
  caller passes ``latlon=True``;
* 4-column files (``timestamp x y z``) are read with a NaN orientation.

Reading is vectorised: one C-level parse over the whole numeric body (comments removed first).
Only when that fails does a line-by-line pass run, so that the error names the bad line.
"""

from __future__ import annotations

import io
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import numpy.typing as npt

from navtest.errors import ParseError
from navtest.logio.report import read_input_bytes

F64 = npt.NDArray[np.float64]

_COMMENT_RE = re.compile(rb"^[ \t]*#[^\n]*", re.MULTILINE)
_LAT_WORDS = {"lat", "latitude", "lat_deg"}
_LON_WORDS = {"lon", "lng", "long", "longitude", "lon_deg"}


@dataclass(frozen=True)
class TumTrajectory:
    """A trajectory read from a TUM file.

    t_s: float64[n] timestamps in seconds (as written; unix seconds for GNSS logs).
    xyz_m: float64[n, 3] positions in metres, or (lat_deg, lon_deg, h_m) when `latlon`.
    quat_xyzw: float64[n, 4] orientations (x, y, z, w); NaN for 4-column files.
    latlon: True when xyz_m holds geodetic coordinates.
    """

    t_s: F64
    xyz_m: F64
    quat_xyzw: F64
    latlon: bool

    def __len__(self) -> int:
        return int(self.t_s.shape[0])


def _header_says_latlon(head: bytes) -> bool:
    """True if a comment line among the first bytes names latitude and longitude columns."""
    for m in _COMMENT_RE.finditer(head):
        words = set(
            re.split(r"[\s,;]+", m.group(0).decode("utf-8", "replace").lstrip(" \t#").lower())
        )
        if words & _LAT_WORDS and words & _LON_WORDS:
            return True
    return False


def _strip_comments(data: bytes) -> bytes:
    """The text without its comment lines (lines whose first non-blank character is '#').

    The usual case, comments only in a header block, costs one slice; comments further down
    cost one split/join over the lines (a regex over 100 MB is several times slower).
    """
    pos = 0
    n = len(data)
    while pos < n:
        line_end = data.find(b"\n", pos)
        line_end = n if line_end < 0 else line_end + 1
        if data[pos:line_end].lstrip().startswith(b"#"):
            pos = line_end
        elif not data[pos:line_end].strip():
            pos = line_end  # blank line in the header
        else:
            break
    body = data[pos:] if pos else data
    if b"#" not in body:
        return body
    return b"\n".join(line for line in body.split(b"\n") if not line.lstrip().startswith(b"#"))


def _parse_slow(data: bytes, source: str) -> F64:
    """Line-by-line parse; raises ParseError naming the first bad line."""
    rows: list[list[float]] = []
    ncols: int | None = None
    for lineno, raw in enumerate(data.split(b"\n"), start=1):
        line = raw.strip()
        if not line or line.startswith(b"#"):
            continue
        parts = line.split()
        if ncols is None:
            if len(parts) not in (4, 8):
                raise ParseError(
                    "bad_columns",
                    f"{len(parts)} values; a TUM line has 8 (timestamp x y z qx qy qz qw) or 4 "
                    f"(timestamp x y z): {line[:80]!r}",
                    source=source,
                    line=lineno,
                )
            ncols = len(parts)
        elif len(parts) != ncols:
            raise ParseError(
                "bad_columns",
                f"{len(parts)} values, expected {ncols} like the lines before: {line[:80]!r}",
                source=source,
                line=lineno,
            )
        try:
            rows.append([float(p) for p in parts])
        except ValueError:
            bad = next(p for p in parts if not _is_float(p))
            raise ParseError(
                "bad_field",
                f"{bad[:40]!r} is not a number (TUM lines hold 8 numbers): {line[:80]!r}",
                source=source,
                line=lineno,
            ) from None
    if ncols is None:
        return np.empty((0, 8), dtype=np.float64)
    return np.asarray(rows, dtype=np.float64).reshape(-1, ncols)


def _is_float(s: bytes) -> bool:
    try:
        float(s)
    except ValueError:
        return False
    return True


def _parse_single_spaced(body: bytes) -> F64 | None:
    """pandas' C reader for the common single-space layout (what evo and most tools write):
    about 3x faster than np.loadtxt on 1M poses, same floats. None when the layout differs
    (tabs, runs of spaces, trailing blanks show up as extra or NaN columns) or pandas is absent."""
    try:
        import pandas as pd
    except ImportError:
        return None
    try:
        df = pd.read_csv(
            io.BytesIO(body),
            sep=" ",
            header=None,
            dtype=np.float64,
            engine="c",
            skip_blank_lines=True,
        )
    except (ValueError, pd.errors.ParserError):
        return None
    table: F64 = np.ascontiguousarray(df.to_numpy(dtype=np.float64))
    if table.ndim != 2 or table.shape[1] not in (4, 8) or np.isnan(table).any():
        return None
    return table


def _parse_fast(body: bytes) -> F64 | None:
    """Vectorised parse of a comment-free body; None if it is not a clean n x 4|8 table."""
    if not body.strip():
        return np.empty((0, 8), dtype=np.float64)
    single = _parse_single_spaced(body)
    if single is not None:
        return single
    try:
        # numpy >= 1.23 has a C tokenizer/float parser behind loadtxt when no converters
        # are used; whitespace-delimited (delimiter=None) like evo's reader.
        table = np.loadtxt(io.BytesIO(body), dtype=np.float64, ndmin=2, comments=None)
    except ValueError:
        return None
    if table.shape[1] not in (4, 8):
        return None
    return table


def parse_tum_bytes(
    data: bytes, source: str = "<bytes>", *, latlon: bool | None = None
) -> TumTrajectory:
    """Parse TUM text. `latlon` None = decide from the header comment (see module doc).

    Raises ParseError (reason "bad_columns" or "bad_field") naming the line for malformed
    input, or "not_finite" when a value is NaN/inf.
    """
    if latlon is None:
        latlon = _header_says_latlon(data[:4096])
    body = _strip_comments(data)
    table = _parse_fast(body)
    if table is None:
        # Line numbers must be those of the original text: parse it, not the stripped body.
        table = _parse_slow(data, source)
    if not np.isfinite(table).all():
        bad_row = int(np.flatnonzero(~np.isfinite(table).all(axis=1))[0])
        raise ParseError(
            "not_finite",
            f"data row {bad_row + 1} holds NaN or infinity: {table[bad_row].tolist()}",
            source=source,
        )
    t_s = np.ascontiguousarray(table[:, 0])
    xyz = np.ascontiguousarray(table[:, 1:4])
    if table.shape[1] == 8:
        quat = np.ascontiguousarray(table[:, 4:8])
    else:
        quat = np.full((table.shape[0], 4), np.nan)
    return TumTrajectory(t_s=t_s, xyz_m=xyz, quat_xyzw=quat, latlon=bool(latlon))


def read_tum(path: str | Path, latlon: bool | None = None) -> TumTrajectory:
    """Read a TUM trajectory file (see module doc); `latlon` None = from the header comment.

    Raises ParseError naming file and line on malformed content, SourceError if unreadable.
    """
    p = Path(path)
    return parse_tum_bytes(read_input_bytes(p), str(p), latlon=latlon)


def looks_like_tum(head: bytes) -> bool:
    """True if the first non-comment line of `head` is 4 or 8 whitespace-separated numbers."""
    for raw in head.split(b"\n")[:-1] or head.split(b"\n"):
        line = raw.strip()
        if not line or line.startswith(b"#"):
            continue
        parts = line.split()
        return len(parts) in (4, 8) and all(_is_float(p) for p in parts)
    return False


def write_tum(
    path: str | Path,
    t_s: npt.ArrayLike,
    xyz: npt.ArrayLike,
    quat: npt.ArrayLike | None = None,
    *,
    latlon: bool = False,
) -> None:
    """Write a TUM file: t_s seconds [n], xyz [n,3] (metres, or lat/lon/h with `latlon`),
    quat [n,4] x y z w (identity when None, since evo needs 8 columns).

    Values are written with Python's shortest round-trip repr, so `read_tum` gives back the
    exact floats. With `latlon` a ``# timestamp lat lon h ...`` header marks the columns.
    """
    t = np.asarray(t_s, dtype=np.float64).reshape(-1)
    x = np.asarray(xyz, dtype=np.float64).reshape(-1, 3)
    n = t.shape[0]
    if x.shape[0] != n:
        raise ValueError(f"t_s has {n} rows, xyz {x.shape[0]}; expected the same")
    if quat is None:
        q = np.zeros((n, 4))
        q[:, 3] = 1.0
    else:
        q = np.asarray(quat, dtype=np.float64).reshape(-1, 4)
        if q.shape[0] != n:
            raise ValueError(f"t_s has {n} rows, quat {q.shape[0]}; expected the same")
    table = np.column_stack([t, x, q])
    header = "# timestamp lat lon h qx qy qz qw\n" if latlon else "# timestamp x y z qx qy qz qw\n"
    line = " ".join(["%r"] * 8) + "\n"
    step = 65536
    with open(path, "w", encoding="ascii", newline="\n") as f:
        f.write(header)
        # One %-format per block of rows: ~10x faster than np.savetxt's per-row loop.
        for i in range(0, n, step):
            block = table[i : i + step]
            f.write((line * block.shape[0]) % tuple(block.ravel().tolist()))
