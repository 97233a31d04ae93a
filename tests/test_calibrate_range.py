"""zigloc calibrate --dataset (range-only bias and scale) and zigloc eval librsf --config."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from gateway.cli.offline import eval_config
from gateway.tools.calibrate_range import fit_ranges

LAB = Path("../shared/datasets/labyrinth-uwb")
INPUT = str(LAB / "Indoor_UWB_Input.txt")


def zigloc(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "gateway", *args], capture_output=True,
                          text=True, timeout=300)  # fmt: skip


def test_fit_recovers_scale_and_bias_and_drops_outliers() -> None:
    rng = np.random.default_rng(0)
    true = rng.uniform(0.5, 8.0, 2000)
    meas = 1.04 * true + 0.12 + rng.normal(0, 0.05, true.size)
    meas[::50] += 3.0  # non-line-of-sight
    fit = fit_ranges(meas, true)
    assert fit.scale_error == pytest.approx(0.04, abs=0.005)
    assert fit.bias_m == pytest.approx(0.12, abs=0.01)
    assert fit.outliers == 40 and fit.sigma_range_m == pytest.approx(0.05, abs=0.015)


def test_calibrate_labyrinth_then_eval_applies_it(tmp_path: Path) -> None:
    out = tmp_path / "fit.toml"
    p = zigloc("calibrate", "--dataset", "librsf", INPUT, "--use-truth", "--json",
               "--write", str(out))  # fmt: skip
    assert p.returncode == 0, p.stderr
    fit = json.loads(p.stdout)["range_sensor"]
    # The notes' line fit against the 2-D truth: measured = 1.037 true + 0.049 m.
    assert fit["range_scale_error"] == pytest.approx(0.037, abs=0.005)
    assert fit["range_bias_m"] == pytest.approx(0.049, abs=0.01)
    cfg = eval_config(str(out), None, "librsf")
    assert cfg.range_sensor.range_bias_m == fit["range_bias_m"]
    p = zigloc("eval", "librsf", INPUT, "--known-map", "--estimator", "ekf-slam", "--config",
               str(out), "--duration", "15", "--json")  # fmt: skip
    assert p.returncode == 0, p.stderr
    res = json.loads(p.stdout)
    assert res["robots"]["1"]["samples"] > 20 and res["rmse_position_m"] < 1.0


def test_eval_names_a_bad_line(tmp_path: Path) -> None:
    bad = tmp_path / "x_Input.txt"
    lines = Path(INPUT).read_text().splitlines()
    lines[9] = "range2 1.0 -3 0.01 0 0 105 0"
    bad.write_text("\n".join(lines) + "\n")
    p = zigloc("eval", "librsf", str(bad), "--ground-truth", str(LAB / "Indoor_UWB_GT.txt"))
    assert p.returncode == 2 and f"{bad}:10: range2: negative range" in p.stderr
