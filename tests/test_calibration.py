"""Range calibration: the estimator inverts the sensor model; the MRCLAM fit backs the config."""

from __future__ import annotations

import numpy as np
import pytest
from pydantic import ValidationError

from gateway.datasets import mrclam
from gateway.datasets.calibration import Sightings, calibrated_ranges, fit_range_model, sightings
from gateway.estimator.base import Obs, obs_arrays
from gateway.estimator.config import SensorNoise, mrclam_config
from tests.conftest import MRCLAM


def test_obs_arrays_invert_the_range_model_and_take_sigma_at_the_calibrated_range() -> None:
    sensor = SensorNoise(
        range_bias_m=0.01,
        range_scale_error=0.03,
        range_scale_per_rad2=-0.45,
        range_calibration_max_bearing_rad=0.6,
        sigma_range_m=0.02,
        sigma_range_per_m=0.01,
    )
    true_r = np.array([1.0, 3.0, 5.0])
    bearing = np.array([0.0, 0.3, -0.5])
    measured = true_r * (1 + 0.03 - 0.45 * bearing**2) + 0.01
    pairs = enumerate(zip(measured, bearing, strict=True))
    obs = [Obs(6 + i, False, float(r), float(b)) for i, (r, b) in pairs]
    z, r11, _ = obs_arrays(obs, sensor)
    np.testing.assert_allclose(z[:, 0], true_r, rtol=1e-12)
    np.testing.assert_array_equal(z[:, 1], bearing)
    np.testing.assert_allclose(np.sqrt(r11), 0.02 + 0.01 * true_r)
    assert obs_arrays([Obs(6, False, 0.005, 0.0)], sensor)[0][0, 0] == 0.0  # bias > range
    plain = obs_arrays(obs, SensorNoise())[0]  # defaults: no calibration at all
    np.testing.assert_array_equal(plain[:, 0], measured)


def test_calibration_holds_at_its_bearing_limit_and_refuses_a_scale_that_collapses() -> None:
    sensor = mrclam_config().sensor  # fitted within the camera's +-0.6 rad field of view
    behind = [Obs(6, False, 3.0, 2.5), Obs(6, False, 3.0, -3.1), Obs(6, False, 3.0, 0.6)]
    z = obs_arrays(behind, sensor)[0]  # a 360-degree sensor on the same profile
    assert np.all(z[:, 0] > 0) and np.allclose(z[:, 0], z[2, 0])
    with pytest.raises(ValidationError, match="range_calibration_max_bearing_rad"):
        SensorNoise(range_scale_per_rad2=-0.45)  # k2 with the default limit of pi/2
    SensorNoise(range_scale_per_rad2=-0.45, range_calibration_max_bearing_rad=0.6)


def test_fit_recovers_a_known_range_model_from_noisy_sightings() -> None:
    rng = np.random.default_rng(1)
    n = 4000
    r = rng.uniform(1, 6, n)
    b = rng.uniform(-0.55, 0.55, n)
    rm = r * (1 + 0.04 - 0.5 * b**2) + rng.normal(0, 0.03, n)
    s = Sightings(np.zeros(n), np.ones(n), rm, b, r, b, 0)
    fit = fit_range_model(s)
    assert abs(fit.k0 - 0.04) < 0.003 and abs(fit.k2 + 0.5) < 0.02
    assert fit.residual_sd_after_m < 0.035 < fit.residual_sd_before_m
    fitted = SensorNoise(
        range_scale_error=fit.k0, range_scale_per_rad2=fit.k2, range_calibration_max_bearing_rad=0.6
    )
    assert np.std(calibrated_ranges(s, fitted) - r) < 0.035


def test_mrclam_config_is_the_fit_over_the_first_300_s_and_holds_on_the_rest() -> None:
    cfg = mrclam_config()
    early = mrclam.load(MRCLAM, duration=300.0)
    full = mrclam.load(MRCLAM)
    for of_robots, sensor in ((False, cfg.sensor), (True, cfg.robot_sensor)):
        assert sensor is not None
        fit = fit_range_model(sightings(early, of_robots))
        assert abs(fit.k0 - sensor.range_scale_error) < 0.001
        assert abs(fit.k2 - sensor.range_scale_per_rad2) < 0.005
        s = sightings(full, of_robots)
        late = s.t > full.start_time + 300.0
        raw = np.std((s.range_measured - s.range_true)[late])
        cal = calibrated_ranges(s, sensor)
        held_out = np.std((cal - s.range_true)[late])
        assert held_out < 0.4 * raw  # the held-out 600 s: 0.169 -> 0.061 m, 0.111 -> 0.040 m


def test_an_mrclam_format_directory_with_three_robots_evaluates(tmp_path) -> None:
    """Robots are the subjects with robot files, landmarks the surveyed rest (issue 12)."""
    import shutil

    from gateway.tools.evaluate import run_mrclam
    from gateway.worlds.world import parse_world

    for f in ["Barcodes.dat", "Landmark_Groundtruth.dat"] + [
        f"Robot{r}_{k}.dat" for r in (1, 2, 3) for k in ("Odometry", "Measurement", "Groundtruth")
    ]:
        shutil.copy(MRCLAM / f, tmp_path / f)
    data = mrclam.load(tmp_path, duration=30)
    assert set(data.robots) == data.robot_subjects == {1, 2, 3} and len(data.landmarks) == 15
    res = run_mrclam(tmp_path, "ekf-slam", duration=30)
    assert set(map(int, res["robots"])) == {1, 2, 3} and res["rmse_position_m"] < 0.5
    world = parse_world(f"mrclam:{tmp_path}", duration=10)
    assert sorted(world.robots) == [1, 2, 3]
    with pytest.raises(FileNotFoundError, match="no robot 4"):
        mrclam.load(tmp_path, robots=[4])
