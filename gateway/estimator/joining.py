"""Finding a robot's pose without a start pose: a multimodal swarm search against what is known.

A robot that joins without a start pose (no motion capture), or that comes back from a long
silence (a reboot, a kidnapping), has its events *held*. Its held odometry (a
:class:`HeldPath`) gives its path relative to the unknown pose ``x0 = (x, y, yaw)`` at the
first held time ``t0`` (world frame, m, rad); its held observations, and other robots'
sightings of it, are **anchors**:

* :class:`SeesLandmark`: it saw a mapped or surveyed landmark at range/bearing ``z``;
* :class:`SeesPoint`: it saw a localized robot, whose pose at that instant was recorded;
* :class:`SeenAt`: a localized robot saw it, which fixes its position at that instant.

:func:`locate` is the one call: held path, anchors, the known map, the configuration, a random
generator and (relocalizing) the track's prediction in; :data:`JoinResult` out.

A range-only reading is a sighting without a bearing (bearing variance above
:data:`BEARING_UNKNOWN_RAD2`): its ring carries no heading, so the search needs three known
points (or one point seen from three places of the path) where a sighting needs two, and the
heading comes from the path's shape alone: a robot that has not moved cannot join. With
anchors on one line (or a straight path past fewer points), the pose and its mirror image
across that line explain the ranges equally well; the margin test then keeps the robot held
until a turn or an anchor off the line tells them apart. A range whose sensor scale depends
on the target's bearing (a camera's depth: ``kb`` on :class:`SeesLandmark`) is predicted at
the bearing each candidate pose gives, as the filters predict it, so the search fits the
readings the sensor really makes (the bearing squared: the same on both sides of a line).

Each anchor is a likelihood of ``x0`` through the relative path; the odometry's drift since
``t0`` is added to the anchor's noise. One observation of a point leaves a circle of poses (the
likelihood is a ring, multimodal in ``x0``); two points, or one point seen from two places of
the path, leave a few isolated modes; more leave one. So the search is global and keeps modes
apart: candidates are seeded *on* the anchors' rings (a random angle per seed), a ring-topology
(local-best) particle swarm moves them (each member follows the best of its two neighbours, so
the swarm does not collapse onto one mode the way the estimator's global-best swarm does),
and the distinct modes left are polished by Gauss-Newton, which also gives each mode's
Laplace covariance. The cost is a truncated NIS sum (an anchor contributes at most ``gate``),
so a misidentified landmark costs a bounded amount instead of pulling the answer.

The robot joins when the best mode is (1) supported by ``min_observations`` inlier anchors
that are at least ``min_inlier_fraction`` of all, (2) certain (position sigma at most
``max_sigma_m``, heading at most ``max_sigma_rad``), and (3) unambiguous: every other mode's
cost is at least ``margin`` higher (a likelihood ratio of ``exp(margin / 2)``). Until then the
robot stays held and the search runs again as anchors arrive.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from gateway.estimator.config import FilterConfig, JoinConfig, MotionNoise
from gateway.estimator.models import MIN_BEARING_RANGE_M, wrap

WAITING_FOR_ANCHORS = "waiting for observations of known landmarks or robots"
KEPT_SIGMAS = 3.0  # a relocalized pose within this many search sigmas of the prediction: kept
LAPLACE_STEPS = 2  # Gauss-Newton steps of the start pose's posterior over every anchor

BEARING_UNKNOWN_RAD2 = 1e4  # a sighting with a bearing variance above this is a range only
SEPARATION_RAD = 0.5  # poses whose headings differ by more than this are two modes
MIN_RANGE2_M2 = MIN_BEARING_RANGE_M**2  # a sighting's bearing noise from position noise
MIN_RANGE2_FLOOR_M2 = 1e-9  # squared range kept above this (a target on the robot)
PRIOR_SEED_SHARE = 4  # with a prior, one seed in this many is drawn from it
# The ring swarm: constriction coefficients (Clerc and Kennedy 2002), velocity clamp per step
SWARM_CHI, SWARM_C = 0.7298, 2.05
SWARM_VMAX = (0.5, 0.5, 0.4)  # m, m, rad
# Gauss-Newton: finite-difference steps, the largest step taken, the normal matrix's ridge
GN_DIFF_STEP = (1e-4, 1e-4, 1e-5)  # m, m, rad
GN_MAX_STEP = (1.0, 1.0, 0.5)  # m, m, rad
GN_RIDGE = 1e-9
UNCONSTRAINED_VAR = 1e6  # a pose's variance before any anchor constrains it
FOV_SIGMA_RAD = 0.05  # rad: how sharply a target predicted outside the field of view costs


@dataclass(frozen=True, slots=True)
class SeesLandmark:
    """At ``t`` (s) the held robot saw landmark ``landmark`` at calibrated range/bearing ``z``
    (m, rad; variances ``r11`` m^2, ``r22`` rad^2). The landmark is looked up in the map when
    searched, so its newest estimate is used. A range-only reading whose sensor's scale
    depends on the target's bearing ``c`` measures ``r (1 + kb min(|c|, cmax)^2)``
    (``RangeSensor.range_scale_per_rad2``): the search takes the term at the bearing each
    candidate pose predicts, as the filters do."""

    t: float
    landmark: int
    z: tuple[float, float]
    r11: float
    r22: float
    kb: float = 0.0
    cmax: float = math.pi
    fov: float = math.pi


@dataclass(frozen=True, slots=True)
class SeesPoint:
    """At ``t`` (s) the held robot saw a point at ``target`` (world m, covariance
    ``target_cov`` m^2: a localized robot at that instant) at range/bearing ``z``, ``kb`` and
    ``cmax`` as above."""

    t: float
    target: np.ndarray
    target_cov: np.ndarray
    z: tuple[float, float]
    r11: float
    r22: float
    kb: float = 0.0
    cmax: float = math.pi
    fov: float = math.pi


@dataclass(frozen=True, slots=True)
class SeenAt:
    """At ``t`` (s) a localized robot saw the held robot: its position was ``fix`` (world m)
    with covariance ``fix_cov`` (m^2)."""

    t: float
    fix: np.ndarray
    fix_cov: np.ndarray


Anchor = SeesLandmark | SeesPoint | SeenAt


@dataclass
class Mode:
    """One candidate start pose (x0 at t0), its cost (truncated NIS sum), Laplace covariance
    and how many anchors it explains (NIS below the gate)."""

    pose: np.ndarray
    cost: float
    cov: np.ndarray
    inliers: int


@dataclass
class SearchResult:
    """What :func:`search` found: ``ok`` (one pose explains the anchors), why not, the
    anchors it used and the distinct modes, best first."""

    ok: bool
    reason: str
    anchors: int
    modes: list[Mode] = field(default_factory=list)

    @property
    def best(self) -> Mode | None:
        return self.modes[0] if self.modes else None


@dataclass(frozen=True, slots=True)
class Found:
    """The held robot is at ``pose0`` (x m, y m, yaw rad) at the path's ``t0``, covariance
    ``cov0`` (3x3); ``sigma_m``: the search's position sigma at the newest anchor, at time
    ``t_ref`` (s), where the search put it at ``pose_ref`` (covariance ``cov_ref``);
    ``from_ranges``: some of the anchors are ranges without a bearing."""

    pose0: np.ndarray
    cov0: np.ndarray
    sigma_m: float
    t_ref: float = math.nan
    pose_ref: np.ndarray | None = None
    cov_ref: np.ndarray | None = None
    from_ranges: bool = False


@dataclass(frozen=True, slots=True)
class Kept:
    """The search confirmed the track's prediction: the robot keeps its track."""


@dataclass(frozen=True, slots=True)
class Waiting:
    """Not found yet: ``reason`` says why (the socket's ``status`` shows it); ``best``: the
    search's best pose all the same when enough anchors agree with it (its newest anchor's
    time s, pose, covariance), for :func:`confirms`."""

    reason: str
    best: tuple[float, np.ndarray, np.ndarray] | None = None


JoinResult = Found | Kept | Waiting


@dataclass(frozen=True, slots=True)
class PathAt:
    """The held path at the anchors' times: poses ``rel`` (K,3) relative to a reference pose
    (in its frame), and the odometry drift's position variance ``pos_var`` (K,) m^2 per axis
    and heading variance ``th_var`` (K,) rad^2 since that reference."""

    rel: np.ndarray
    pos_var: np.ndarray
    th_var: np.ndarray

    def tail(self, k: int) -> PathAt:
        """The anchors from index ``k`` on."""
        return PathAt(self.rel[k:], self.pos_var[k:], self.th_var[k:])

    def rebased(self, ref: int) -> PathAt:
        """The same path about anchor ``ref`` instead of its reference pose."""
        return PathAt(*rebase(self.rel, self.pos_var, self.th_var, ref))


@dataclass(frozen=True, slots=True)
class HeldPath:
    """A held robot's odometry since ``t0`` (s): the command holding at ``t0`` (``v0`` m/s,
    ``w0`` rad/s) and the later commands ``(t s, v, w)`` in time order."""

    t0: float
    v0: float
    w0: float
    commands: tuple[tuple[float, float, float], ...] = ()

    def at(self, times: np.ndarray, motion: MotionNoise) -> PathAt:
        """Poses and drift at ``times`` (K,) relative to the pose at ``t0``."""
        return PathAt(*relative_path(self.t0, self.v0, self.w0, list(self.commands), times, motion))


def relative_path(
    t0: float,
    v0: float,
    w0: float,
    commands: list[tuple[float, float, float]],
    times: np.ndarray,
    motion: MotionNoise,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Poses at ``times`` (K,) relative to the pose at ``t0`` (in its frame), under the held
    commands ``(t, v, w)`` (zero-order hold, starting with ``(v0, w0)``), with the drift's
    position variance (m^2, per axis) and heading variance (rad^2) since ``t0``.

    Midpoint-heading integration, as the filters'. The drift is the same continuous-time
    noise the filters use: travelled-distance and heading variance grow with time, and a
    heading error ``e`` moves the end of a path of length ``L`` by about ``L e / sqrt(3)``.
    """
    ct = np.array([c[0] for c in commands] or [t0])
    cv = np.array([c[1] for c in commands] or [v0])
    cw = np.array([c[2] for c in commands] or [w0])
    grid = np.union1d(np.union1d(ct[ct > t0], times[times > t0]), [t0])
    k = np.searchsorted(ct, grid[:-1], side="right") - 1
    v = np.where(k >= 0, cv[np.maximum(k, 0)], v0)
    w = np.where(k >= 0, cw[np.maximum(k, 0)], w0)
    dt = np.diff(grid)
    th_end = np.concatenate([[0.0], np.cumsum(w * dt)])
    mid = th_end[:-1] + 0.5 * w * dt
    x = np.concatenate([[0.0], np.cumsum(v * dt * np.cos(mid))])
    y = np.concatenate([[0.0], np.cumsum(v * dt * np.sin(mid))])
    dist_var = np.concatenate(
        [[0.0], np.cumsum((motion.alpha_v * v * v + motion.q_v + motion.q_xy) * dt)]
    )
    th_var = np.concatenate([[0.0], np.cumsum((motion.alpha_w * w * w + motion.q_w) * dt)])
    length = np.concatenate([[0.0], np.cumsum(np.abs(v) * dt)])
    idx = np.searchsorted(grid, np.maximum(times, t0))
    idx = np.minimum(idx, len(grid) - 1)
    rel = np.column_stack([x[idx], y[idx], th_end[idx]])
    pos_var = dist_var[idx] + length[idx] ** 2 * th_var[idx] / 3.0
    return rel, pos_var, th_var[idx]


def compose(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Pose ``a`` (..., 3) followed by ``b`` (..., 3) expressed in ``a``'s frame."""
    c, s = np.cos(a[..., 2]), np.sin(a[..., 2])
    return np.stack(
        [a[..., 0] + c * b[..., 0] - s * b[..., 1], a[..., 1] + s * b[..., 0] + c * b[..., 1],
         wrap(a[..., 2] + b[..., 2])], axis=-1,
    )  # fmt: skip


def inverse(b: np.ndarray) -> np.ndarray:
    """The relative pose undoing ``b`` (3,): ``compose(compose(a, b), inverse(b)) == a``."""
    c, s = np.cos(b[2]), np.sin(b[2])
    return np.array([-c * b[0] - s * b[1], s * b[0] - c * b[1], -b[2]])


def rebase(
    rel: np.ndarray, pos_var: np.ndarray, th_var: np.ndarray, ref: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Relative poses and drift re-expressed about anchor ``ref`` instead of ``t0``: the search
    solves for the pose at the newest anchor, which the newest observations pin down, rather
    than for the start, which the odometry's drift since makes loose."""
    back = inverse(rel[ref])
    out = compose(np.broadcast_to(back, rel.shape), rel)
    return out, np.abs(pos_var - pos_var[ref]), np.abs(th_var - th_var[ref])


def start_from(
    x_ref: np.ndarray, cov_ref: np.ndarray, rel_ref: np.ndarray, pos_var: float, th_var: float
) -> tuple[np.ndarray, np.ndarray]:
    """The start pose (at ``t0``) and its covariance from the pose found at the reference
    anchor (``rel_ref`` after the start, with drift ``pos_var`` m^2, ``th_var`` rad^2)."""
    u = inverse(rel_ref)
    x0 = compose(x_ref, u)
    c, s = np.cos(x_ref[2]), np.sin(x_ref[2])
    J = np.array([[1.0, 0.0, -s * u[0] - c * u[1]], [0.0, 1.0, c * u[0] - s * u[1]], [0, 0, 1.0]])
    return x0, J @ cov_ref @ J.T + np.diag([pos_var, pos_var, th_var])


@dataclass
class _Problem:
    """Anchors resolved to arrays: ``sees`` rows and ``seen`` rows, each with its relative pose
    (K,3) and drift variances."""

    s_rel: np.ndarray
    s_p: np.ndarray  # (Ks,2) target position
    s_pv: np.ndarray  # (Ks,) target position variance (isotropic, m^2)
    s_z: np.ndarray  # (Ks,2)
    s_r11: np.ndarray
    s_r22: np.ndarray
    s_posvar: np.ndarray
    s_thvar: np.ndarray
    s_kb: np.ndarray  # (Ks,) range scale per rad^2 of bearing (0: none)
    s_cmax: np.ndarray  # (Ks,) rad, the bearing at which that scale is held
    s_fov: np.ndarray  # (Ks,) rad, the sensor's half field of view (pi: all round)
    n_rel: np.ndarray
    n_f: np.ndarray  # (Kn,2) fix
    n_var: np.ndarray  # (Kn,) fix variance + drift (isotropic, m^2)
    gate: float

    @property
    def size(self) -> int:
        return len(self.s_z) + len(self.n_f)

    def compose(self, x0: np.ndarray, rel: np.ndarray) -> tuple[np.ndarray, ...]:
        """World poses (M,K) of the anchors' instants for start poses ``x0`` (M,3)."""
        c, s = np.cos(x0[:, 2:3]), np.sin(x0[:, 2:3])
        px = x0[:, 0:1] + c * rel[None, :, 0] - s * rel[None, :, 1]
        py = x0[:, 1:2] + s * rel[None, :, 0] + c * rel[None, :, 1]
        return px, py, x0[:, 2:3] + rel[None, :, 2]

    def whitened(self, x0: np.ndarray) -> np.ndarray:
        """Whitened residuals (M, 2*K) of start poses ``x0`` (M,3)."""
        parts = []
        if len(self.s_z):
            px, py, th = self.compose(x0, self.s_rel)
            dx, dy = self.s_p[None, :, 0] - px, self.s_p[None, :, 1] - py
            q = np.maximum(dx * dx + dy * dy, MIN_RANGE2_FLOOR_M2)
            r = np.sqrt(q)
            rng_var = self.s_r11 + self.s_posvar + self.s_pv
            spread = (self.s_posvar + self.s_pv) / np.maximum(q, MIN_RANGE2_M2)
            brg_var = self.s_r22 + self.s_thvar + spread
            b = np.arctan2(dy, dx) - th
            if self.s_kb.any():
                # The range's bearing-dependent scale at the predicted bearing; the heading's
                # drift since the reference moves that bearing, so it adds range variance.
                c = np.minimum(np.abs(wrap(b)), self.s_cmax)
                rng_var = rng_var + (2.0 * self.s_kb * c * r) ** 2 * (self.s_thvar + spread)
                r = r * (1.0 + self.s_kb * c * c)
            parts.append((self.s_z[None, :, 0] - r) / np.sqrt(rng_var))
            e_b = wrap(self.s_z[None, :, 1] - b) / np.sqrt(brg_var)
            if (self.s_fov < math.pi).any():
                # A range the sensor took only within its field of view: a candidate that puts
                # the target outside it is off by the excess bearing (its drift as noise).
                out = np.abs(wrap(b)) - self.s_fov
                sd = np.sqrt(FOV_SIGMA_RAD**2 + self.s_thvar + spread)
                e_b = np.where(self.s_fov < math.pi, np.maximum(out, 0.0) / sd, e_b)
            parts.append(e_b)
        if len(self.n_f):
            px, py, _ = self.compose(x0, self.n_rel)
            sd = np.sqrt(self.n_var)
            parts.append((self.n_f[None, :, 0] - px) / sd)
            parts.append((self.n_f[None, :, 1] - py) / sd)
        return np.concatenate(parts, axis=1)

    def nis(self, x0: np.ndarray) -> np.ndarray:
        """NIS (M,K) of every anchor."""
        return self.nis_of(self.whitened(x0))

    def nis_of(self, e: np.ndarray) -> np.ndarray:
        """NIS (M,K) from whitened residuals ``e`` (M,2K)."""
        ks = len(self.s_z)
        out = [e[:, :ks] ** 2 + e[:, ks : 2 * ks] ** 2] if ks else []
        if len(self.n_f):
            kn = len(self.n_f)
            out.append(e[:, 2 * ks : 2 * ks + kn] ** 2 + e[:, 2 * ks + kn :] ** 2)
        return np.concatenate(out, axis=1)

    def cost(self, x0: np.ndarray) -> np.ndarray:
        return self.cost_of(self.nis(x0))

    def cost_of(self, nis: np.ndarray) -> np.ndarray:
        """Truncated NIS sum (M,) from per-anchor NIS (M,K)."""
        return np.minimum(nis, self.gate).sum(axis=1)


def resolve(
    anchors: list[Anchor],
    landmarks: dict[int, tuple[np.ndarray, np.ndarray]],
    path: PathAt,
    gate: float,
) -> _Problem:
    """Anchors (with their relative poses on ``path``) as arrays; landmark anchors take the
    map's newest estimate, and those of landmarks the map does not hold are left out."""
    si, ni = [], []
    s_p, s_pv, s_z, s_r11, s_r22 = [], [], [], [], []
    s_kb, s_cmax, s_fov = [], [], []
    n_f, n_var = [], []
    for k, a in enumerate(anchors):
        match a:
            case SeesLandmark(landmark=lid) if lid not in landmarks:
                continue
            case SeesLandmark(landmark=lid):
                p, P = landmarks[lid]
            case SeesPoint():
                p, P = a.target, a.target_cov
            case SeenAt():
                ni.append(k)
                n_f.append(a.fix)
                n_var.append(0.5 * float(np.trace(a.fix_cov)))
                continue
        si.append(k)
        s_p.append(p)
        s_pv.append(0.5 * float(np.trace(P)))
        s_z.append(a.z)
        s_r11.append(a.r11)
        s_r22.append(a.r22)
        s_kb.append(a.kb)
        s_cmax.append(a.cmax)
        s_fov.append(a.fov if a.r22 > BEARING_UNKNOWN_RAD2 else math.pi)
    si_a, ni_a = np.array(si, int), np.array(ni, int)
    return _Problem(
        s_rel=path.rel[si_a],
        s_p=np.array(s_p, float).reshape(-1, 2),
        s_pv=np.array(s_pv, float),
        s_z=np.array(s_z, float).reshape(-1, 2),
        s_r11=np.array(s_r11, float),
        s_r22=np.array(s_r22, float),
        s_posvar=path.pos_var[si_a],
        s_thvar=path.th_var[si_a],
        s_kb=np.array(s_kb, float),
        s_cmax=np.array(s_cmax, float),
        s_fov=np.array(s_fov, float),
        n_rel=path.rel[ni_a],
        n_f=np.array(n_f, float).reshape(-1, 2),
        n_var=np.array(n_var, float) + path.pos_var[ni_a],
        gate=gate,
    )


def _seed(pb: _Problem, m: int, rng: np.random.Generator, prior: tuple | None) -> np.ndarray:
    """``m`` start poses on the anchors' rings (a random anchor, a random angle each)."""
    out = np.empty((m, 3))
    n_prior = m // PRIOR_SEED_SHARE if prior is not None else 0
    if n_prior:
        mean, cov = prior
        out[:n_prior] = rng.multivariate_normal(mean, cov, size=n_prior)
    rest = m - n_prior
    ks, kn = len(pb.s_z), len(pb.n_f)
    pick = rng.integers(0, ks + kn, rest)
    phi = rng.uniform(-np.pi, np.pi, rest)
    pose = np.empty((rest, 3))
    rel = np.empty((rest, 3))
    s = pick < ks
    i = pick[s]
    r = pb.s_z[i, 0] + rng.normal(0, 1, i.size) * np.sqrt(pb.s_r11[i] + pb.s_posvar[i])
    pose[s, 0] = pb.s_p[i, 0] - r * np.cos(phi[s])
    pose[s, 1] = pb.s_p[i, 1] - r * np.sin(phi[s])
    pose[s, 2] = phi[s] - pb.s_z[i, 1]
    # A range-only anchor (no bearing: a huge bearing variance) says nothing of the heading.
    blind = pb.s_r22[i] > BEARING_UNKNOWN_RAD2
    pose[np.flatnonzero(s)[blind], 2] = rng.uniform(-np.pi, np.pi, int(blind.sum()))
    rel[s] = pb.s_rel[i]
    j = pick[~s] - ks
    sd = np.sqrt(pb.n_var[j])[:, None]
    pose[~s, :2] = pb.n_f[j] + rng.normal(0, 1, (j.size, 2)) * sd
    pose[~s, 2] = phi[~s]
    rel[~s] = pb.n_rel[j]
    th0 = pose[:, 2] - rel[:, 2]
    c, sn = np.cos(th0), np.sin(th0)
    out[n_prior:, 0] = pose[:, 0] - (c * rel[:, 0] - sn * rel[:, 1])
    out[n_prior:, 1] = pose[:, 1] - (sn * rel[:, 0] + c * rel[:, 1])
    out[n_prior:, 2] = th0
    out[:, 2] = wrap(out[:, 2])
    return out


def _ring_swarm(
    pb: _Problem, x: np.ndarray, iterations: int, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """Local-best PSO (ring of three) minimising the cost; returns each member's best pose
    and cost. Constriction-form coefficients (Clerc and Kennedy 2002)."""
    chi, c = SWARM_CHI, SWARM_C
    vmax = np.array(SWARM_VMAX)
    vel = np.zeros_like(x)
    pbest, pcost = x.copy(), pb.cost(x)
    for _ in range(iterations):
        left, right = np.roll(pcost, 1), np.roll(pcost, -1)
        nb = np.where(left < right, np.roll(np.arange(len(x)), 1), np.roll(np.arange(len(x)), -1))
        nb = np.where(np.minimum(left, right) < pcost, nb, np.arange(len(x)))
        d_p, d_l = pbest - x, pbest[nb] - x
        d_p[:, 2], d_l[:, 2] = wrap(d_p[:, 2]), wrap(d_l[:, 2])
        vel = chi * (vel + c * rng.random(x.shape) * d_p + c * rng.random(x.shape) * d_l)
        np.clip(vel, -vmax, vmax, out=vel)
        x = x + vel
        x[:, 2] = wrap(x[:, 2])
        f = pb.cost(x)
        better = f < pcost
        pbest[better], pcost[better] = x[better], f[better]
    return pbest, pcost


def _distinct(poses: np.ndarray, costs: np.ndarray, limit: int, sep_m: float, sep_rad: float):
    order = np.argsort(costs)
    keep: list[int] = []
    for i in order:
        p = poses[i]
        if all(
            np.hypot(*(p[:2] - poses[j][:2])) > sep_m or abs(wrap(p[2] - poses[j][2])) > sep_rad
            for j in keep
        ):
            keep.append(int(i))
            if len(keep) == limit:
                break
    return keep


def _polish(pb: _Problem, x0: np.ndarray, steps: int) -> tuple[np.ndarray, np.ndarray]:
    """Gauss-Newton on the inlier anchors from each of ``x0`` (M,3); returns the poses and
    their Laplace covariances (M,3,3)."""
    x = x0.copy()
    h = np.array(GN_DIFF_STEP)
    cov = np.tile(np.eye(3) * UNCONSTRAINED_VAR, (len(x), 1, 1))
    for step in range(steps + 1):
        e = pb.whitened(x)
        nis = pb.nis_of(e)
        inl = (
            np.concatenate([nis[:, : len(pb.s_z)]] * 2 + [nis[:, len(pb.s_z) :]] * 2, axis=1)
            < pb.gate
        )
        J = np.stack([(pb.whitened(x + h[d] * np.eye(3)[d]) - e) / h[d] for d in range(3)], -1)
        J = np.where(inl[..., None], J, 0.0)
        e = np.where(inl, e, 0.0)
        A = np.einsum("mki,mkj->mij", J, J) + GN_RIDGE * np.eye(3)
        g = np.einsum("mki,mk->mi", J, e)
        try:
            cov = np.linalg.inv(A)
        except np.linalg.LinAlgError:
            cov = np.linalg.pinv(A)
        if step == steps:
            break
        delta = -np.einsum("mij,mj->mi", cov, g)
        delta = np.clip(delta, -np.array(GN_MAX_STEP), GN_MAX_STEP)
        x = x + delta
        x[:, 2] = wrap(x[:, 2])
    return x, cov


def search(
    anchors: list[Anchor],
    landmarks: dict[int, tuple[np.ndarray, np.ndarray]],
    path: PathAt,
    cfg: JoinConfig,
    rng: np.random.Generator,
    prior: tuple[np.ndarray, np.ndarray] | None = None,
) -> SearchResult:
    """Search the pose explaining ``anchors`` at ``path``'s reference (see the module
    docstring); ``prior``: a (mean, covariance) there that seeds a quarter of the swarm."""
    pb = resolve(anchors, landmarks, path, cfg.gate_nis)
    if pb.size < cfg.min_observations:
        return SearchResult(False, WAITING_FOR_ANCHORS, pb.size)
    x = _seed(pb, cfg.candidates, rng, prior)
    pbest, pcost = _ring_swarm(pb, x, cfg.swarm_iterations, rng)
    keep = _distinct(pbest, pcost, cfg.max_modes * 2, cfg.mode_separation_m, SEPARATION_RAD)
    poses, covs = _polish(pb, pbest[keep], cfg.gauss_newton_steps)
    nis = pb.nis(poses)
    costs = pb.cost_of(nis)
    order = _distinct(poses, costs, cfg.max_modes, cfg.mode_separation_m, SEPARATION_RAD)
    modes = [Mode(poses[i], float(costs[i]), covs[i], int((nis[i] < pb.gate).sum())) for i in order]
    best = modes[0]
    if best.inliers < cfg.min_observations or best.inliers < cfg.min_inlier_fraction * pb.size:
        return SearchResult(False, f"no pose explains the observations ({best.inliers} of "
                            f"{pb.size} agree)", pb.size, modes)  # fmt: skip
    sig_xy = float(np.sqrt(np.linalg.eigvalsh(best.cov[:2, :2])[-1]))
    sig_th = float(np.sqrt(best.cov[2, 2]))
    if sig_xy > cfg.max_sigma_m or sig_th > cfg.max_sigma_rad:
        return SearchResult(False, f"uncertain (sigma {sig_xy:.2f} m, {sig_th:.2f} rad)",
                            pb.size, modes)  # fmt: skip
    rivals = [m for m in modes[1:] if m.cost - best.cost < cfg.margin]
    if rivals:
        return SearchResult(False, f"ambiguous: {len(rivals) + 1} poses fit", pb.size, modes)
    return SearchResult(True, "joined", pb.size, modes)


def laplace_at(
    anchors: list[Anchor],
    landmarks: dict[int, tuple[np.ndarray, np.ndarray]],
    path: PathAt,
    pose: np.ndarray,
    gate: float,
    steps: int = LAPLACE_STEPS,
) -> tuple[np.ndarray, np.ndarray]:
    """Gauss-Newton from ``pose`` (3,) and the Laplace covariance there: the posterior of the
    pose at ``path``'s reference given every anchor."""
    pb = resolve(anchors, landmarks, path, gate)
    x, cov = _polish(pb, pose[None].astype(float), steps)
    return x[0], cov[0]


def locate(
    held_path: HeldPath,
    anchors: list[Anchor],
    known: dict[int, tuple[np.ndarray, np.ndarray]],
    config: FilterConfig,
    rng: np.random.Generator,
    prior: tuple[np.ndarray, np.ndarray] | None = None,
) -> JoinResult:
    """Where the held robot was at ``held_path.t0``, from ``anchors`` (in time order) and the
    ``known`` landmarks (id -> mean (2,) m, covariance (2,2) m^2, world frame).

    ``prior``: relocalizing, the track's prediction at ``t0`` (mean (3,), covariance 3x3); a
    search result that agrees with it is :class:`Kept`. The search looks at the newest
    ``join.max_anchors`` anchors (its cost grows with them) and solves for the pose at the
    newest one, which the newest observations pin down; the start pose's posterior then uses
    all of them (one Gauss-Newton solve, drift counted from the start)."""
    jc = config.join
    path_all = held_path.at(np.array([a.t for a in anchors]), config.motion)
    k = max(0, len(anchors) - jc.max_anchors)
    path = path_all.tail(k)
    ref = int(np.argmax([a.t for a in anchors[k:]]))
    at_ref = None
    if prior is not None:
        drift = np.diag([path.pos_var[ref]] * 2 + [path.th_var[ref]])
        at_ref = (compose(prior[0], path.rel[ref]), prior[1] + drift)
    res = search(anchors[k:], known, path.rebased(ref), jc, rng, at_ref)
    if not res.ok or res.best is None:
        supported = res.best is not None and res.best.inliers >= jc.min_observations
        t_ref = float(anchors[k:][ref].t)
        near = (t_ref, res.best.pose, res.best.cov) if supported and res.best else None
        return Waiting(res.reason, near)
    best = res.best
    if at_ref is not None and agrees(best.pose, best.cov, at_ref[0], jc):
        return Kept()
    x0, _ = start_from(best.pose, best.cov, path.rel[ref], path.pos_var[ref], path.th_var[ref])
    # The start's own posterior, for the replay's prior: tighter than the newest pose's
    # covariance carried back through the drift.
    x0, c0 = laplace_at(anchors, known, path_all, x0, jc.gate_nis)
    sigma = float(np.sqrt(np.linalg.eigvalsh(best.cov[:2, :2])[-1]))
    blind = any(
        isinstance(a, SeesLandmark | SeesPoint) and a.r22 > BEARING_UNKNOWN_RAD2
        for a in anchors[k:]
    )
    t_ref = float(anchors[k:][ref].t)
    return Found(x0, c0, sigma, t_ref, best.pose.copy(), best.cov.copy(), blind)


def confirms(
    earlier: Found,
    later: tuple[float, np.ndarray | None, np.ndarray | None],
    held_path: HeldPath,
    motion: MotionNoise,
    jc: JoinConfig,
) -> bool:
    """Whether a later search's best pose (``later``: its newest anchor's time s, the pose
    there and its covariance) is the pose an ``earlier`` search found, carried along the held
    path from that search's newest anchor (:func:`agrees`): a join from ranges waits for a
    later search, with newer anchors, to land on the same pose. A wrong mode that happens to
    explain one window (a misread landmark id, a ring the swarm missed the true pose on)
    seldom wins again from where the robot has since driven to."""
    t, pose, cov = later
    if earlier.pose_ref is None or pose is None or cov is None:
        return False
    rel = held_path.at(np.array([earlier.t_ref, t]), motion).rel
    predicted = compose(earlier.pose_ref, compose(inverse(rel[0]), rel[1]))
    return agrees(pose, cov, predicted, jc)


def agrees(pose: np.ndarray, cov: np.ndarray, predicted: np.ndarray, jc: JoinConfig) -> bool:
    """Where the search puts the robot (``pose``, covariance ``cov``) agrees with its track's
    ``predicted`` pose: within the search's :data:`KEPT_SIGMAS` sigma, at least
    ``join.kept_m`` / ``join.kept_rad``."""
    d = pose - predicted
    s_xy = KEPT_SIGMAS * float(np.sqrt(np.linalg.eigvalsh(cov[:2, :2])[-1]))
    s_th = KEPT_SIGMAS * float(np.sqrt(cov[2, 2]))
    near = math.hypot(d[0], d[1]) <= max(s_xy, jc.kept_m)
    return near and abs(float(wrap(d[2]))) <= max(s_th, jc.kept_rad)
