"""Robots without start poses (no motion capture): joining by search, the surveyed map, frames,
reboots and kidnapping; offline through ``eval`` and through the radio."""

from __future__ import annotations

import json
import subprocess
import sys
import time

import numpy as np
import pytest

from gateway.datasets import mrclam
from gateway.datasets.survey import SurveyError, format_survey, parse_survey
from gateway.estimator.base import Obs
from gateway.estimator.config import FilterConfig
from gateway.estimator.events import Observations
from gateway.estimator.metrics import rigid_fit
from gateway.estimator.stream import StreamingEstimator
from gateway.tools.evaluate import public, run_mrclam
from gateway.worlds.silence import Silence
from tests.conftest import MRCLAM, ROOT, Rig, control, wait_for, watch_until_drained

LANDMARKS = {10: (0.0, 0.0), 11: (4.0, 0.0), 12: (0.0, 3.0), 13: (4.0, 3.0)}


def _observe(pose: np.ndarray, lms: dict[int, tuple[float, float]], rng) -> list[Obs]:
    out = []
    for lid, (x, y) in lms.items():
        dx, dy = x - pose[0], y - pose[1]
        b = np.arctan2(dy, dx) - pose[2]
        out.append(
            Obs(lid, False, float(np.hypot(dx, dy) + rng.normal(0, 0.02)),
                float((b + np.pi) % (2 * np.pi) - np.pi + rng.normal(0, 0.01)))
        )  # fmt: skip
    return out


def _drive(est: StreamingEstimator, rid: int, start: np.ndarray, t0: float, seconds: float,
           lms: dict[int, tuple[float, float]], rng) -> np.ndarray:  # fmt: skip
    """Drive ``rid`` on a gentle arc from ``start``; observe ``lms`` at 2 Hz; return the end."""
    x = start.astype(float).copy()
    v, w, dt = 0.2, 0.1, 0.1
    for k in range(int(seconds / dt)):
        t = t0 + k * dt
        est.odometry(rid, t, v, w)
        if k % 5 == 0:
            est.observe(rid, t, _observe(x, lms, rng))
        x[0] += v * dt * np.cos(x[2] + w * dt / 2)
        x[1] += v * dt * np.sin(x[2] + w * dt / 2)
        x[2] += w * dt
    return x


@pytest.mark.parametrize("estimator", ["pso-fastslam", "fastslam", "ekf-slam"])
def test_a_robot_without_a_start_pose_is_held_then_joins_at_the_right_pose(estimator) -> None:
    rng = np.random.default_rng(1)
    sensor = {"sigma_range_m": 0.02, "sigma_bearing_rad": 0.01}
    cfg = FilterConfig(particles=50, sensor=sensor)
    est = StreamingEstimator(cfg, estimator)
    est.set_surveyed_map({k: (np.array(v), np.eye(2) * 1e-4) for k, v in LANDMARKS.items()})
    start = np.array([1.0, 1.2, 0.7])
    est.add_robot(1, 0.0, None)
    assert est.has_robot(1) and est.estimate() == {}  # held, never a guess at the origin
    end = _drive(est, 1, start, 0.0, 10.0, LANDMARKS, rng)
    est.flush()
    e = est.estimate()[1]
    assert np.hypot(*(e.mean[:2] - end[:2])) < 0.1
    assert abs((e.mean[2] - end[2] + np.pi) % (2 * np.pi) - np.pi) < 0.05
    (j,) = [j for j in est.joins if j.robot == 1]
    assert j.how == "joined" and j.joined - j.first_observation <= 2.0
    assert est.counters.joined == 1


def test_one_landmark_leaves_the_robot_held_and_a_second_one_joins_it() -> None:
    """One known point fixes where the robot is relative to it but not the rotation about it
    (a ring of poses, from any path): held, however long. A second point joins it."""
    rng = np.random.default_rng(2)
    cfg = FilterConfig(particles=30, sensor={"sigma_range_m": 0.02, "sigma_bearing_rad": 0.01})
    est = StreamingEstimator(cfg, "ekf-slam")
    est.set_surveyed_map({k: (np.array(v), np.eye(2) * 1e-4) for k, v in LANDMARKS.items()})
    est.add_robot(1, 0.0, None)
    pose = np.array([2.0, 1.0, 2.5])
    one = {10: LANDMARKS[10]}
    end = _drive(est, 1, pose, 0.0, 20.0, one, rng)  # driving, one landmark in sight
    est.flush()
    assert est.estimate() == {}
    status = est.joining_status()[1]
    assert status["anchors"] >= 20 and "uncertain" in status["reason"], status
    two = {10: LANDMARKS[10], 11: LANDMARKS[11]}
    end = _drive(est, 1, end, 20.0, 3.0, two, rng)
    est.flush()
    assert 1 in est.estimate(), est.joining_status()
    assert np.hypot(*(est.estimate()[1].mean[:2] - end[:2])) < 0.15


def test_a_late_frame_whose_anchors_the_hold_window_drops_is_not_searched_on_nothing() -> None:
    """A held robot's newest event is 100 s in (past ``join.max_hold_s``, 90 s), then a late
    frame of four landmarks at 5 s arrives (bench/fuzz.py's radio payloads do this): the hold
    window lets go of those anchors, and the search is not run on none (it raised ValueError
    from ``argmax`` and lost the feed's whole batch)."""
    est = StreamingEstimator(FilterConfig(particles=20), "pso-fastslam")
    est.add_robot(1, 0.0, np.zeros(3))
    est.add_robot(2, 0.0, None)
    est.push(Observations(100.0, 2, (Obs(9, True, 1.0, 0.0),)))  # an unknown robot: no anchor
    est.flush()
    est.push(Observations(5.0, 2, tuple(Obs(100 + k, False, 1.0 + k, 0.1 * k) for k in range(4))))
    est.flush()
    assert 2 in est.held and est.counters.observations == 2


def test_without_a_map_the_first_robot_defines_the_frame_and_a_second_joins_it() -> None:
    rng = np.random.default_rng(3)
    cfg = FilterConfig(particles=40, sensor={"sigma_range_m": 0.02, "sigma_bearing_rad": 0.01})
    est = StreamingEstimator(cfg, "pso-fastslam")
    a0, b0 = np.array([1.0, 0.5, 0.3]), np.array([2.5, 2.0, -2.0])  # true, never told
    est.add_robot(1, 0.0, None)
    est.add_robot(2, 0.0, None)
    xa, xb = a0.copy(), b0.copy()
    for k in range(300):
        t = k * 0.1
        for rid, x, w in ((1, xa, 0.05), (2, xb, -0.08)):
            est.odometry(rid, t, 0.1, w)
            if k % 5 == 0:
                est.observe(rid, t, _observe(x, LANDMARKS, rng))
            x[0] += 0.01 * np.cos(x[2] + w * 0.05)
            x[1] += 0.01 * np.sin(x[2] + w * 0.05)
            x[2] += w * 0.1
    est.flush()
    e = est.estimate()
    assert set(e) == {1, 2} and est.joins[0].how == "frame" and est.joins[0].robot == 1
    # Robot 1 defines the frame: world = robot 1's start. Map robot 2's truth into it.
    c, s = np.cos(-a0[2]), np.sin(-a0[2])
    rot = np.array([[c, -s], [s, c]])
    want_b = rot @ (xb[:2] - a0[:2])
    assert np.hypot(*(e[2].mean[:2] - want_b)) < 0.15
    want_a = rot @ (xa[:2] - a0[:2])
    assert np.hypot(*(e[1].mean[:2] - want_a)) < 0.15


@pytest.mark.parametrize("estimator", ["pso-fastslam", "ekf-slam"])
def test_a_reboot_that_agrees_keeps_the_track_and_a_moved_robot_is_relocalized(estimator):
    rng = np.random.default_rng(4)
    cfg = FilterConfig(particles=40, sensor={"sigma_range_m": 0.02, "sigma_bearing_rad": 0.01})
    est = StreamingEstimator(cfg, estimator)
    est.set_surveyed_map({k: (np.array(v), np.eye(2) * 1e-4) for k, v in LANDMARKS.items()})
    start = np.array([1.0, 1.0, 0.3])
    est.add_robot(1, 0.0, start)
    end = _drive(est, 1, start, 0.0, 10.0, LANDMARKS, rng)
    est.add_robot(1, 10.0, None)  # a hello without a start pose: rebooted where it stood
    end = _drive(est, 1, end, 10.0, 5.0, LANDMARKS, rng)
    est.flush()
    assert est.counters.rejoins_kept == 1 and est.counters.rejoins_relocalized == 0
    assert [j.how for j in est.joins] == ["kept"]
    assert np.hypot(*(est.estimate()[1].mean[:2] - end[:2])) < 0.1
    # Carried 2 m away while silent (a kidnapping): re-found where it is, not dragged.
    moved = end + np.array([-1.5, 1.2, 1.0])
    est.odometry(1, 30.0, 0.0, 0.0, after_loss=True)
    end = _drive(est, 1, moved, 30.0, 5.0, LANDMARKS, rng)
    est.flush()
    assert est.counters.rejoins_relocalized == 1, est.joining_status()
    assert np.hypot(*(est.estimate()[1].mean[:2] - end[:2])) < 0.1


def test_survey_csv_is_parsed_with_clear_errors() -> None:
    text = "# the hall, surveyed 2026-12-01\nid,x,y,sigma_x,sigma_y\n6,1.0,2.0,0.01,0.02\n7,3,4\n"
    m = parse_survey(text, default_sigma_m=0.05)
    assert set(m) == {6, 7} and m[6][1][1, 1] == pytest.approx(0.02**2)
    assert m[7][1][0, 0] == pytest.approx(0.05**2)
    assert parse_survey(format_survey(m)).keys() == m.keys()
    for bad, says in (
        ("6,1,2\n6,3,4\n", "listed twice"),
        ("6,1\n", "expected id,x,y"),
        ("6,1,x\n", "not a number"),
        ("6,1,2,0,1\n", "sigmas must be > 0"),
        ("6,nan,2\n", "finite"),
        ("70000,1,2\n", "outside"),
        ("# nothing\n", "no landmarks"),
    ):
        with pytest.raises(SurveyError, match=says):
            parse_survey(bad, source="hall.csv")


def test_the_daemon_reads_the_survey_relative_to_the_config_file(tmp_path) -> None:
    from gateway.config import load_config
    from gateway.runtime.daemon import surveyed_map

    (tmp_path / "hall.csv").write_text("id,x,y\n6,1.0,2.0\n")
    cfg = tmp_path / "zigloc.toml"
    cfg.write_text('[map]\nlandmarks = "hall.csv"\n')
    assert set(surveyed_map(load_config(cfg, env={}))) == {6}
    cfg.write_text('[map]\nlandmarks = "missing.csv"\n')
    with pytest.raises(SurveyError, match=r"missing\.csv: cannot read the surveyed map"):
        surveyed_map(load_config(cfg, env={}))  # read by the daemon when it starts
    assert load_config(None, env={}).estimator.profile == "generic"


# --- MRCLAM7 -----------------------------------------------------------------------------
@pytest.mark.slow
def test_mrclam_unknown_starts_join_within_60_s_and_align_onto_the_truth() -> None:
    res = public(run_mrclam(MRCLAM, "ekf-slam", duration=180, unknown_start=True))
    assert res["never_joined"] == [] and res["aligned"]
    for rid, joins in res["joins"].items():
        assert joins[0]["time_to_join_s"] <= 60, (rid, joins)
    for rid, m in res["robots"].items():
        assert m["rmse_position_m"] < 0.2, (rid, m)


@pytest.mark.slow
def test_mrclam_unknown_starts_with_the_surveyed_map_need_no_alignment() -> None:
    res = public(run_mrclam(MRCLAM, "pso-fastslam", duration=120, unknown_start=True,
                            known_map=True))  # fmt: skip
    assert not res["aligned"] and res["never_joined"] == []
    assert all(j[0]["how"] == "joined" for j in res["joins"].values())
    for rid, m in res["robots"].items():
        assert m["rmse_position_m"] < 0.15, (rid, m)


@pytest.mark.slow
@pytest.mark.parametrize("reboot", [True, False], ids=["reboot", "kidnap"])
def test_mrclam_a_robot_silent_for_60_s_is_refound_not_dragging_the_map(reboot) -> None:
    """Robot 3 sends nothing for 60 s from t = 200 s (it keeps driving), then reboots (a
    hello without a start pose) or just resumes. It is held and re-found; the map stays."""
    silence = Silence(3, 200.0, 60.0, reboot=reboot)
    res = run_mrclam(MRCLAM, "ekf-slam", duration=330, known_map=False, silences=[silence])
    ref = run_mrclam(MRCLAM, "ekf-slam", duration=330)
    refound = [j for j in res["joins"].get("3", []) if j["how"] in ("kept", "relocalized")]
    assert refound, res["joins"]
    assert refound[0]["joined_s"] - 260.0 <= 30.0  # within 30 s of data
    tr = res["_tracks"][3]
    t = np.asarray(tr.t)
    data = mrclam.load(MRCLAM, [3], 330)
    after = t > data.start_time + refound[0]["joined_s"]
    truth = mrclam.interp_pose(data.robots[3].groundtruth, t[after])
    err = np.hypot(*(np.asarray(tr.mean)[after, :2] - truth[:, :2]).T)
    assert err.max() < 0.3, err.max()
    assert res["rmse_landmark_m"] <= 1.1 * ref["rmse_landmark_m"] + 0.01
    c = res["counters"]
    assert c["rejoins_kept"] + c["rejoins_relocalized"] >= 1


def test_a_three_robot_mrclam_directory_evaluates_with_unknown_starts(tmp_path) -> None:
    import shutil

    for f in MRCLAM.iterdir():
        if not f.name.startswith(("Robot4_", "Robot5_")):
            shutil.copy(f, tmp_path / f.name)
    p = subprocess.run(
        [sys.executable, "-m", "gateway", "eval", "mrclam", str(tmp_path), "--unknown-start",
         "--estimator", "ekf-slam", "--duration", "120", "--json"],
        capture_output=True, text=True, cwd=ROOT, timeout=300,
    )  # fmt: skip
    assert p.returncode == 0, p.stderr
    res = json.loads(p.stdout)
    assert sorted(res["robots"]) == ["1", "2", "3"] and res["aligned"]
    assert res["never_joined"] == []


def test_eval_cli_reports_join_times_and_the_alignment() -> None:
    p = subprocess.run(
        [sys.executable, "-m", "gateway", "eval", "mrclam", str(MRCLAM), "--unknown-start",
         "--estimator", "ekf-slam", "--duration", "90"],
        capture_output=True, text=True, cwd=ROOT, timeout=300,
    )  # fmt: skip
    assert p.returncode == 0, p.stderr
    lines = p.stdout.splitlines()
    assert "unknown starts: scored after 60 s of data, aligned" in p.stdout
    rows = {ln.split()[0]: ln.split()[1:] for ln in lines if ln.split()[:1] in (["1"], ["2"],
            ["3"], ["4"], ["5"])}  # fmt: skip
    assert sorted(rows) == ["1", "2", "3", "4", "5"]
    assert rows["1"][-1] == "-"  # the first robot defines the frame: it does not join
    for rid in "2345":  # the others join, within the 90 s, after their first observation
        rmse, join_s = float(rows[rid][0]), float(rows[rid][-1])
        assert 0.0 < join_s < 90.0 and rmse < 0.25, (rid, rows[rid])


# --- through the radio ---------------------------------------------------------------------
@pytest.mark.slow
def test_no_start_poses_through_the_radio_mode_1_until_joined(rig: Rig) -> None:
    seconds, speed = 120.0, 4.0
    rig.start_fake("--world", f"mrclam:{MRCLAM}", "--duration", str(seconds), "--speed",
                   str(speed), "--no-start-poses")  # fmt: skip
    rig.start_daemon("--clock-scale", str(speed))
    no_fix: set[int] = set()
    poses: dict[int, list[tuple[float, float, float]]] = {}

    def take(obj: dict) -> None:
        if obj.get("class") != "POSE":
            return
        if obj["mode"] == 1:
            assert "x" not in obj and obj["reason"]  # never a confident pose
            no_fix.add(obj["robot"])
        elif "robot_time" in obj:
            poses.setdefault(obj["robot"], []).append((obj["robot_time"], obj["x"], obj["y"]))

    watch_until_drained(rig, seconds / speed + 60, take)
    assert no_fix >= {2, 3, 4, 5}
    final = rig.request("POSES")["poses"]
    assert sorted(p["robot"] for p in final if p["mode"] == 3) == [1, 2, 3, 4, 5]
    est = rig.request("STATUS")["counters"]["estimator"]
    assert est["joined"] == 4
    data = mrclam.load(MRCLAM, duration=seconds)
    epoch = data.start_time
    E, T, per = [], [], {}
    for rid, rows in poses.items():
        a = np.array(sorted(rows))
        a = a[a[:, 0] > 60.0]
        truth = mrclam.interp_pose(data.robots[rid].groundtruth, a[:, 0] + epoch)
        E.append(a[:, 1:3]), T.append(truth[:, :2])
        per[rid] = (a[:, 1:3], truth[:, :2])
    R, t = rigid_fit(np.concatenate(E), np.concatenate(T))
    for rid, (e, tr) in per.items():
        rmse = float(np.sqrt(np.mean(np.sum((e @ R.T + t - tr) ** 2, axis=1))))
        assert rmse < 0.25, (rid, rmse)


def test_surveyed_map_through_the_radio_frames_every_pose(rig: Rig) -> None:
    data = mrclam.load(MRCLAM, duration=60)
    survey = rig.tmp / "hall.csv"
    survey.write_text(format_survey({k: (v, np.eye(2) * 1e-4) for k, v in data.landmarks.items()}))
    rig.start_fake("--world", f"mrclam:{MRCLAM}", "--duration", "60", "--speed", "4",
                   "--no-start-poses")  # fmt: skip
    rig.start_daemon("--clock-scale", "4", "--map", str(survey))
    wait_for(lambda: control(rig.ctl, "stats")["finished"], 60, "world finished")
    lms = rig.request("MAP")["landmarks"]
    assert {lm["id"] for lm in lms if lm.get("surveyed")} == set(data.landmarks)
    p = subprocess.run([sys.executable, "-m", "gateway", "map", "--socket", str(rig.sock)],
                       capture_output=True, text=True, cwd=ROOT, timeout=30)  # fmt: skip
    assert "surveyed" in p.stdout
    cmd = [sys.executable, "-m", "gateway", "map", "--csv", "--socket", str(rig.sock)]
    p = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, timeout=30)
    assert set(parse_survey(p.stdout)) == set(data.landmarks)  # a map kept as the next survey
    wait_for(lambda: all(p["mode"] == 3 for p in rig.request("POSES")["poses"]), 20, "joined")
    truth = control(rig.ctl, "truth")["robots"]
    for pose in rig.request("POSES")["poses"]:
        tr = truth[str(pose["robot"])]
        assert np.hypot(pose["x"] - tr[0], pose["y"] - tr[1]) < 0.3, pose


@pytest.mark.slow
def test_calibrate_from_a_journal_matches_the_vicon_fit(rig: Rig) -> None:
    """``zigloc calibrate`` on a journal the daemon recorded (no start poses, generic profile),
    against the surveyed map only, finds the camera model the Vicon-based fit finds."""
    from gateway.config import load_config
    from gateway.datasets.calibration import sightings

    seconds, speed = 200.0, 8.0
    data = mrclam.load(MRCLAM, duration=seconds)
    survey = rig.tmp / "hall.csv"
    survey.write_text(format_survey({k: (v, np.eye(2) * 1e-6) for k, v in data.landmarks.items()}))
    rig.start_fake("--world", f"mrclam:{MRCLAM}", "--duration", str(seconds), "--speed",
                   str(speed), "--no-start-poses")  # fmt: skip
    rig.start_daemon("--clock-scale", str(speed))
    wait_for(lambda: control(rig.ctl, "stats")["finished"], 90, "world finished")
    time.sleep(1.0)
    out = rig.tmp / "sensor.toml"
    p = subprocess.run(
        [sys.executable, "-m", "gateway", "calibrate", str(rig.state / "raw.journal"), "--map",
         str(survey), "--profile", "generic", "--clock-scale", str(speed), "--json",
         "--write", str(out)],
        capture_output=True, text=True, cwd=ROOT, timeout=300,
    )  # fmt: skip
    assert p.returncode == 0, p.stderr
    fit = json.loads(p.stdout)["passes"][-1]
    s = sightings(data, False)  # the Vicon-based fit, same model (scale, bearing term, bias)
    A = np.column_stack([s.range_true, s.range_true * s.bearing_measured**2, np.ones(len(s.t))])
    (k0, k2, bias), *_ = np.linalg.lstsq(A, s.range_measured - s.range_true, rcond=None)
    assert abs(fit["k0"] - k0) < 0.015 and abs(fit["k2"] - k2) < 0.06, (fit, k0, k2)
    assert abs(fit["bias_m"] - bias) < 0.03
    assert fit["residual_sd_after_m"] < 0.6 * fit["residual_sd_before_m"]
    assert fit["n"] > 2000
    cfg = rig.tmp / "calibrated.toml"
    cfg.write_text(out.read_text())
    sensor = load_config(cfg, env={}).estimator.filter_config().sensor
    assert sensor.range_scale_error == pytest.approx(fit["k0"], abs=1e-3)
    bad = subprocess.run(
        [sys.executable, "-m", "gateway", "calibrate", str(rig.tmp / "nope.journal"), "--map",
         str(survey)], capture_output=True, text=True, cwd=ROOT, timeout=60,
    )  # fmt: skip
    assert bad.returncode != 0 and "zigloc calibrate:" in bad.stderr
