"""Per-robot track state, its one clock advance, and the monitor for gaps and lost robots.

A robot's track is *tracked* (its pose predicted by its commands and corrected by its
observations), *watched* for ``tracking.relocalize_window_s`` after a radio gap (observations
that disagree frame after frame then *spread* its pose so they can re-localize it), or *lost*
(its observations disagree for ``tracking.lost_frames`` frames outside a watch): the stream
then holds it and relocalizes it by search (``gateway.estimator.held``). A robot lost on
range-only frames is first spread in place and watched (:meth:`TrackMonitor.lost_on_ranges`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import Enum

import numpy as np

from gateway.estimator.base import Backend
from gateway.estimator.config import FilterConfig

MAX_HEADING_SIGMA_RAD = math.pi / math.sqrt(3)  # the sigma of a uniform heading on (-pi, pi]
GAP_SIGMA_PER_REACH = 0.5  # a gap's position (heading) sigma: half the distance (turn) reachable


@dataclass(slots=True)
class Track:
    """A tracked robot: its clock ``t`` (s), the command holding (``v`` m/s, ``w`` rad/s) and
    when it was applied (``odom_t``), and the monitor's state."""

    t: float
    v: float = 0.0
    w: float = 0.0
    odom_t: float | None = None
    disagreeing: int = 0  # observation frames in a row that disagree while watched
    lost: int = 0  # the same, outside a watch
    watched_until: float = -math.inf  # watched after a gap until then (s)
    spread_on_ranges: float = -math.inf  # when a lost verdict on ranges last spread it (s)

    def since_command(self, t: float) -> float:
        """Seconds from the newest applied command to ``t`` (0 before the first one)."""
        return t - self.odom_t if self.odom_t is not None else 0.0


def advance(backend: Backend, robot: int, track: Track, t: float) -> None:
    """Predict ``robot`` forward to ``t`` (s) with the command holding; never backwards."""
    if t > track.t:
        backend.predict(robot, t - track.t, track.v, track.w)
        track.t = t


class Verdict(Enum):
    """What an observation frame's NIS says about a track."""

    AGREES = "agrees"
    SPREAD = "spread"  # watched, disagreeing for ``tracking.relocalize_frames``: spread the pose
    LOST = "lost"  # disagreeing for ``tracking.lost_frames`` outside a watch: relocalize


class TrackMonitor:
    """Gap and lost detection over a track: decisions only, the stream acts on them."""

    def __init__(self, config: FilterConfig, narrow_range_spread: bool = True) -> None:
        """``narrow_range_spread``: range-only disagreements get the smaller spread (particle
        back ends; EKF-SLAM's single Gaussian re-converged worse with it, 0.240 -> 0.294 m)."""
        self.config = config
        self.narrow_range_spread = narrow_range_spread

    def gap(self, track: Track, gap_s: float) -> np.ndarray:
        """Odometry resumed after ``gap_s`` s of silence: the robot could be anywhere a robot of
        ``max_speed_m_s`` reaches and turned as far as ``max_turn_rad_s`` allows (at most a
        uniform heading). Starts the watch; returns the pose spread (3x3, m^2 and rad^2)."""
        mo = self.config.motion
        s_xy = GAP_SIGMA_PER_REACH * mo.max_speed_m_s * gap_s
        s_th = min(GAP_SIGMA_PER_REACH * mo.max_turn_rad_s * gap_s, MAX_HEADING_SIGMA_RAD)
        track.watched_until = track.t + self.config.tracking.relocalize_window_s
        return np.diag([s_xy**2, s_xy**2, s_th**2])

    def spread(self, ranges: bool = False) -> np.ndarray:
        """The pose spread of a watched track that disagrees (3x3, m^2 and rad^2); of one
        whose disagreeing frames are range-only (``ranges``), the smaller
        ``range_spread_sigma_*`` (see :meth:`lost_on_ranges`)."""
        tc = self.config.tracking
        s_xy, s_th = tc.relocalize_sigma_m, tc.relocalize_sigma_rad
        if ranges and self.narrow_range_spread:
            s_xy, s_th = tc.range_spread_sigma_m, tc.range_spread_sigma_rad
        return np.diag([s_xy**2, s_xy**2, s_th**2])

    def lost_on_ranges(self, track: Track) -> Verdict:
        """``track`` was judged lost on range-only frames: SPREAD (its pose spread in place,
        :meth:`spread`, and watched for ``relocalize_window_s``) unless that was already done
        within the last two windows, then LOST (held and searched).

        A range-only frame is a ring per anchor, bearingless, so the search that re-finds a
        held robot needs three known points and a path to fix the heading: on MRCLAM7 with
        ranges alone it took 15-225 s, every event of the robot dropped meanwhile, while a
        range-only robot judged lost has almost always drifted (its heading is observable
        only through the path) and is within a metre of its estimate. The spread
        (``range_spread_sigma_*``, smaller than a gap's re-localization: 100 particles over
        a 1 m, 34 degree spread of one robot in a joint set re-found it worse than the
        drift it corrected) lets the next frames pull it back, and a watched range frame
        that still disagrees spreads it again by as much; a robot that really was moved
        keeps disagreeing through the watch and is held at its next lost verdict."""
        window = self.config.tracking.relocalize_window_s
        if track.t - track.spread_on_ranges <= 2.0 * window:
            return Verdict.LOST
        track.spread_on_ranges = track.t
        track.watched_until = track.t + window
        return Verdict.SPREAD

    def observed(self, track: Track, nis: float, ranges: bool = False) -> Verdict:
        """An observation frame (``ranges``: range-only) with mean NIS ``nis`` was applied to
        ``track``.

        Watched (after a gap), frames that disagree with the prediction frame after frame (a
        clear NIS test, not one outlier) mean the robot was moved while silent: its pose is
        spread so the observations that follow re-localize it. Outside a watch, a robot whose
        observations disagree for ``lost_frames`` frames in a row is lost all the same (a
        particle filter whose every sample misses a robust likelihood cannot correct itself)."""
        cfg = self.config.tracking
        disagrees = nis > cfg.relocalize_nis
        if track.t > track.watched_until:
            track.lost = track.lost + 1 if disagrees else 0
            if track.lost >= cfg.lost_frames:
                track.lost = 0
                return self.lost_on_ranges(track) if ranges else Verdict.LOST
            return Verdict.AGREES
        track.disagreeing = track.disagreeing + 1 if disagrees else 0
        if track.disagreeing >= cfg.relocalize_frames:
            track.disagreeing = 0
            return Verdict.SPREAD
        return Verdict.AGREES
