"""The simulated base receiver: a ByteSource that emits the RTCM3 byte stream a surveyed-in
dual-frequency base would send, so the base station runs the same framing and publishing code
as with a real receiver.

Every second (on the UTC second, like a receiver): MSM4 or MSM7 for GPS, GLONASS, Galileo and
BeiDou (multiple-message bit set on all but the last), 1005 with the antenna position every
`arp_period_s`, and 1230 (GLONASS biases) on the same cadence.
"""

from __future__ import annotations

import math

from base_station.rtcmgen import Sky, geodetic_to_ecef, msg_1005, msg_1230, msg_msm
from navtest.frame import Origin
from navtest.pacing import Pacer
from navtest.sources import ByteSource

GPS_EPOCH_UNIX_S = 315_964_800
GPS_LEAP_S = 18  # GPS - UTC since 2017


def gps_tow_ms(unix_s: float) -> int:
    """GPS time of week (ms) of a Unix time."""
    return round((unix_s - GPS_EPOCH_UNIX_S + GPS_LEAP_S) * 1000.0) % 604_800_000


def glonass_tod_ms(unix_s: float) -> int:
    """GLONASS time of day (ms, Moscow time UTC+3) of a Unix time."""
    return round((unix_s + 3 * 3600) * 1000.0) % 86_400_000


class SimBaseSource(ByteSource):
    """Real RTCM3 at 1 Hz (or `rate_hz`) for an antenna at `antenna`."""

    kind = "sim"

    def __init__(
        self,
        antenna: Origin,
        *,
        station_id: int = 0,
        msm: int = 4,
        rate_hz: float = 1.0,
        arp_period_s: float = 5.0,
        constellations: tuple[str, ...] = ("GPS", "GLO", "GAL", "BDS"),
    ) -> None:
        super().__init__(f"sim:MSM{msm}@{rate_hz:g}Hz")
        if msm not in (4, 7):
            raise ValueError(f"MSM{msm}: expected 4 or 7")
        self.antenna = antenna
        self.station_id = station_id
        self.msm = msm
        self.period_s = 1.0 / rate_hz
        self.arp_period_s = arp_period_s
        self.constellations = constellations
        self._ecef = geodetic_to_ecef(antenna)
        self._sky = Sky(seed=station_id + 7)
        # epochs on the UTC grid, as a receiver does; after a stall the missed ones are
        # skipped, not burst (the first epoch carries 1005 and 1230)
        self._pace = Pacer(self.period_s, max_behind_s=0.0)
        self._last_arp = -math.inf
        self.epochs = 0

    def _connect(self) -> None:
        self._pace.restart()

    def epoch_bytes(self, t_unix_s: float) -> bytes:
        """The frames of one epoch at Unix time t (1005/1230 when due, then the MSMs)."""
        self._sky.at(t_unix_s)
        out = bytearray()
        if t_unix_s - self._last_arp >= self.arp_period_s - 1e-6:
            out += msg_1005(self.station_id, self._ecef)
            if "GLO" in self.constellations:
                out += msg_1230(self.station_id, (0.0, 0.0, 0.0, 0.0))
            self._last_arp = t_unix_s
        for i, gnss in enumerate(self.constellations):
            epoch = glonass_tod_ms(t_unix_s) if gnss == "GLO" else gps_tow_ms(t_unix_s)
            if gnss == "BDS":
                epoch = (epoch - 14_000) % 604_800_000  # BDT = GPST - 14 s
            out += msg_msm(
                gnss,
                self.msm,
                self.station_id,
                epoch,
                self._sky.sats[gnss],
                more_follow=i < len(self.constellations) - 1,
            )
        self.epochs += 1
        return bytes(out)

    def _read_raw(self, timeout_s: float) -> bytes:
        t = self._pace.wait(timeout_s)
        return b"" if t is None else self.epoch_bytes(t)

    def _write_raw(self, data: bytes) -> int:
        return len(data)

    def _disconnect(self) -> None:
        pass
