"""Batch decoding of fix payloads: many `Fix` payloads at once into FixArray columns.

The recording reader's path (and the live evaluator's and the journal's to adopt). The result
is exactly that of `navtest.schema.decode(p, Fix)` on each payload: payloads in the canonical
layout that `Fix.encode()` writes (every key in field order, plain scalar values) are decoded
together with numpy, checked against the same validators; anything else, and any row a
vectorised check refuses, goes through `decode`, which gives the one error (a SchemaError with
its reason) for the rows it rejects.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from navtest.errors import SchemaError
from navtest.schema import Fix, Range, decode

if TYPE_CHECKING:
    import numpy as np
    import numpy.typing as npt

    from navtest.fixes import FixArray


@dataclass(frozen=True)
class DecodedFixes:
    """Fixes decoded from a batch of payloads, per rover, in payload order.

    `fixes[rover]` the fixes (units as in `navtest.fixes`), `t_pub_ns[rover]` their publish
    times (ns since the Unix epoch), `index[rover]` the position of each in the batch;
    `rejects` (position in the batch, the SchemaError) of every payload that failed."""

    fixes: dict[str, FixArray]
    t_pub_ns: dict[str, npt.NDArray[np.int64]]
    index: dict[str, npt.NDArray[np.int64]]
    rejects: list[tuple[int, SchemaError]]


def _fix_layout(p: bytes) -> tuple[int, dict[str, tuple[int, int, int]], list[int]] | None:
    """The canonical layout of one fix payload: (length, field -> (value offset, msgpack type
    byte, value width), offsets of the structure bytes that must match), or None when the
    payload is not a map of Fix fields with plain scalar values in field order."""
    names = ["type", "v"] + [s[0] for s in Fix._SPEC]
    types_ = {s[0]: (s[1], s[2]) for s in Fix._SPEC}
    try:
        head = (
            bytes([0x80 | len(names)])
            if len(names) < 16
            else b"\xde" + len(names).to_bytes(2, "big")
        )
        if p[: len(head)] != head:
            return None
        pos, fixed, fields_ = len(head), list(range(len(head))), {}
        for name in names:
            key = bytes([0xA0 | len(name)]) + name.encode()
            if p[pos : pos + len(key)] != key:
                return None
            fixed.extend(range(pos, pos + len(key)))
            pos += len(key)
            t = p[pos]
            if name == "type":
                if p[pos : pos + 4] != b"\xa3fix":
                    return None
                fixed.extend(range(pos, pos + 4))
                pos += 4
                continue
            if name == "v":
                if t != Fix.VERSION:
                    return None
                fixed.append(pos)
                pos += 1
                continue
            tp, optional = types_[name]
            if t <= 0x7F and tp in (int, float):
                width = -1  # a positive fixint: the type byte is the value
            elif t == 0xC0 and optional:
                width = 0
            elif 0xA0 <= t <= 0xBF and tp is str:
                width = t & 0x1F
            elif t in (0xCC, 0xCD, 0xCE, 0xCF, 0xD0, 0xD1, 0xD2, 0xD3) and tp in (int, float):
                width = 1 << (t & 0x03)
            elif t in (0xCA, 0xCB) and tp is float:
                width = 4 if t == 0xCA else 8
            else:
                return None
            if width != -1:
                fixed.append(pos)
            fields_[name] = (pos, t, width)
            pos += 1 + max(width, 0)
        if pos != len(p):
            return None
    except IndexError:
        return None
    return pos, fields_, fixed


def _fix_value_column(mat: Any, pos: int, t: int, width: int) -> Any:
    """One field's values of every row of a payload matrix (rows of one layout), as int64
    or float64 (nil: None)."""
    import numpy as np

    if width == -1:
        return mat[:, pos].astype(np.int64)
    if width == 0:
        return None
    raw = np.ascontiguousarray(mat[:, pos + 1 : pos + 1 + width])
    if t in (0xCA, 0xCB):
        return raw.view(f">f{width}").ravel().astype(np.float64)
    kind = "i" if t >= 0xD0 else "u"
    v = raw.view(f">{kind}{width}").ravel()
    if kind == "u" and width == 8:
        v = np.minimum(v, np.uint64(2**63 - 1))  # too large for int64: the check refuses
    return v.astype(np.int64)


def _vector_check(chk: Callable[[Any], str | None], v: Any) -> Any:
    """Rows whose value passes the field's check `chk`, tested on the values in bulk: a
    `schema.Range` by its bounds, any other check on each distinct value."""
    import numpy as np

    if isinstance(chk, Range):
        return (v >= chk.lo) & (v <= chk.hi)
    uniq, inv = np.unique(v, return_inverse=True)
    ok_u = np.array([chk(x.item()) is None for x in uniq], dtype=bool)
    return ok_u[inv]


def _str_column(
    mat: Any, fld: tuple[int, int, int], chk: Callable[[Any], str | None] | None
) -> tuple[list[str], Any, Any]:
    """A string field of every row of a payload matrix: (its distinct values, each row's
    index into them, rows whose value is valid UTF-8 and passes the validator `chk`)."""
    import numpy as np

    pos, _t, width = fld
    raw = np.ascontiguousarray(mat[:, pos + 1 : pos + 1 + width])
    uniq, inv = np.unique(raw.view(f"V{width}").ravel(), return_inverse=True)
    names: list[str] = []
    good_u = np.zeros(len(uniq), dtype=bool)
    for k, u in enumerate(uniq.tolist()):
        try:
            name = bytes(u).decode("utf-8")
        except UnicodeDecodeError:
            name = ""
        else:
            good_u[k] = chk is None or chk(name) is None
        names.append(name)
    return names, inv.astype(np.int64), good_u[inv]


def decode_fixes(
    data: bytes, start: npt.NDArray[np.int64], end: npt.NDArray[np.int64]
) -> DecodedFixes:
    """Decode the fix payloads `data[start[i]:end[i]]` (numpy int64 offsets) at once.

    Returns a DecodedFixes (per rover, payload order) equal to calling `decode(p, Fix)` on
    each payload; rejected payloads come with their SchemaError."""
    import numpy as np

    from navtest.fixes import COLUMNS, FixArray

    n = len(start)
    buf = np.frombuffer(data, dtype=np.uint8)
    start = np.asarray(start, dtype=np.int64)
    end = np.asarray(end, dtype=np.int64)
    to_col = {"t_gnss_ns": "t_ns", **{c: c for c in COLUMNS if c != "t_ns"}}
    cols = {c: np.full(n, fill, dtype=dt) for c, (dt, fill) in COLUMNS.items()}
    t_pub = np.zeros(n, dtype=np.int64)
    by_rover: dict[str, list[Any]] = {}
    general: list[Any] = []
    remaining = np.arange(n)
    lengths = end - start
    for _template in range(64):  # more layouts than this at once: the rest one by one
        if not remaining.size:
            break
        i0 = int(remaining[0])
        tmpl = data[start[i0] : end[i0]]
        lay = _fix_layout(tmpl)
        if lay is None:
            general.append(remaining[:1])
            remaining = remaining[1:]
            continue
        length, flds, fixed = lay
        cand = remaining[lengths[remaining] == length]
        # rows of this length as a matrix: one strided view, one gather
        win = np.lib.stride_tricks.as_strided(
            buf, shape=(max(len(buf) - length + 1, 0), length), strides=(1, 1), writeable=False
        )
        mat = win[start[cand]]
        fx = np.asarray(fixed, dtype=np.int64)
        tb = np.frombuffer(tmpl, dtype=np.uint8)
        same = np.all(mat[:, fx] == tb[fx][None, :], axis=1)
        for pos, _t, width in flds.values():
            if width == -1:  # a fixint's type byte is its value: any byte below 0x80
                same &= mat[:, pos] <= 0x7F
        rows, mat = cand[same], mat[same]
        taken = np.zeros(n, dtype=bool)
        taken[rows] = True
        remaining = remaining[~taken[remaining]]
        ok = np.ones(len(rows), dtype=bool)
        vals: dict[str, Any] = {}
        for name, tp, _optional, chk, _d in Fix._SPEC:
            if name not in flds or tp is str:
                continue
            pos, t, width = flds[name]
            v = _fix_value_column(mat, pos, t, width)
            if v is None:
                continue
            if tp is float:
                v = v.astype(np.float64)  # an integer in a float field is that number
            if t == 0xCF:
                ok &= v < 2**63 - 1  # clamped above: the general path says why
            if v.dtype == np.float64:
                ok &= np.isfinite(v)
            if chk is not None:  # (the schema bounds every integer field to its column)
                ok &= _vector_check(chk, v)
            vals[name] = v
        rover_names: list[str] = []
        inv = np.zeros(len(rows), dtype=np.int64)
        for name, tp, _optional, chk, _d in Fix._SPEC:
            if tp is not str or flds[name][2] == 0:
                continue
            names_, codes, good = _str_column(mat, flds[name], chk)
            ok &= good
            if name == "rover":
                rover_names, inv = names_, codes
        general.append(rows[~ok])
        rows, inv = rows[ok], inv[ok]
        for name, v in vals.items():
            if name == "t_pub_ns":
                t_pub[rows] = v[ok]
            elif name in to_col:
                cols[to_col[name]][rows] = v[ok]
        for k in np.unique(inv).tolist():
            by_rover.setdefault(rover_names[k], []).append(rows[inv == k])
    general.append(remaining)
    rejects: list[tuple[int, SchemaError]] = []
    for i in np.concatenate(general).tolist():
        try:
            f = decode(data[start[i] : end[i]], Fix)
        except SchemaError as e:
            rejects.append((i, e))
            continue
        for name, col in to_col.items():
            v = getattr(f, name)
            if v is not None:
                cols[col][i] = v
        t_pub[i] = f.t_pub_ns
        by_rover.setdefault(f.rover, []).append(np.array([i], dtype=np.int64))
    fixes: dict[str, FixArray] = {}
    pubs: dict[str, npt.NDArray[np.int64]] = {}
    index: dict[str, npt.NDArray[np.int64]] = {}
    for rover, parts in by_rover.items():
        idx = np.sort(np.concatenate(parts))
        fixes[rover] = FixArray(**{c: a[idx] for c, a in cols.items()})
        pubs[rover] = t_pub[idx]
        index[rover] = idx
    rejects.sort(key=lambda r: r[0])
    return DecodedFixes(fixes, pubs, index, rejects)
