"""MRCLAM7 range calibration: fit on the first 300 s, check on the held-out rest.

Prints, for landmark and robot-robot sightings, the fitted ``(k0, k2)`` of
``r_measured = r * (1 + k0 + k2 * b**2)``, the range residual sd before and after, the same
fit over all 900 s, each robot's own k0 (with k2 fixed), and the calibrated residual sd by
range band on the held-out 600 s (what ``sigma_range_m + sigma_range_per_m * r`` must cover).

Run: ``.venv/bin/python bench/calibration.py [--fit-seconds 300]``.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
MRCLAM = (ROOT / ".." / "shared" / "datasets" / "mrclam7").resolve()


def main() -> None:
    from gateway.datasets import mrclam
    from gateway.datasets.calibration import calibrated_ranges, fit_range_model, sightings
    from gateway.estimator.config import mrclam_config

    ap = argparse.ArgumentParser()
    ap.add_argument("--fit-seconds", type=float, default=300.0)
    a = ap.parse_args()
    fit_data = mrclam.load(MRCLAM, duration=a.fit_seconds)
    all_data = mrclam.load(MRCLAM)
    cfg = mrclam_config()
    for of_robots, sensor in ((False, cfg.sensor), (True, cfg.robot_sensor or cfg.sensor)):
        kind = "robot-robot" if of_robots else "landmark"
        s_fit = sightings(fit_data, of_robots)
        fit = fit_range_model(s_fit)
        full = fit_range_model(sightings(all_data, of_robots))
        print(
            f"{kind}: first {a.fit_seconds:.0f} s k0 {fit.k0:+.4f} k2 {fit.k2:+.3f} "
            f"(n {fit.n}, {s_fit.outliers} outliers dropped); "
            f"all 900 s k0 {full.k0:+.4f} k2 {full.k2:+.3f}; "
            f"config k0 {sensor.range_scale_error:+.3f} k2 {sensor.range_scale_per_rad2:+.2f}"
        )
        s = sightings(all_data, of_robots)
        late = s.t > all_data.start_time + a.fit_seconds
        cal = calibrated_ranges(s, sensor)
        raw_res = (s.range_measured - s.range_true)[late]
        res = (cal - s.range_true)[late]
        print(
            f"  held-out residual sd {np.std(raw_res):.3f} m raw -> {np.std(res):.3f} m "
            f"calibrated (mean {np.mean(res):+.3f})"
        )
        bands = ((0, 2), (2, 3), (3, 4), (4, 5), (5, 9))
        rt = s.range_true[late]
        cells = []
        for lo, hi in bands:
            sel = (rt >= lo) & (rt < hi)
            if sel.sum() > 10:
                model = sensor.sigma_range_m + sensor.sigma_range_per_m * (lo + hi) / 2
                cells.append(f"{lo}-{hi} m {np.std(res[sel]):.3f} (model {model:.3f})")
        print("  by range: " + ", ".join(cells))
        per = []
        for rid in all_data.robots:
            sel = s.robot == rid
            r_, b_ = s.range_true[sel], s.bearing_measured[sel]
            dr = s.range_measured[sel] - r_ * (1 + sensor.range_scale_per_rad2 * b_**2)
            per.append(f"{rid}: {float(np.sum(dr * r_) / np.sum(r_ * r_)):+.3f}")
        print("  per-robot k0 (k2 fixed): " + ", ".join(per))


if __name__ == "__main__":
    main()
