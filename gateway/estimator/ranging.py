"""RSSI ranging: the log-distance path-loss model (Rappaport), for sites with only ZigBee radios.

``RSSI(d) = P0 - 10 n log10(d / d0) + X``, ``X ~ N(0, sigma_db^2)``: ``P0`` the received power
(dBm) at the reference distance ``d0`` (1 m), ``n`` the path-loss exponent (2 in free space,
2-4 indoors), ``sigma_db`` the shadowing. Inverting it, a measured RSSI gives the range
``d_hat = d0 10^((P0 - RSSI) / (10 n))`` (the median of the true distance's likelihood), and
``ln d_hat ~ N(ln d, sigma_ln^2)`` with ``sigma_ln = sigma_db ln(10) / (10 n)``: the error is a
*factor*, so it grows with the range (6 dB and n = 3: 1 sigma is x1.58 either way). The
estimators therefore weigh an RSSI-derived range in log space (``ln z - ln |p - l|``), which
is the path-loss model's own likelihood, not a Gaussian in metres.

CC2530 (TI Z-Stack): the radio's RSSI register reads ``dBm + 73`` (``HAL_MAC_RSSI_OFFSET``),
and the link quality ZNP reports in ``AF_INCOMING_MSG`` is the energy detect scaled to 0-255
over -87 ... +10 dBm; :func:`lqi_to_rssi_dbm` inverts it (an LQI of 0 means "-87 dBm or
weaker", a censored value). Units: metres, dBm, dB.
"""

from __future__ import annotations

import math

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

LN10 = math.log(10.0)
LQI_FLOOR_DBM = -87.0  # CC2530 mac_radio_defs.h: sensitivity -97 dBm + 10
LQI_CEILING_DBM = 10.0  # saturation
CC2530_RSSI_OFFSET_DB = 73.0


class PathLoss(BaseModel):
    """A node's log-distance path-loss model (fit it per site with :func:`fit_path_loss`)."""

    model_config = ConfigDict(extra="forbid")
    p0_dbm: float = Field(-45.0, ge=-120, le=20, description="RSSI at d0, dBm")
    exponent: float = Field(2.5, gt=0.5, le=8, description="path-loss exponent n")
    sigma_db: float = Field(4.0, gt=0, le=30, description="shadowing sigma, dB")
    d0_m: float = Field(1.0, gt=0, description="reference distance, m")

    def rssi_at(self, d: float | np.ndarray) -> float | np.ndarray:
        """Expected RSSI (dBm) at distance ``d`` (m, clamped at 1 cm)."""
        return self.p0_dbm - 10.0 * self.exponent * np.log10(np.maximum(d, 0.01) / self.d0_m)

    def range_from_rssi(self, rssi_dbm: float | np.ndarray) -> float | np.ndarray:
        """The range (m) a measured RSSI (dBm) stands for: the model inverted (the median)."""
        return self.d0_m * 10.0 ** ((self.p0_dbm - np.asarray(rssi_dbm)) / (10.0 * self.exponent))

    @property
    def sigma_ln(self) -> float:
        """Standard deviation of ``ln(d_hat / d)`` (dimensionless)."""
        return self.sigma_db * LN10 / (10.0 * self.exponent)

    def range_sigma_m(self, d: float | np.ndarray) -> float | np.ndarray:
        """1-sigma of an RSSI-derived range at distance ``d`` (m), linearised: ``d sigma_ln``."""
        return np.asarray(d) * self.sigma_ln

    def sample_rssi(self, d: np.ndarray | float, rng: np.random.Generator) -> np.ndarray:
        """Simulated RSSI readings (dBm) at distances ``d`` (m)."""
        d = np.asarray(d, float)
        return np.asarray(self.rssi_at(d)) + rng.normal(0.0, self.sigma_db, d.shape)


def fit_path_loss(d: np.ndarray, rssi_dbm: np.ndarray, d0_m: float = 1.0) -> PathLoss:
    """Least-squares ``P0``, ``n`` and ``sigma_db`` from surveyed distances ``d`` (m) and the
    RSSI (dBm) measured there (at least 3 readings at 2 or more distinct distances)."""
    d = np.asarray(d, float)
    rssi_dbm = np.asarray(rssi_dbm, float)
    if len(d) < 3 or np.ptp(np.log10(d)) < 1e-6:
        raise ValueError("path-loss fit needs >= 3 readings at 2 or more distinct distances")
    A = np.column_stack([np.ones_like(d), -10.0 * np.log10(d / d0_m)])
    (p0, n), *_ = np.linalg.lstsq(A, rssi_dbm, rcond=None)
    res = rssi_dbm - A @ np.array([p0, n])
    sigma = float(np.sqrt(np.sum(res * res) / max(len(d) - 2, 1)))
    return PathLoss(p0_dbm=float(p0), exponent=float(n), sigma_db=max(sigma, 0.1), d0_m=d0_m)


def lqi_to_rssi_dbm(lqi: int | np.ndarray) -> float | np.ndarray:
    """CC2530 link quality (0-255, ZNP ``AF_INCOMING_MSG``) to RSSI in dBm (-87 ... +10)."""
    lqi = np.clip(np.asarray(lqi, float), 0, 255)
    return LQI_FLOOR_DBM + lqi * (LQI_CEILING_DBM - LQI_FLOOR_DBM) / 255.0


def rssi_dbm_to_lqi(rssi_dbm: float | np.ndarray) -> int | np.ndarray:
    """The inverse of :func:`lqi_to_rssi_dbm` as the CC2530 computes it (clamped, truncated)."""
    r = np.clip(np.asarray(rssi_dbm, float), LQI_FLOOR_DBM, LQI_CEILING_DBM)
    return np.floor(255.0 * (r - LQI_FLOOR_DBM) / (LQI_CEILING_DBM - LQI_FLOOR_DBM)).astype(int)
