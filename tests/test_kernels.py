"""The compiled kernels against straightforward per-particle numpy written here (the maths of
eq. 8 and the EKF/Laplace formulas), on random problems."""

from __future__ import annotations

import numpy as np
import pytest

from gateway.estimator import kernels
from gateway.estimator.config import MotionNoise
from gateway.estimator.models import integrate, wrap

RNG = np.random.default_rng(42)


def _problem(n: int = 7, k: int = 4):
    pose = np.column_stack([RNG.normal(0, 1, n), RNG.normal(0, 1, n), RNG.uniform(-3, 3, n)])
    mu = RNG.uniform(-6, 6, (n, k, 2))
    A = RNG.normal(0, 0.2, (n, k, 2, 2))
    P = A @ A.transpose(0, 1, 3, 2) + 0.01 * np.eye(2)
    z = np.column_stack([RNG.uniform(1, 8, k), RNG.uniform(-3, 3, k)])
    r11, r22 = RNG.uniform(0.01, 0.1, k), RNG.uniform(1e-4, 1e-3, k)
    return pose, mu, P, z, r11, r22


def _h(x: np.ndarray, m: np.ndarray) -> np.ndarray:
    d = m - x[:2]
    return np.array([np.hypot(*d), wrap(np.arctan2(d[1], d[0]) - x[2])])


def _jacobians(x: np.ndarray, m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    dx, dy = m - x[:2]
    q = dx * dx + dy * dy
    r = np.sqrt(q)
    Hm = np.array([[dx / r, dy / r], [-dy / q, dx / q]])
    Hx = np.array([[-dx / r, -dy / r, 0.0], [dy / q, -dx / q, -1.0]])
    return Hx, Hm


def _ref_loglik(pose, mu, P, z, r11, r22, gate):
    out = np.zeros(len(pose))
    for i, x in enumerate(pose):
        for j in range(len(z)):
            _, Hm = _jacobians(x, mu[i, j])
            S = Hm @ P[i, j] @ Hm.T + np.diag([r11[j], r22[j]])
            nu = z[j] - _h(x, mu[i, j])
            nu[1] = wrap(nu[1])
            nis = nu @ np.linalg.solve(S, nu)
            out[i] += -0.5 * (min(nis, gate) + np.log(np.linalg.det(S)) + 2 * np.log(2 * np.pi))
    return out


@pytest.mark.parametrize("gate", [1e9, 3.0])
def test_loglik_matches_per_particle_reference(gate: float) -> None:
    pose, mu, P, z, r11, r22 = _problem()
    got = kernels.loglik(pose, mu, P[..., 0, 0], P[..., 0, 1], P[..., 1, 1], z, r11, r22, gate)
    np.testing.assert_allclose(got, _ref_loglik(pose, mu, P, z, r11, r22, gate), rtol=1e-10)


def test_landmark_update_matches_ekf_reference() -> None:
    pose, mu, P, z, r11, r22 = _problem()
    lm_mu, lm_P = mu.copy(), P.copy()
    idx = np.arange(len(z), dtype=np.int64)
    kernels.update_landmarks(pose, lm_mu, lm_P, idx, z, r11, r22, 1e9)
    for i, x in enumerate(pose):
        for j in range(len(z)):
            _, H = _jacobians(x, mu[i, j])
            S = H @ P[i, j] @ H.T + np.diag([r11[j], r22[j]])
            K = P[i, j] @ H.T @ np.linalg.inv(S)
            nu = z[j] - _h(x, mu[i, j])
            nu[1] = wrap(nu[1])
            np.testing.assert_allclose(lm_mu[i, j], mu[i, j] + K @ nu, rtol=1e-10)
            np.testing.assert_allclose(lm_P[i, j], (np.eye(2) - K @ H) @ P[i, j], atol=1e-12)


def test_laplace_proposal_is_the_posterior_mode_and_weights_are_exact() -> None:
    _, mu, P, _, r11, r22 = _problem(n=5, k=3)
    # Known landmarks (S = R does not depend on the pose): Gauss-Newton's fixed point is then
    # the exact mode of the log posterior.
    P = np.broadcast_to(1e-12 * np.eye(2), P.shape).copy()
    truth = np.array([0.3, -0.2, 0.5])
    mu = mu[:1] + RNG.normal(0, 0.02, mu.shape)  # similar maps, data consistent with them
    z = np.array([_h(truth, mu[0, j]) for j in range(3)]) + RNG.normal(0, 0.02, (3, 2))
    xbar = truth + RNG.normal(0, 0.05, (5, 3))
    sigma = np.tile(np.diag([0.02, 0.02, 0.005]), (5, 1, 1))
    eps = np.zeros((5, 3))
    prior_draw, prec = kernels.prior_sample(xbar, sigma, eps)
    np.testing.assert_allclose(prior_draw[:, :2], xbar[:, :2])
    np.testing.assert_allclose(prec, np.linalg.inv(sigma), rtol=1e-10)
    p11, p12, p22 = P[..., 0, 0], P[..., 0, 1], P[..., 1, 1]
    tg = (mu, p11, p12, p22, z, r11, r22)
    x, dlogw = kernels.laplace_sample(xbar, sigma, prec, xbar, *tg, 1e9, 20, eps)
    # eps = 0: x is the mode of log posterior (numerical gradient ~ 0 in every coordinate).
    for d in range(3):
        step = np.zeros(3)
        step[d] = 1e-6
        up = kernels.log_posterior(x + step, xbar, prec, *tg, 1e9)
        dn = kernels.log_posterior(x - step, xbar, prec, *tg, 1e9)
        assert np.all(np.abs(up - dn) / 2e-6 < 1e-3 * (1 + np.abs(up)))
    # The weight is log p(z|x) + log N(x; xbar, sigma) - log N(x; m, C) with C the Laplace
    # covariance (prior precision + sum H^T S^-1 H)^-1; at eps = 0, x = m.
    ll = _ref_loglik(x, mu, P, z, r11, r22, 1e9)
    for i in range(5):
        info = prec[i].copy()
        for j in range(3):
            Hx, Hm = _jacobians(x[i], mu[i, j])
            S = Hm @ P[i, j] @ Hm.T + np.diag([r11[j], r22[j]])
            info += Hx.T @ np.linalg.solve(S, Hx)
        e = x[i] - xbar[i]
        e[2] = wrap(e[2])
        log_p = -0.5 * e @ prec[i] @ e - 0.5 * np.log(np.linalg.det(sigma[i]))
        log_q = 0.5 * np.log(np.linalg.det(info))  # -0.5 log det C at its own mean
        np.testing.assert_allclose(dlogw[i], ll[i] + log_p - log_q, rtol=1e-4, atol=1e-4)


def test_sighting_conditions_the_observed_robot_like_a_kalman_update() -> None:
    n = 6
    xbar = RNG.normal(0, 1, (n, 3))
    A = RNG.normal(0, 0.3, (n, 3, 3))
    sigma = A @ A.transpose(0, 2, 1) + 0.01 * np.eye(3)
    x = RNG.normal(0, 1, (n, 3))
    r, b, r11, r22 = 2.0, 0.4, 0.01, 0.0004
    xb, sg = xbar.copy(), sigma.copy()
    kernels.condition_on_sighting(xb, sg, x, r, b, r11, r22, 0.0, 1e9)
    for i in range(n):
        phi = x[i, 2] + b
        fix = x[i, :2] + r * np.array([np.cos(phi), np.sin(phi)])
        G = np.array([[np.cos(phi), -r * np.sin(phi)], [np.sin(phi), r * np.cos(phi)]])
        H = np.eye(3)[:2]
        S = H @ sigma[i] @ H.T + G @ np.diag([r11, r22]) @ G.T
        K = sigma[i] @ H.T @ np.linalg.inv(S)
        want = xbar[i] + K @ (fix - xbar[i, :2])
        want[2] = wrap(want[2])
        np.testing.assert_allclose(xb[i], want, rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(sg[i], (np.eye(3) - K @ H) @ sigma[i], rtol=1e-9, atol=1e-12)


def test_propagate_equals_linearised_motion_of_each_particle() -> None:
    pose = RNG.normal(0, 1, (20, 3))
    segs = np.column_stack(
        [RNG.uniform(0.005, 0.05, 30), RNG.normal(0.1, 0.05, 30), RNG.normal(0, 0.5, 30)]
    )
    noise = MotionNoise(q_xy=0.001)
    A = RNG.normal(0, 0.1, (20, 3, 3))
    sigma = A @ A.transpose(0, 2, 1)
    end, G, Q = integrate(pose, segs, noise)
    xb, sg = pose.copy(), sigma.copy()
    m = kernels.path_moments(segs, noise.alpha_v, noise.q_v, noise.alpha_w, noise.q_w)
    kernels.propagate(xb, sg, m, noise.q_xy)
    np.testing.assert_allclose(xb, end, atol=1e-12)
    np.testing.assert_allclose(sg, G @ sigma @ G.transpose(0, 2, 1) + Q, atol=1e-12)
    # Step by step with the midpoint rule, per particle, gives the same end pose.
    p = pose.copy()
    for dt, v, w in segs:
        mid = p[:, 2] + 0.5 * w * dt
        p[:, 0] += v * dt * np.cos(mid)
        p[:, 1] += v * dt * np.sin(mid)
        p[:, 2] += w * dt
    np.testing.assert_allclose(end[:, :2], p[:, :2], atol=1e-12)
    np.testing.assert_allclose(wrap(end[:, 2] - p[:, 2]), 0, atol=1e-12)


def test_a_swarm_move_is_eq_4_and_5_as_numpy_writes_them_bit_for_bit() -> None:
    """``swarm_move`` and ``swarm_best`` against the whole-array numpy form of one PSO step
    (velocity, clamp, position, heading wrap, personal and global bests): equal bit for bit,
    so the swarm's results (and the filter's) do not move with the kernels."""
    n = 50
    x = np.column_stack([RNG.normal(0, 2, (n, 2)), RNG.uniform(-3.1, 3.1, n)])
    vel, pbest = RNG.normal(0, 0.3, (n, 3)), x + RNG.normal(0, 0.5, (n, 3))
    pbest[:, 2] = wrap(pbest[:, 2])
    gbest, r1, r2 = pbest[3].copy(), RNG.random((n, 3)), RNG.random((n, 3))
    vmax = np.abs(RNG.normal(0, 0.4, (n, 3)))
    w, c1, c2 = 0.7, 1.49445, 1.49445
    d_p, d_g = pbest - x, gbest - x
    d_p[:, 2], d_g[:, 2] = wrap(d_p[:, 2]), wrap(d_g[:, 2])
    want_v = np.clip(w * vel + c1 * r1 * d_p + c2 * r2 * d_g, -vmax, vmax)
    want_x = x + want_v
    want_x[:, 2] = wrap(want_x[:, 2])
    kernels.swarm_move(x, vel, pbest, gbest, r1, r2, w, c1, c2, vmax)
    np.testing.assert_array_equal(vel, want_v)
    np.testing.assert_array_equal(x, want_x)
    f, pfit = RNG.normal(0, 1, n), RNG.normal(0, 1, n)
    better = f > pfit
    want_best, want_fit = pbest.copy(), pfit.copy()
    want_best[better], want_fit[better] = x[better], f[better]
    g = kernels.swarm_best(x, f, pbest, pfit)
    assert g == int(np.argmax(want_fit)) and better.any() and not better.all()
    np.testing.assert_array_equal(pbest, want_best)
    np.testing.assert_array_equal(pfit, want_fit)


def test_pose_mixture_is_the_weighted_mean_and_mixture_covariance() -> None:
    """The served estimate (eq. 18-19) against numpy: weighted mean position, circular mean
    heading across the wrap, spread (heading differences wrapped) plus the particles' own."""
    n = 60
    w = RNG.random(n)
    w /= w.sum()
    xbar = np.column_stack([RNG.normal(1, 0.3, (n, 2)), wrap(np.pi + RNG.normal(0, 0.2, n))])
    A = RNG.normal(0, 0.1, (n, 3, 3))
    sigma = A @ A.transpose(0, 2, 1)
    heading = np.arctan2(w @ np.sin(xbar[:, 2]), w @ np.cos(xbar[:, 2]))
    want_mean = np.array([w @ xbar[:, 0], w @ xbar[:, 1], heading])
    e = xbar - want_mean
    e[:, 2] = wrap(e[:, 2])
    want_cov = (w[:, None, None] * (e[:, :, None] * e[:, None, :] + sigma)).sum(0)
    mean, cov = np.empty(3), np.empty((3, 3))
    kernels.pose_mixture(w, xbar, sigma, mean, cov)
    np.testing.assert_allclose(mean, want_mean, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(cov, want_cov, rtol=1e-12, atol=1e-14)
    assert np.abs(e[:, 2]).max() < 1.0  # the headings straddle +-pi: wrapped, not ~2 pi apart


def test_gather_targets_copies_every_particles_landmark_slots() -> None:
    """A frame's landmark targets: ``lm_mu[:, idx]`` and ``lm_P[:, idx]``'s entries, copied."""
    n, slots = 9, 12
    lm_mu = RNG.normal(0, 3, (n, slots, 2))
    A = RNG.normal(0, 0.2, (n, slots, 2, 2))
    lm_P = A @ A.transpose(0, 1, 3, 2)
    idx = np.array([7, 0, 11, 3], dtype=np.int64)
    mu, p11, p12, p22 = kernels.gather_targets(lm_mu, lm_P, idx)
    np.testing.assert_array_equal(mu, lm_mu[:, idx])
    P = lm_P[:, idx]
    for got, want in ((p11, P[..., 0, 0]), (p12, P[..., 0, 1]), (p22, P[..., 1, 1])):
        np.testing.assert_array_equal(got, want)
    assert mu.flags.c_contiguous and p11.flags.c_contiguous


def _ref_sighted(sd_sum, weight, info, idx, var, r, r11, r22, placed, independent):
    """The map consider term's sightings as numpy writes them (the arithmetic
    ``MapConsider.sighted`` had before its kernel), in place; the placed slots' mean variance
    (None: no slot placed)."""
    var = np.maximum(var, 0.0)
    inf = 2.0 / (r11 + r * r * r22)
    if independent:
        w = weight[idx]
        held = np.divide(sd_sum[idx], w, out=np.full(w.shape, np.inf), where=w > 0)
        excess = np.maximum(var - held * held, 0.0)
        var = var - excess
        inf_all = 1.0 / (1.0 / inf + excess)
    else:
        inf_all = inf
    sd = np.sqrt(var)
    np.add.at(sd_sum, idx, inf * sd)
    np.add.at(weight, idx, inf)
    np.add.at(info, idx, inf_all)
    p = idx[placed]
    return ((sd_sum[p] / weight[p]) ** 2 + 1.0 / info[p]).mean() if p.size else None


@pytest.mark.parametrize("independent", [False, True])
def test_consider_sightings_are_the_numpy_formulas_bit_for_bit(independent: bool) -> None:
    """``kernels.consider_sighted`` against the numpy form, exactly: frames of a few
    sightings (a landmark twice in one, landmarks not yet placed, a negative variance, none
    placed) into terms that start empty."""
    size = 6
    got = [np.zeros(size) for _ in range(3)]
    want = [np.zeros(size) for _ in range(3)]
    for frame in range(40):
        k = int(RNG.integers(1, 6))
        idx = RNG.integers(0, size, k).astype(np.int64)
        if frame == 3:
            idx[-1] = idx[0]  # a landmark twice in one frame
        var = RNG.uniform(-1e-4, 4e-3, k)
        r = RNG.uniform(0.3, 6.0, k)
        r11, r22 = RNG.uniform(1e-3, 0.05, k), RNG.uniform(1e-5, 1e-3, k)
        placed = RNG.random(k) < (0.0 if frame == 5 else 0.7)
        mean = kernels.consider_sighted(*got, idx, var, r, r11, r22, placed, independent)
        ref = _ref_sighted(*want, idx, var, r, r11, r22, placed, independent)
        for a, b in zip(got, want, strict=True):
            np.testing.assert_array_equal(a, b)
        assert (np.isnan(mean) and ref is None) or mean == ref, (frame, mean, ref)


def test_a_placements_inherited_variance_is_the_numpy_formula_bit_for_bit() -> None:
    """``kernels.placement_var`` against ``trace(J P J^T) / 2`` as numpy writes it, exactly."""
    A = RNG.normal(0, 0.1, (3, 3))
    P = A @ A.T
    r, b = RNG.uniform(0.2, 8.0, 9), RNG.uniform(-3, 3, 9)
    heading = 2.7
    phi = heading + b
    jx, jy = -r * np.sin(phi), r * np.cos(phi)
    xx = P[0, 0] + 2.0 * jx * P[0, 2] + jx * jx * P[2, 2]
    yy = P[1, 1] + 2.0 * jy * P[1, 2] + jy * jy * P[2, 2]
    np.testing.assert_array_equal(kernels.placement_var(P, heading, r, b), 0.5 * (xx + yy))


def test_following_a_lineage_is_one_index_copy_per_resampling() -> None:
    """``kernels.follow_lineage`` over resamplings ``start..stop-1`` equals indexing the
    arrays by each resampling's indices in turn, oldest first."""
    n = 11
    steps = RNG.integers(0, n, (6, n))
    xbar, sigma = RNG.normal(0, 1, (n, 3)), RNG.normal(0, 1, (n, 3, 3))
    for start, stop in ((0, 6), (2, 5), (4, 4)):
        x, s = kernels.follow_lineage(steps, start, stop, xbar, sigma)
        want_x, want_s = xbar, sigma
        for k in range(start, stop):
            want_x, want_s = want_x[steps[k]], want_s[steps[k]]
        np.testing.assert_array_equal(x, want_x)
        np.testing.assert_array_equal(s, want_s)
