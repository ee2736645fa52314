"""evo-style absolute pose error (translation part), vectorised.

Association follows `evo.core.sync.associate_trajectories` (nearest timestamp, default
max difference 0.01 s): the trajectory with fewer poses (the estimate on a tie) is walked, each
of its stamps is matched to the nearest stamp of the other within `max_diff` (the later one
only when strictly nearer, as evo's binary search does), stamps outside the other's range
+- max_diff are skipped, and the time offset is added to the estimate's stamps. Without
`align` the error is |p_est - p_ref| per associated pair (evo's APE translation_part); with it
the estimate is first mapped by the Umeyama least-squares SE(3) (Sim(3) with `correct_scale`)
onto the reference. Statistics as evo: rmse, mean, median, std (population), min, max, sse.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from navtest.errors import EvaluationError
from navtest.frame import LocalFrame, Origin

F64 = npt.NDArray[np.float64]
IDX = npt.NDArray[np.intp]


def match_nearest(
    short_t: F64, long_t: F64, max_diff: float, offset_long: float = 0.0
) -> tuple[IDX, IDX]:
    """Indices (into short_t, long_t) of pairs matched by nearest time, evo's rule."""
    lt = long_t + offset_long if offset_long != 0.0 else long_t
    order: IDX | None = None
    if lt.size > 1 and np.any(np.diff(lt) < 0):
        # evo falls back to a linear search here; sorting first finds the same nearest stamps
        order = np.argsort(lt, kind="stable")
        lt = lt[order]
    if lt.size == 0 or short_t.size == 0:
        return np.empty(0, dtype=np.intp), np.empty(0, dtype=np.intp)
    inside = (short_t >= lt[0] - max_diff) & (short_t <= lt[-1] + max_diff)
    si = np.flatnonzero(inside)
    st = short_t[si]
    idx = np.minimum(np.searchsorted(lt, st, side="right"), lt.size - 1)
    diff_ub = lt[idx] - st
    has_lb = idx > 0
    diff_lb = np.where(has_lb, st - lt[np.maximum(idx - 1, 0)], np.inf)
    take_ub = (diff_ub <= max_diff) & (diff_ub < diff_lb)
    take_lb = ~take_ub & (diff_lb <= max_diff) & (diff_lb <= diff_ub)
    ok = take_ub | take_lb
    best = np.where(take_ub, idx, idx - 1)[ok]
    if order is not None:
        best = order[best]
    return si[ok].astype(np.intp), best.astype(np.intp)


def associate(
    ref_t: F64, est_t: F64, max_diff: float = 0.01, offset_est: float = 0.0
) -> tuple[IDX, IDX]:
    """(ref indices, est indices) of associated poses, exactly as evo's nearest_time sync."""
    est_longer = est_t.size > ref_t.size
    if est_longer:
        i_ref, i_est = match_nearest(ref_t, est_t, max_diff, offset_est)
    else:
        i_est, i_ref = match_nearest(est_t, ref_t, max_diff, -offset_est)
    return i_ref, i_est


def umeyama(x: F64, y: F64, with_scale: bool = False) -> tuple[F64, F64, float]:
    """Least-squares (R, t, c) with y ~ c R x + t for point sets x, y of shape (n, 3)."""
    n = x.shape[0]
    mx, my = x.mean(axis=0), y.mean(axis=0)
    xc, yc = x - mx, y - my
    sigma_x = float(np.sum(xc * xc)) / n
    cov = yc.T @ xc / n
    u, d, vt = np.linalg.svd(cov)
    if np.count_nonzero(d > np.finfo(d.dtype).eps) < 2:
        raise EvaluationError("degenerate point set: Umeyama alignment is not possible")
    s = np.eye(3)
    if np.linalg.det(u) * np.linalg.det(vt) < 0.0:
        s[2, 2] = -1.0
    r = u @ s @ vt
    c = float(np.trace(np.diag(d) @ s)) / sigma_x if with_scale else 1.0
    t = my - c * (r @ mx)
    return r, t, c


def ape_translation(
    ref_t: F64,
    ref_xyz: F64,
    est_t: F64,
    est_xyz: F64,
    *,
    max_diff_s: float = 0.01,
    offset_s: float = 0.0,
    align: bool = False,
    correct_scale: bool = False,
) -> dict[str, Any]:
    """APE of the translation part (m): {"stats": {...}, "pairs", "alignment"}."""
    i_ref, i_est = associate(ref_t, est_t, max_diff_s, offset_s)
    if i_ref.size == 0:
        raise EvaluationError(
            f"no matching timestamps between reference and estimate with max. time diff "
            f"{max_diff_s} s and offset {offset_s} s"
        )
    p_ref = ref_xyz[i_ref]
    p_est = est_xyz[i_est]
    out: dict[str, Any] = {
        "pairs": int(i_ref.size),
        "ref_poses": int(ref_t.size),
        "est_poses": int(est_t.size),
    }
    if align or correct_scale:
        r, t, c = umeyama(p_est, p_ref, with_scale=correct_scale)
        p_est = c * (p_est @ r.T) + t
        out["alignment"] = {"rotation": r.tolist(), "translation_m": t.tolist(), "scale": c}
    d = p_est - p_ref
    err = np.sqrt(np.einsum("ij,ij->i", d, d))
    out["stats"] = error_stats(err)
    return out


def error_stats(err: F64) -> dict[str, float]:
    """evo's statistics of an error vector (std is the population std)."""
    sq = err * err
    return {
        "rmse": math.sqrt(float(np.mean(sq))),
        "mean": float(np.mean(err)),
        "median": float(np.median(err)),
        "std": float(np.std(err)),
        "min": float(np.min(err)),
        "max": float(np.max(err)),
        "sse": float(np.sum(sq)),
    }


def ape_files(
    ref_path: Path,
    est_path: Path,
    *,
    latlon: bool | None = None,
    align: bool = False,
    correct_scale: bool = False,
    max_diff_s: float = 0.01,
    offset_s: float = 0.0,
) -> dict[str, Any]:
    """APE of two TUM files; lat/lon files are converted to ENU about the reference's first
    point (pyproj topocentric)."""
    from navtest.logio.tum import read_tum

    ref = read_tum(ref_path, latlon=latlon)
    est = read_tum(est_path, latlon=latlon)
    if len(ref) == 0 or len(est) == 0:
        raise EvaluationError(f"{ref_path if len(ref) == 0 else est_path}: no poses to evaluate")
    if ref.latlon != est.latlon:
        raise EvaluationError(
            f"{ref_path} and {est_path}: one holds lat/lon, the other metres; give both alike"
        )
    rx, ex = ref.xyz_m, est.xyz_m
    frame_note = None
    if ref.latlon:
        o = Origin(float(rx[0, 0]), float(rx[0, 1]), float(rx[0, 2]))
        fr = LocalFrame(o)
        rx = np.column_stack(fr.to_enu(rx[:, 0], rx[:, 1], rx[:, 2]))
        ex = np.column_stack(fr.to_enu(ex[:, 0], ex[:, 1], ex[:, 2]))
        frame_note = {"lat_deg": o.lat_deg, "lon_deg": o.lon_deg, "h_m": o.h_m}
    res = ape_translation(
        ref.t_s,
        rx,
        est.t_s,
        ex,
        max_diff_s=max_diff_s,
        offset_s=offset_s,
        align=align,
        correct_scale=correct_scale,
    )
    res["ref"] = str(ref_path)
    res["est"] = str(est_path)
    res["pose_relation"] = "translation part (m)"
    res["aligned"] = bool(align or correct_scale)
    if frame_note is not None:
        res["enu_origin"] = frame_note
    return res


def format_stats(result: dict[str, Any]) -> str:
    """evo-like text block of the statistics."""
    lines = [
        f"APE w.r.t. translation part (m), {result.get('pairs')} pairs"
        + (" (aligned)" if result.get("aligned") else " (not aligned)")
    ]
    for k in ("max", "mean", "median", "min", "rmse", "sse", "std"):
        lines.append(f"{k:>10}\t{result['stats'][k]:.6f}")
    return "\n".join(lines)
