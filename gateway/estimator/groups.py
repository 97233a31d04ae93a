"""Independent groups of robots: one back-end instance per group, merged when they meet.

Robots that never interacted (no landmark both mapped, no sighting of each other) are
independent in the posterior: the joint density over their poses and maps is the product of
the groups' densities. Keeping each group in its own back end (its own particle set, or its
own EKF state) makes an event cost its group only: a resampling copies the group's robots and
landmarks, not the fleet's, and an estimate stacks the group's particles. A fleet of areas of
20 robots costs per event what 20 robots cost, however many areas there are.

A group is merged into another the first time an observation links them: a robot sees a
landmark the other group mapped, or sees one of its robots. The merge happens before that
observation is applied, so the observation is fused in the joint posterior of both groups.

How a merge is done:

* particle filters (``fastslam.ParticleBackend``): the second set's particles are randomly
  permuted, and particle ``i`` of the merged set is the pair (``i`` of the first, ``i`` of the
  permuted second) with the product of their weights. A pair of independent weighted draws is
  a weighted draw from the product of the two posteriors; nothing is resampled at the merge
  (the next update resamples if the product's N_eff is low). Cost: one index copy of the
  second group's pose and map arrays and one concatenation of the maps, O(N (R + L));
* EKF-SLAM (``ekfslam.EkfSlamBackend``): the state vectors are stacked and the covariance is
  block-diagonal (the groups are uncorrelated). Cost: one (n+m)^2 covariance allocation.

Landmarks known before any observation (a surveyed map, a restored snapshot) are given to
every group and do not link groups: with a surveyed map (centimetre sigmas) the groups are
conditionally independent given the map, which is what they are treated as.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np

from gateway.estimator.base import Backend, Obs, RangeObs, RobotEstimate, UpdateStats
from gateway.estimator.config import FilterConfig
from gateway.estimator.ekfslam import EkfSlamBackend
from gateway.estimator.fastslam import ParticleBackend, TeamMap


class GroupedBackend(Backend):
    """A back end over all robots made of independent groups (see the module docstring);
    ``make`` builds one group's back end from the configuration."""

    def __init__(self, config: FilterConfig, make: Callable[[FilterConfig], Backend]) -> None:
        super().__init__(config)
        self.make = make
        one = make(config)
        self.name, self.samples_poses = one.name, one.samples_poses
        self.groups: dict[int, Backend] = {}  # group id -> its back end
        self.group_of: dict[int, int] = {}  # robot -> group id
        self.landmark_group: dict[int, int] = {}  # landmark first mapped by a group -> its id
        self.known: dict[int, tuple[np.ndarray, np.ndarray]] = {}  # given to every group
        self.merges = 0
        self._next = 0
        self._rng = np.random.default_rng([config.seed, 104729])

    def _robot_ids(self) -> list[int]:
        return list(self.group_of)

    def group_sizes(self) -> list[int]:
        """Robots per group, largest first."""
        count: dict[int, int] = {}
        for g in self.group_of.values():
            count[g] = count.get(g, 0) + 1
        return sorted(count.values(), reverse=True)

    def _of(self, rid: int) -> Backend:
        return self.groups[self.group_of[rid]]

    # --- robots --------------------------------------------------------------------------
    def add_robot(self, rid: int, t: float, pose: np.ndarray, cov: np.ndarray) -> None:
        g, self._next = self._next, self._next + 1
        be = self.groups[g] = self.make(self.config)
        if self.known:
            _seed(be, self.known)
        be.add_robot(rid, t, pose, cov)
        self.group_of[rid] = g

    def reset_robot(self, rid: int, t: float, pose: np.ndarray, cov: np.ndarray) -> None:
        self._of(rid).reset_robot(rid, t, pose, cov)

    def predict(self, rid: int, dt: float, v: float, w: float) -> None:
        self._of(rid).predict(rid, dt, v, w)

    def diffuse(self, rid: int, cov: np.ndarray) -> None:
        self._of(rid).diffuse(rid, cov)

    def seed_landmarks(self, lms: dict[int, tuple[np.ndarray, np.ndarray]]) -> None:
        """Landmarks known beforehand (world frame): every group, present and future, has them."""
        self.known.update(lms)
        for be in self.groups.values():
            _seed(be, lms)

    # --- observations --------------------------------------------------------------------
    def update(self, rid: int, t: float, obs: list[Obs]) -> UpdateStats:
        return self.groups[self._link(rid, obs)].update(rid, t, obs)

    def update_ranges(self, rid: int, t: float, readings: list[RangeObs]) -> UpdateStats:
        return self.groups[self._link(rid, readings)].update_ranges(rid, t, readings)

    def _link(self, rid: int, obs: Sequence[Obs | RangeObs]) -> int:
        """Merge the groups ``obs`` (taken by ``rid``) links with ``rid``'s; returns its group."""
        g = self.group_of[rid]
        linked = set()
        for o in obs:
            if o.is_robot:
                if self.config.cooperative and o.subject in self.group_of:
                    linked.add(self.group_of[o.subject])
            elif o.subject in self.landmark_group:
                linked.add(self.landmark_group[o.subject])
        for h in sorted(linked - {g}):
            self._merge(g, h)
        for o in obs:
            if not o.is_robot and o.subject not in self.known:
                self.landmark_group.setdefault(o.subject, g)
        return g

    def _merge(self, g: int, h: int) -> None:
        """Group ``h`` joins group ``g`` (``h``'s robots and landmarks move to ``g``)."""
        a, b = self.groups[g], self.groups.pop(h)
        if isinstance(a, ParticleBackend) and isinstance(b, ParticleBackend):
            merge_particle_sets(a, b, self._rng)
        elif isinstance(a, EkfSlamBackend) and isinstance(b, EkfSlamBackend):
            merge_ekf_states(a, b)
        else:
            raise TypeError(f"cannot merge {type(a).__name__} and {type(b).__name__}")
        for r, grp in self.group_of.items():
            if grp == h:
                self.group_of[r] = g
        for lid, grp in self.landmark_group.items():
            if grp == h:
                self.landmark_group[lid] = g
        self.merges += 1

    # --- estimates -----------------------------------------------------------------------
    def robot_estimate(self, rid: int, t: float) -> RobotEstimate:
        return self._of(rid).robot_estimate(rid, t)

    def robot_estimates(self, rids: list[int]) -> dict[int, RobotEstimate]:
        by_group: dict[int, list[int]] = {}
        for r in rids:
            by_group.setdefault(self.group_of[r], []).append(r)
        out: dict[int, RobotEstimate] = {}
        for g, members in by_group.items():
            out.update(self.groups[g].robot_estimates(members))
        return {r: out[r] for r in rids}

    def landmarks(self) -> dict[int, tuple[np.ndarray, np.ndarray]]:
        """Every landmark, from the group that mapped it (a known one: from the first group
        that has it)."""
        out: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        for g, be in self.groups.items():
            for lid, est in be.landmarks().items():
                if self.landmark_group.get(lid, g) == g:
                    out.setdefault(lid, est)
        return out


def _seed(be: Backend, lms: dict[int, tuple[np.ndarray, np.ndarray]]) -> None:
    seed = getattr(be, "seed_landmarks", None)
    if seed is not None:
        seed(lms)


def merge_particle_sets(a: ParticleBackend, b: ParticleBackend, rng: np.random.Generator) -> None:
    """``b``'s robots and map join ``a``'s particles (in place in ``a``): ``b``'s particles
    randomly permuted, particle ``i`` = (``a``'s ``i``, ``b``'s ``i``) with the product of their
    weights."""
    ib = rng.permutation(a.team.n)
    logw = a.team.logw + b.team.logw[ib]
    for rid, rp in b.poses.items():
        rp.rebind(a.lineage)
        rp.xbar, rp.sigma = rp.xbar[ib], rp.sigma[ib]
        a.poses[rid] = rp
    ta, tb = a.team, b.team
    na = len(ta.slots)
    new = [lid for lid in tb.slots if lid not in ta.slots]  # a landmark both know: a's copy
    sb = np.array([tb.slots[lid] for lid in new], dtype=np.int64)
    mu = np.concatenate([ta.lm_mu[:, :na], tb.lm_mu[ib][:, sb]], axis=1)
    P = np.concatenate([ta.lm_P[:, :na], tb.lm_P[ib][:, sb]], axis=1)
    slots = dict(ta.slots) | {lid: na + k for k, lid in enumerate(new)}
    a.team = TeamMap(logw - logw.max(), mu, P, slots)
    a.consider = a.consider.merged(b.consider)
    a.resamples += b.resamples


def merge_ekf_states(a: EkfSlamBackend, b: EkfSlamBackend) -> None:
    """``b``'s robots and landmarks join ``a``'s state (in place in ``a``): the means stacked,
    the covariance block-diagonal. A landmark both know keeps ``a``'s estimate."""
    n = a.x.size
    keep = np.ones(b.x.size, dtype=bool)
    for lid, i in b.lm_index.items():
        if lid in a.lm_index:
            keep[i : i + 2] = False
    old_to_new = np.cumsum(keep) - 1 + n
    x = np.concatenate([a.x, b.x[keep]])
    P = np.zeros((x.size, x.size))
    P[:n, :n] = a.P
    P[n:, n:] = b.P[np.ix_(keep, keep)]
    a.x, a.P = x, P
    for rid, i in b.robot_index.items():
        a.robot_index[rid] = int(old_to_new[i])
    for lid, i in b.lm_index.items():
        if lid not in a.lm_index:
            a.lm_index[lid] = int(old_to_new[i])
    a.pending.update(b.pending)
    a.t.update(b.t)
    a.updates.update(b.updates)
