"""The particle filters' range-only update (PSO-FastSLAM and FastSLAM), a part of
:class:`gateway.estimator.fastslam.ParticleBackend`.

A batch of ranges taken by robot ``a`` at one time is fused as a range/bearing batch is
(``fastslam`` module docstring): the observer's pose in each particle is drawn from a proposal
(the prior for FastSLAM; for PSO-FastSLAM the swarm-found mode and its Laplace Gaussian,
weight-corrected), the particle's weight is multiplied by the robust range likelihood, and
the targets are updated at the drawn pose:

* a mapped (or surveyed) landmark: its per-particle EKF, a scalar Kalman step;
* a landmark known so far only by range: its ring of Gaussians (``range_map``), every mode
  updated and reweighted; the landmark becomes an EKF when the ring has narrowed;
* an unseen landmark: a new ring about the drawn position (it does not weigh the particle:
  the first range of an unseen landmark says nothing about the observer);
* another robot ``b``: as robot-robot sightings do, the target is *that particle's*
  Gaussian of b (the likelihood marginal over it), and b's Gaussian is then conditioned on
  the range from the drawn pose of a (``kernels_range.condition_on_range``), so each range
  enters the joint posterior once.

Ranges depend on the position only; the heading is corrected through its correlation with
the position in the motion prior (a robot that drives learns its heading from where its
ranges put it).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from gateway.estimator import compiled_range as kernels_range
from gateway.estimator.base import (
    RangeObs,
    UpdateStats,
    range_arrays,
    range_bearing_scale,
    robust_params,
)
from gateway.estimator.likelihood import RangeTargets

if TYPE_CHECKING:
    from gateway.estimator.fastslam import ParticleBackend

TARGET_FLOOR = 1e-8  # m^2 added to a robot target's position covariance


class RangeOnlyParticles:
    """Mixin of :class:`ParticleBackend`: :meth:`update_ranges`."""

    def update_ranges(
        self: ParticleBackend, rid: int, t: float, readings: list[RangeObs]
    ) -> UpdateStats:
        """Fuse one batch of range-only readings taken by ``rid`` at ``t`` (see the module)."""
        rp, tm = self.poses[rid], self.team
        self._flush(rp)
        rp.gap_posterior = None  # its information is range/bearing only: ranges end it
        stats = UpdateStats()
        lm = [o for o in readings if not o.is_robot]
        rb: list[RangeObs] = []
        if self.config.cooperative:
            rb = [o for o in readings if o.is_robot and o.subject in self.poses]
            rb = [o for o in rb if o.subject != rid]
        rb = list({o.subject: o for o in reversed(rb)}.values())  # one range per robot
        for o in rb:
            self._flush(self.poses[o.subject])
        # One reading per landmark per pass; a repeat is applied after the pose is drawn.
        first: dict[int, RangeObs] = {}
        later = []
        for o in lm:
            if o.subject in first:
                later.append(o)
            else:
                first[o.subject] = o
        mapped = [o for o in first.values() if o.subject in tm.slots]
        ringed = [o for o in first.values() if o.subject in self.rings]
        new = [o for o in first.values() if o.subject not in tm.slots and o not in ringed]
        sensor = self.config.range_sensor
        tg = self._range_targets(mapped, ringed, rb)
        x, dlogw = self._sample_pose(rp, tg, stats)
        if tg is not None:
            stats.nis *= 2.0  # reported per two dimensions, as range/bearing batches are
        bad = ~np.isfinite(dlogw)
        if bad.any():
            dlogw = np.where(bad, -np.inf, dlogw) if not bad.all() else np.zeros_like(dlogw)
            stats.rejected += int(bad.sum())
        tm.logw = tm.logw + dlogw
        if mapped:
            self._range_update_mapped(x, mapped)
        w = tm.weights()
        for o in ringed + later:
            self._range_update_ring_or_slot(x, o, w)
        for o in new:
            z, var, space = range_arrays([o], sensor)
            self.rings.start(o.subject, x, float(z[0]), float(var[0]), int(space[0]), sensor,
                             rp.rng)  # fmt: skip
        rsens = self.robot_range_sensor
        for o in rb:
            z, var, space = range_arrays([o], rsens)
            b = self.poses[o.subject]
            kb = float(range_bearing_scale([o], rsens)[0])
            kernels_range.condition_on_range(
                b.xbar, b.sigma, x, z[0], var[0], space[0], kb, robust_params(rsens), TARGET_FLOOR
            )
        rp.xbar = x
        rp.sigma = np.zeros_like(rp.sigma)
        if tg is not None and tg.heading_var is not None:
            rp.sigma[:, 2, 2] = tg.heading_var  # the heading given the drawn position
        rp.updates += 1
        stats.resampled, stats.n_eff = self._maybe_resample(rp.rng)
        return stats

    def _range_targets(
        self: ParticleBackend, mapped: list[RangeObs], ringed: list[RangeObs], rb: list[RangeObs]
    ) -> RangeTargets | None:
        """The readings' targets as per-particle mixtures, padded to one mode count."""
        tm = self.team
        parts: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []  # mu, P, lw
        n = tm.n
        if mapped:
            idx = np.array([tm.slots[o.subject] for o in mapped])
            lw0 = np.zeros((n, len(idx), 1))
            parts.append((tm.lm_mu[:, idx, None], tm.lm_P[:, idx, None], lw0))
        for o in ringed:
            g = self.rings.rings[o.subject]
            parts.append((g.mu[:, None], g.P[:, None], g.lw[:, None]))
        if rb:
            mu = np.stack([self.poses[o.subject].xbar[:, :2] for o in rb], 1)[:, :, None]
            P = np.stack([self.poses[o.subject].sigma[:, :2, :2] for o in rb], 1)[:, :, None]
            parts.append((mu, P + TARGET_FLOOR * np.eye(2), np.zeros((n, len(rb), 1))))
        if not parts:
            return None
        b = max(p[0].shape[2] for p in parts)
        k = sum(p[0].shape[1] for p in parts)
        mu, P = np.zeros((n, k, b, 2)), np.tile(np.eye(2), (n, k, b, 1, 1))
        lw = np.full((n, k, b), -np.inf)
        c = 0
        for pm, pp, pl in parts:
            kk, bb = pm.shape[1], pm.shape[2]
            mu[:, c : c + kk, :bb], P[:, c : c + kk, :bb], lw[:, c : c + kk, :bb] = pm, pp, pl
            c += kk
        sensor = self.config.range_sensor
        z, var, space = range_arrays(mapped + ringed, sensor)
        kb = range_bearing_scale(mapped + ringed, sensor)
        if rb:
            rs = self.robot_range_sensor
            zr, vr, sr = range_arrays(rb, rs)
            z, var, space = (np.concatenate(p) for p in ((z, zr), (var, vr), (space, sr)))
            kb = np.concatenate((kb, range_bearing_scale(rb, rs)))
        cc = np.ascontiguousarray
        return RangeTargets(
            cc(mu), cc(P[..., 0, 0]), cc(P[..., 0, 1]), cc(P[..., 1, 1]), cc(lw), z, var, space,
            kb, robust_params(sensor),
        )  # fmt: skip

    def _range_update_mapped(self: ParticleBackend, x: np.ndarray, mapped: list[RangeObs]) -> None:
        tm = self.team
        idx = np.array([tm.slots[o.subject] for o in mapped], dtype=np.int64)
        sensor = self.config.range_sensor
        z, var, space = range_arrays(mapped, sensor)
        kb = range_bearing_scale(mapped, sensor)
        kernels_range.update_slots(
            x, tm.lm_mu, tm.lm_P, idx, z, var, space, kb, robust_params(sensor)
        )

    def _range_update_ring_or_slot(
        self: ParticleBackend, x: np.ndarray, o: RangeObs, w: np.ndarray
    ) -> None:
        """A ring's update at the drawn poses (and its collapse into an EKF when narrow)."""
        sensor = self.config.range_sensor
        if o.subject in self.team.slots:
            self._range_update_mapped(x, [o])
            return
        if o.subject not in self.rings:
            return
        z, var, space = range_arrays([o], sensor)
        kb = float(range_bearing_scale([o], sensor)[0])
        self.rings.update(o.subject, x, float(z[0]), float(var[0]), int(space[0]), kb,
                          robust_params(sensor), sensor)  # fmt: skip
        done = self.rings.collapse_if_narrow(o.subject, w, sensor)
        if done is not None:
            s = self.team.slot(o.subject)
            self.team.lm_mu[:, s], self.team.lm_P[:, s] = done
