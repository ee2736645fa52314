"""The trial's local East-North-Up frame, via a pyproj topocentric pipeline on WGS84."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt
from pyproj import Transformer

F64 = npt.NDArray[np.float64]


@dataclass(frozen=True)
class Origin:
    """WGS84 geodetic origin of the ENU frame."""

    lat_deg: float
    lon_deg: float
    h_m: float = 0.0


def _pipeline(o: Origin) -> str:
    return (
        "+proj=pipeline +step +proj=unitconvert +xy_in=deg +xy_out=rad "
        "+step +proj=cart +ellps=WGS84 "
        f"+step +proj=topocentric +ellps=WGS84 +lat_0={o.lat_deg!r} +lon_0={o.lon_deg!r} +h_0={o.h_m!r}"
    )


@dataclass(frozen=True)
class LocalFrame:
    """Converts WGS84 (lat, lon, ellipsoidal h) to ENU metres about `origin` and back."""

    origin: Origin
    _fwd: Transformer = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "_fwd", Transformer.from_pipeline(_pipeline(self.origin)))

    def to_enu(
        self, lat_deg: npt.ArrayLike, lon_deg: npt.ArrayLike, h_m: npt.ArrayLike | None = None
    ) -> tuple[F64, F64, F64]:
        """(east_m, north_m, up_m) of geodetic points; a missing height is taken as the origin's."""
        lat = np.asarray(lat_deg, dtype=np.float64)
        lon = np.asarray(lon_deg, dtype=np.float64)
        h = np.full_like(lat, self.origin.h_m) if h_m is None else np.asarray(h_m, dtype=np.float64)
        h = np.where(np.isfinite(h), h, self.origin.h_m)
        e, n, u = self._fwd.transform(lon, lat, h)
        return (
            np.asarray(e, dtype=np.float64),
            np.asarray(n, dtype=np.float64),
            np.asarray(u, dtype=np.float64),
        )

    def to_geodetic(
        self, east_m: npt.ArrayLike, north_m: npt.ArrayLike, up_m: npt.ArrayLike | None = None
    ) -> tuple[F64, F64, F64]:
        """(lat_deg, lon_deg, h_m) of ENU points (up defaults to 0)."""
        e = np.asarray(east_m, dtype=np.float64)
        n = np.asarray(north_m, dtype=np.float64)
        u = np.zeros_like(e) if up_m is None else np.asarray(up_m, dtype=np.float64)
        lon, lat, h = self._fwd.transform(e, n, u, direction="INVERSE")
        return (
            np.asarray(lat, dtype=np.float64),
            np.asarray(lon, dtype=np.float64),
            np.asarray(h, dtype=np.float64),
        )
