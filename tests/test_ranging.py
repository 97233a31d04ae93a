"""RSSI path-loss model and the CC2530 LQI mapping."""

import numpy as np
import pytest

from gateway.estimator.ranging import PathLoss, fit_path_loss, lqi_to_rssi_dbm, rssi_dbm_to_lqi


def test_path_loss_inverts_and_fits() -> None:
    pl = PathLoss(p0_dbm=-40.0, exponent=3.0, sigma_db=6.0)
    assert pl.range_from_rssi(pl.rssi_at(7.5)) == pytest.approx(7.5)
    assert pl.rssi_at(10.0) == pytest.approx(-70.0)
    assert pl.sigma_ln == pytest.approx(6.0 * np.log(10) / 30.0)
    rng = np.random.default_rng(1)
    d = rng.uniform(0.5, 20.0, 4000)
    fit = fit_path_loss(d, pl.sample_rssi(d, rng))
    assert fit.p0_dbm == pytest.approx(-40.0, abs=0.5)
    assert fit.exponent == pytest.approx(3.0, abs=0.05)
    assert fit.sigma_db == pytest.approx(6.0, abs=0.3)
    # The error of an RSSI range is a factor: log-normal, as the model says.
    ratio = np.log(pl.range_from_rssi(pl.sample_rssi(np.full(4000, 5.0), rng)) / 5.0)
    assert np.std(ratio) == pytest.approx(pl.sigma_ln, rel=0.05)


def test_fit_refuses_one_distance() -> None:
    with pytest.raises(ValueError, match="distinct distances"):
        fit_path_loss(np.full(5, 2.0), np.full(5, -50.0))


def test_lqi_mapping_round_trips() -> None:
    assert lqi_to_rssi_dbm(0) == pytest.approx(-87.0)
    assert lqi_to_rssi_dbm(255) == pytest.approx(10.0)
    for lqi in (1, 50, 128, 254):
        assert rssi_dbm_to_lqi(lqi_to_rssi_dbm(lqi) + 1e-9) == lqi
