"""Multi-robot FastSLAM with a PSO-guided, weight-corrected proposal (PSO-FastSLAM).

One particle set per robot, structure of arrays: between observations each particle is a
Gaussian ``N(xbar_i, Sigma_i)`` over its pose (odometry moves ``xbar`` and grows ``Sigma`` with the
linearised motion noise); at an observation the pose is *sampled* from a proposal, weighted, and
the particle's landmark EKFs are updated at the sampled pose (FastSLAM 1.0 with known
association). Drawing the accumulated motion once per observation equals drawing it per odometry
step under the linearised motion model, at a fraction of the cost.

Proposals (``PSOConfig.mode``):

* PSO off (FastSLAM 1.0): ``x_i ~ N(xbar_i, Sigma_i)``, ``w_i *= p(z | x_i)``.
* ``proposal`` (default): a swarm started from prior samples maximises
  ``log p(z|x) + log p(x|xbar_i)``; around each member's best pose one Gauss-Newton step and the
  Laplace covariance ``(Sigma_i^-1 + sum H^T S^-1 H)^-1`` give ``q_i``; ``x_i ~ q_i`` and
  ``w_i *= p(z|x_i) p(x_i|xbar_i) / q_i(x_i)``. This is ordinary importance sampling, so the filter
  stays a proper sampler however the swarm moved (NEES checks it).
* ``move``: the paper's scheme, ``x_i = pbest_i``, ``w_i *= p(z|x_i)``; biased (ablation).
* ``laplace-only``: the corrected proposal linearised at ``xbar_i`` without a swarm (ablation).

Robot-robot observations (eq. 11-14): when robot i sees robot j, i's particles weight by the
likelihood of ``z`` with j's current estimate as a Gaussian target, and j's particles take the
implied position measurement of j (from i's estimate) as an exact Kalman update of each
particle's Gaussian. Both use the other's estimate from *before* this observation, and each side
gets the observation with its noise covariance doubled, so the information in one observation is
used once in total (split evenly), not twice: no double counting.

Resampling: low-variance (systematic), when ``N_eff = 1 / sum w^2 < threshold * N`` (eq. 17), by
index copy of every array. Weights are kept in log space.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from gateway.estimator.base import Backend, Obs, RobotEstimate, UpdateStats, obs_arrays
from gateway.estimator.config import FilterConfig
from gateway.estimator.likelihood import Targets, innovate, loglik, pose_information
from gateway.estimator.models import integrate, sym3_inv, wrap
from gateway.estimator.pso import run_swarm

SIGMA_FLOOR = np.diag([1e-6, 1e-6, 1e-6])  # keeps a just-updated particle's Gaussian invertible
ROBOT_OBS_SPLIT = 2.0  # each side of a robot-robot observation gets R * 2 (information split)


@dataclass
class RobotParticles:
    """The particle set of one robot; every array's first axis is the particle."""

    xbar: np.ndarray  # (N,3)
    sigma: np.ndarray  # (N,3,3)
    logw: np.ndarray  # (N,)
    lm_mu: np.ndarray  # (N,L,2)
    lm_P: np.ndarray  # (N,L,2,2)
    slots: dict[int, int] = field(default_factory=dict)
    pending: list[tuple[float, float, float]] = field(default_factory=list)
    t: float = 0.0
    updates: int = 0
    rng: np.random.Generator = field(default_factory=np.random.default_rng)

    @property
    def n(self) -> int:
        return self.xbar.shape[0]

    def weights(self) -> np.ndarray:
        w = np.exp(self.logw - self.logw.max())
        return w / w.sum()

    def slot(self, lm: int) -> int:
        s = self.slots.get(lm)
        if s is None:
            s = len(self.slots)
            if s >= self.lm_mu.shape[1]:
                grow = max(8, self.lm_mu.shape[1])
                self.lm_mu = np.concatenate([self.lm_mu, np.zeros((self.n, grow, 2))], axis=1)
                self.lm_P = np.concatenate([self.lm_P, np.zeros((self.n, grow, 2, 2))], axis=1)
            self.slots[lm] = s
        return s


class ParticleBackend(Backend):
    """PSO-FastSLAM (``config.pso.enabled``) or plain FastSLAM 1.0 over all robots."""

    def __init__(self, config: FilterConfig) -> None:
        super().__init__(config)
        self.name = "pso-fastslam" if config.pso.enabled else "fastslam"
        self.sets: dict[int, RobotParticles] = {}
        self.last_swarm_history: list[float] = []

    # --- robots and motion -------------------------------------------------------------
    def _robot_ids(self) -> list[int]:
        return list(self.sets)

    def add_robot(self, rid: int, t: float, pose: np.ndarray, cov: np.ndarray) -> None:
        n = self.config.particles
        xbar = np.tile(np.asarray(pose, float), (n, 1))
        sigma = np.tile(np.asarray(cov, float), (n, 1, 1))
        # One random stream per robot: a robot's draws do not depend on how the events of
        # other robots interleave with its own (replays through the radio reproduce eval).
        self.sets[rid] = RobotParticles(
            xbar,
            sigma,
            np.zeros(n),
            np.zeros((n, 8, 2)),
            np.zeros((n, 8, 2, 2)),
            t=t,
            rng=np.random.default_rng([self.config.seed, rid]),
        )

    def predict(self, rid: int, dt: float, v: float, w: float) -> None:
        ps = self.sets[rid]
        ps.pending.append((dt, v, w))
        ps.t += dt
        if len(ps.pending) >= 512:
            self._flush(ps)

    def _flush(self, ps: RobotParticles) -> None:
        if not ps.pending:
            return
        segs = np.asarray(ps.pending)
        ps.pending.clear()
        ps.xbar, G, Q = integrate(ps.xbar, segs, self.config.motion)
        ps.sigma = G @ ps.sigma @ G.transpose(0, 2, 1) + Q

    # --- estimates ---------------------------------------------------------------------
    def robot_estimate(self, rid: int, t: float) -> RobotEstimate:
        ps = self.sets[rid]
        self._flush(ps)
        w = ps.weights()
        mean = _weighted_pose_mean(ps.xbar, w)
        e = ps.xbar - mean
        e[:, 2] = wrap(e[:, 2])
        cov = np.einsum("n,na,nb->ab", w, e, e) + np.einsum("n,nab->ab", w, ps.sigma)
        return RobotEstimate(rid, ps.t, mean, cov, float(1.0 / np.sum(w * w)), ps.updates)

    def landmarks(self) -> dict[int, tuple[np.ndarray, np.ndarray]]:
        """Information-weighted fusion over robots of each robot's particle-mixture estimate."""
        acc: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        for ps in self.sets.values():
            if not ps.slots:
                continue
            w = ps.weights()
            ids = list(ps.slots)
            idx = np.array([ps.slots[i] for i in ids])
            mu = ps.lm_mu[:, idx]  # (N,L,2)
            m = np.einsum("n,nla->la", w, mu)
            e = mu - m
            P = np.einsum("n,nlab->lab", w, ps.lm_P[:, idx]) + np.einsum("n,nla,nlb->lab", w, e, e)
            for k, lid in enumerate(ids):
                info = np.linalg.inv(P[k])
                if lid in acc:
                    i0, v0 = acc[lid]
                    acc[lid] = (i0 + info, v0 + info @ m[k])
                else:
                    acc[lid] = (info, info @ m[k])
        out = {}
        for lid, (info, vec) in acc.items():
            cov = np.linalg.inv(info)
            out[lid] = (cov @ vec, cov)
        return out

    # --- observation update ------------------------------------------------------------
    def update(self, rid: int, t: float, obs: list[Obs]) -> UpdateStats:
        ps = self.sets[rid]
        self._flush(ps)
        stats = UpdateStats()
        lm_obs = [o for o in obs if not o.is_robot]
        rb_obs = [o for o in obs if o.is_robot and o.subject in self.sets and o.subject != rid]
        if not self.config.cooperative:
            rb_obs = []
        # Snapshot the observed robots' estimates before anything changes (no double counting).
        partners = {o.subject: self.robot_estimate(o.subject, t) for o in rb_obs}
        me = self.robot_estimate(rid, t) if rb_obs else None

        if self.config.share_map:
            for o in lm_obs:
                if o.subject not in ps.slots:
                    self._adopt_shared_landmark(rid, ps, o.subject)
        seen = [o for o in lm_obs if o.subject in ps.slots]
        new = [o for o in lm_obs if o.subject not in ps.slots]
        # A landmark seen twice in one batch: the second sighting waits for the next pass.
        seen, later = _unique_subjects(seen)
        targets = self._targets(ps, seen, rb_obs, partners)
        x = self._sample_pose(ps, targets, stats)
        if seen:
            self._update_landmarks(ps, x, seen)
        ps.xbar = x
        ps.sigma = np.zeros_like(ps.sigma)
        for o in new:
            self._init_landmark(ps, x, o)
        if later:
            self._update_landmarks(ps, x, later)
        # The observed robots take the implied position measurement (their half).
        assert me is not None or not rb_obs
        for o in rb_obs:
            self._robot_position_update(self.sets[o.subject], me, o)  # type: ignore[arg-type]
        ps.updates += 1
        for s in {rid, *partners}:
            resampled, n_eff = self._maybe_resample(self.sets[s])
            if s == rid:
                stats.resampled, stats.n_eff = resampled, n_eff
        return stats

    def _targets(
        self,
        ps: RobotParticles,
        seen: list[Obs],
        rb_obs: list[Obs],
        partners: dict[int, RobotEstimate],
    ) -> Targets | None:
        if not seen and not rb_obs:
            return None
        n = ps.n
        parts_mu, parts_P, zs, r11s, r22s = [], [], [], [], []
        if seen:
            idx = np.array([ps.slots[o.subject] for o in seen])
            parts_mu.append(ps.lm_mu[:, idx])
            parts_P.append(ps.lm_P[:, idx])
            z, r11, r22 = obs_arrays(seen, self.config.sensor)
            zs.append(z), r11s.append(r11), r22s.append(r22)
        if rb_obs:
            mu = np.stack([partners[o.subject].mean[:2] for o in rb_obs])
            P = np.stack([partners[o.subject].cov[:2, :2] for o in rb_obs])
            parts_mu.append(np.broadcast_to(mu, (n, *mu.shape)))
            parts_P.append(np.broadcast_to(P, (n, *P.shape)))
            z, r11, r22 = obs_arrays(rb_obs, self.robot_sensor, ROBOT_OBS_SPLIT)
            zs.append(z), r11s.append(r11), r22s.append(r22)
        mu = np.concatenate(parts_mu, axis=1)
        P = np.concatenate(parts_P, axis=1)
        return Targets(
            mu,
            P[..., 0, 0],
            P[..., 0, 1],
            P[..., 1, 1],
            np.concatenate(zs),
            np.concatenate(r11s),
            np.concatenate(r22s),
            self.config.sensor.gate_nis,
        )

    def _sample_pose(
        self, ps: RobotParticles, tg: Targets | None, stats: UpdateStats
    ) -> np.ndarray:
        """Draw each particle's pose at the observation time and update its log-weight."""
        sigma = ps.sigma + SIGMA_FLOOR
        L = np.linalg.cholesky(sigma)
        eps = ps.rng.standard_normal(ps.xbar.shape)
        prior_draw = ps.xbar + np.einsum("nab,nb->na", L, eps)
        prior_draw[:, 2] = wrap(prior_draw[:, 2])
        pso = self.config.pso
        if tg is None:
            return prior_draw
        if not pso.enabled:
            ps.logw += loglik(prior_draw, tg)
            return prior_draw
        Linv = np.linalg.inv(L)

        def log_prior(x: np.ndarray) -> np.ndarray:
            e = x - ps.xbar
            e[:, 2] = wrap(e[:, 2])
            y = np.einsum("nab,nb->na", Linv, e)
            return -0.5 * (y * y).sum(1)

        # The swarm runs only where the prior misses the likelihood: when the particles' own
        # prediction already explains the observations (mean NIS per observation at the prior
        # mean below ``trigger_nis``), the Laplace proposal at the prior mean is as good.
        at_prior = innovate(ps.xbar, tg)
        prior_fit = at_prior.loglik.sum(axis=1)
        missed = float(np.mean(at_prior.nis)) > pso.trigger_nis
        if pso.mode == "laplace-only" or (pso.mode == "proposal" and not missed):
            lin = ps.xbar.copy()
        else:
            vmax = pso.v_max_sigma * np.sqrt(np.diagonal(sigma, axis1=1, axis2=2))
            res = run_swarm(prior_draw, lambda x: loglik(x, tg) + log_prior(x), vmax, pso, ps.rng)
            self.last_swarm_history = res.history
            stats.pso_iterations = res.iterations
            stats.pso_moved_m = float(np.mean(np.hypot(*(res.pbest - prior_draw)[:, :2].T)))
            if pso.mode == "move":
                ps.logw += loglik(res.pbest, tg)
                return res.pbest
            # Start Gauss-Newton from the better of the prior mean and the swarm's best.
            lin = np.where((res.pbest_fit > prior_fit)[:, None], res.pbest, ps.xbar)
        # Laplace proposal: Gauss-Newton steps on log prior + log likelihood from ``lin``.
        prec = sym3_inv(sigma)
        mean_q = lin
        for _ in range(max(1, pso.gauss_newton_steps)):
            inn = innovate(mean_q, tg)
            info, grad = pose_information(inn)
            e = mean_q - ps.xbar
            e[:, 2] = wrap(e[:, 2])
            cov_q = sym3_inv(prec + info)
            cov_q = 0.5 * (cov_q + cov_q.transpose(0, 2, 1))
            step = np.einsum("nab,nb->na", cov_q, grad - np.einsum("nab,nb->na", prec, e))
            mean_q = mean_q + step
            mean_q[:, 2] = wrap(mean_q[:, 2])
        Lq = np.linalg.cholesky(cov_q)
        eq = ps.rng.standard_normal(ps.xbar.shape)
        x = mean_q + np.einsum("nab,nb->na", Lq, eq)
        x[:, 2] = wrap(x[:, 2])
        # log q(x) relative to log prior: both normalisers differ by their log-determinants.
        log_q = -0.5 * (eq * eq).sum(1) - np.log(np.diagonal(Lq, axis1=1, axis2=2)).sum(1)
        log_p = log_prior(x) - np.log(np.diagonal(L, axis1=1, axis2=2)).sum(1)
        ps.logw += loglik(x, tg) + log_p - log_q
        return x

    def _update_landmarks(self, ps: RobotParticles, x: np.ndarray, seen: list[Obs]) -> None:
        idx = np.array([ps.slots[o.subject] for o in seen])
        mu, P = ps.lm_mu[:, idx], ps.lm_P[:, idx]
        z, r11, r22 = obs_arrays(seen, self.config.sensor)
        tg = Targets(mu, P[..., 0, 0], P[..., 0, 1], P[..., 1, 1], z, r11, r22, 1e9)
        inn = innovate(x, tg)
        H = np.empty((*mu.shape[:2], 2, 2))
        H[..., 0, 0] = inn.dx / inn.r
        H[..., 0, 1] = inn.dy / inn.r
        H[..., 1, 0] = -inn.dy / inn.q
        H[..., 1, 1] = inn.dx / inn.q
        Si = np.empty_like(H)
        Si[..., 0, 0] = inn.si11
        Si[..., 0, 1] = Si[..., 1, 0] = inn.si12
        Si[..., 1, 1] = inn.si22
        K = P @ H.transpose(0, 1, 3, 2) @ Si  # (N,K,2,2)
        gated = (inn.nis <= self.config.sensor.gate_nis)[..., None]
        nu = np.stack([inn.nu_r, inn.nu_b], axis=-1)
        mu_new = mu + gated * np.einsum("nkab,nkb->nka", K, nu)
        IKH = np.eye(2) - K @ H
        P_new = IKH @ P
        P_new = np.where(gated[..., None], 0.5 * (P_new + P_new.transpose(0, 1, 3, 2)), P)
        ps.lm_mu[:, idx] = mu_new
        ps.lm_P[:, idx] = P_new

    def _adopt_shared_landmark(self, rid: int, ps: RobotParticles, lid: int) -> None:
        """First sighting by ``rid`` of a landmark other robots have mapped: start every
        particle's EKF from their fused estimate, covariance doubled, so this sighting both
        localizes the robot against the shared map and refines it. Each robot adopts a
        landmark once, so information shared this way is counted at most once per robot, and
        the doubling keeps the adopted prior conservative (as for robot-robot observations)."""
        infos = []
        for other, po in self.sets.items():
            s = po.slots.get(lid)
            if other == rid or s is None:
                continue
            w = po.weights()
            mu = po.lm_mu[:, s]
            m = w @ mu
            e = mu - m
            P = np.einsum("n,nab->ab", w, po.lm_P[:, s]) + np.einsum("n,na,nb->ab", w, e, e)
            infos.append((np.linalg.inv(P), m))
        if not infos:
            return
        info = sum(i for i, _ in infos)
        cov = np.linalg.inv(info)
        mean = cov @ sum(i @ m for i, m in infos)
        s = ps.slot(lid)
        ps.lm_mu[:, s] = mean
        ps.lm_P[:, s] = ROBOT_OBS_SPLIT * cov

    def _init_landmark(self, ps: RobotParticles, x: np.ndarray, o: Obs) -> None:
        s = ps.slot(o.subject)
        z, r11, r22 = obs_arrays([o], self.config.sensor)
        r, b = z[0]
        phi = x[:, 2] + b
        c, sn = np.cos(phi), np.sin(phi)
        ps.lm_mu[:, s, 0] = x[:, 0] + r * c
        ps.lm_mu[:, s, 1] = x[:, 1] + r * sn
        G = np.empty((ps.n, 2, 2))
        G[:, 0, 0], G[:, 0, 1] = c, -r * sn
        G[:, 1, 0], G[:, 1, 1] = sn, r * c
        R = np.diag([r11[0], r22[0]])
        ps.lm_P[:, s] = G @ R @ G.transpose(0, 2, 1)

    def _robot_position_update(self, pj: RobotParticles, me: RobotEstimate, o: Obs) -> None:
        """Robot j's share of "i saw j at (r, b)": a linear position fix for each particle."""
        z, r11, r22 = obs_arrays([o], self.robot_sensor, ROBOT_OBS_SPLIT)
        r, b = z[0]
        phi = me.mean[2] + b
        c, sn = np.cos(phi), np.sin(phi)
        fix = me.mean[:2] + r * np.array([c, sn])
        J = np.array([[1.0, 0.0, -r * sn], [0.0, 1.0, r * c]])
        G = np.array([[c, -r * sn], [sn, r * c]])
        C = J @ me.cov @ J.T + G @ np.diag([r11[0], r22[0]]) @ G.T
        S = pj.sigma[:, :2, :2] + C  # (N,2,2)
        Si = np.linalg.inv(S)
        nu = fix - pj.xbar[:, :2]
        nis = np.einsum("na,nab,nb->n", nu, Si, nu)
        gate = self.robot_sensor.gate_nis
        if np.min(nis) > gate:  # inconsistent with every particle: an outlier, skip it
            return
        _, logdet = np.linalg.slogdet(S)
        pj.logw += -0.5 * (np.minimum(nis, gate) + logdet)
        K = pj.sigma[:, :, :2] @ Si  # (N,3,2)
        pj.xbar = pj.xbar + np.einsum("nab,nb->na", K, nu)
        pj.xbar[:, 2] = wrap(pj.xbar[:, 2])
        pj.sigma = pj.sigma - K @ pj.sigma[:, :2, :]
        pj.sigma = 0.5 * (pj.sigma + pj.sigma.transpose(0, 2, 1))

    def _maybe_resample(self, ps: RobotParticles) -> tuple[bool, float]:
        w = ps.weights()
        n_eff = float(1.0 / np.sum(w * w))
        if n_eff >= self.config.resample_threshold * ps.n:
            return False, n_eff
        idx = low_variance_indices(w, ps.rng)
        ps.xbar, ps.sigma = ps.xbar[idx], ps.sigma[idx]
        ps.lm_mu, ps.lm_P = ps.lm_mu[idx], ps.lm_P[idx]
        ps.logw = np.zeros(ps.n)
        return True, n_eff


def low_variance_indices(w: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Systematic resampling: indices drawn with one uniform offset (w normalised)."""
    n = w.shape[0]
    positions = (rng.random() + np.arange(n)) / n
    cum = np.cumsum(w)
    cum[-1] = 1.0
    return np.searchsorted(cum, positions, side="right")


def _weighted_pose_mean(x: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Weighted mean with a circular mean for the heading."""
    return np.array(
        [w @ x[:, 0], w @ x[:, 1], np.arctan2(w @ np.sin(x[:, 2]), w @ np.cos(x[:, 2]))]
    )


def _unique_subjects(obs: list[Obs]) -> tuple[list[Obs], list[Obs]]:
    first: dict[int, Obs] = {}
    later: list[Obs] = []
    for o in obs:
        if o.subject in first:
            later.append(o)
        else:
            first[o.subject] = o
    return list(first.values()), later
