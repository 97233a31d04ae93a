"""The 95 % band of a mean NEES over a correlated series (``gateway.estimator.metrics``): it
holds a consistent estimate's mean 95 % of the time at the correlations of a robot's served
pose sampled at 2 Hz, and still rejects a gross over-confidence."""

from __future__ import annotations

import numpy as np
import pytest

from gateway.estimator.metrics import (
    chi2_quantile,
    family_level,
    nees_band,
    nees_effective_samples,
)


@pytest.mark.parametrize(
    ("p", "dof", "table"),
    [(0.025, 2, 0.050636), (0.975, 2, 7.377759), (0.025, 4, 0.484419), (0.95, 3, 7.814728),
     (0.975, 10, 20.483177), (0.025, 100, 74.221927)],
)  # fmt: skip
def test_chi2_quantile_matches_the_tables(p: float, dof: int, table: float) -> None:
    assert chi2_quantile(p, dof) == pytest.approx(table, rel=1e-5)


def ar1_errors(phi: float, n: int, reps: int, seed: int = 0) -> np.ndarray:
    """``reps`` series of ``n`` 2-D errors of a consistent estimate (unit covariance), each
    component an AR(1) with coefficient ``phi``: (reps, n, 2)."""
    rng = np.random.default_rng(seed)
    e = rng.standard_normal((reps, n + 100, 2))
    z = np.empty_like(e)
    z[:, 0] = e[:, 0]
    for t in range(1, n + 100):
        z[:, t] = phi * z[:, t - 1] + np.sqrt(1 - phi * phi) * e[:, t]
    return z[:, 100:]


def inside(z: np.ndarray) -> bool:
    nees = (z * z).sum(1)
    lo, hi = nees_band(nees_effective_samples(z), 2)
    return bool(lo <= nees.mean() <= hi)


@pytest.mark.parametrize("phi", [0.0, 0.9])
def test_the_band_holds_a_consistent_estimate_95_percent_of_the_time(phi: float) -> None:
    """56 samples (30 s at 2 Hz, as ``bench/faults.py`` takes after the faults); at phi 0.9
    (about 6 independent samples) the band from the series' own mean held 84 %."""
    zs = ar1_errors(phi, 56, 600)
    coverage = np.mean([inside(z) for z in zs])
    assert 0.92 <= coverage <= 0.985, coverage


def test_the_band_rejects_a_sigma_half_the_error() -> None:
    zs = 2.0 * ar1_errors(0.5, 56, 200, seed=1)  # served sigma half the error: NEES mean 8
    assert np.mean([inside(z) for z in zs]) < 0.05


def test_independent_errors_are_worth_about_their_number() -> None:
    z = np.random.default_rng(3).standard_normal((400, 3))
    assert 300 < nees_effective_samples(z) <= 400


def fleet_errors(phi: float, fleets: int, robots: int = 5, seed: int = 4) -> np.ndarray:
    """``fleets`` x ``robots`` series of 56 3-D errors of a consistent estimate (unit
    covariance, each component AR(1) with ``phi``): (fleets, robots, 56, 3)."""
    rng = np.random.default_rng(seed)
    e = rng.standard_normal((fleets, robots, 156, 3))
    z = np.empty_like(e)
    z[:, :, 0] = e[:, :, 0]
    for t in range(1, 156):
        z[:, :, t] = phi * z[:, :, t - 1] + np.sqrt(1 - phi * phi) * e[:, :, t]
    return z[:, :, 100:]


def fleet_inside(fleet: np.ndarray, level: float) -> bool:
    """Every robot's mean NEES2 (x-y) and NEES3 inside its band at ``level``."""
    for z in fleet:
        for zz, dof in ((z[:, :2], 2), (z, 3)):
            lo, hi = nees_band(nees_effective_samples(zz), dof, level)
            if not lo <= (zz * zz).sum(1).mean() <= hi:
                return False
    return True


def test_the_family_level_makes_a_consistent_fleet_pass_95_percent_of_the_time() -> None:
    """Five consistent robots, NEES2 and NEES3 each (``bench/faults.py``'s verdicts): all ten
    95 % bands hold together in far fewer than 95 % of fleets; the Sidak level's bands hold
    about 95 % (a little more: one robot's NEES2 and NEES3 are positively dependent), and
    still reject a fleet whose served sigma is half its error."""
    assert family_level(0.95, 10) == pytest.approx(0.994884, rel=1e-5)
    fleets = fleet_errors(0.5, 300)
    plain = np.mean([fleet_inside(f, 0.95) for f in fleets])
    family = np.mean([fleet_inside(f, family_level(0.95, 10)) for f in fleets])
    assert plain < 0.85, plain
    assert 0.93 <= family <= 0.995, family
    over = np.mean([fleet_inside(2.0 * f, family_level(0.95, 10)) for f in fleets[:100]])
    assert over < 0.05, over
