"""Compiled per-particle kernels for range-only readings (numba), vectorised over particles.

A range target is a Gaussian mixture in each particle: ``B`` modes with means ``mu (N,K,B,2)``,
covariance entries ``p11, p12, p22 (N,K,B)`` and normalised log-weights ``lw (N,K,B)`` (``-inf``
for an unused mode). A mapped landmark or an observed robot is the one-mode case; a landmark
seen so far by range alone is a ring of modes (``gateway.estimator.range_map``). Reading ``j``
is ``z[j]`` with variance ``var[j]`` in metres, or in log metres when ``space[j]`` is 1 (an
RSSI range: the path-loss model is Gaussian in ``ln d``). Per mode the prediction is
``h = |m - p| (1 + kb[j] c^2)`` (or ``ln |m - p|``), ``c`` the target's bearing in the observer's
body frame (``atan2`` of the line of sight minus the observer's heading, held at ``rob[3]``
rad): the sensor's direction-dependent range scale (``RangeSensor.range_scale_per_rad2``; 0 for
a sensor without one, and always 0 in log space). Its target Jacobian ``(h0, h1)`` is
``(1 + kb c^2) u^T + 2 kb c r dc/dm`` (``u`` the unit line of sight, ``dc/dm = (-dy, dx)/r^2``;
divided by ``|m - p|`` in log space), the observer's position Jacobian is ``-(h0, h1)`` and its
heading Jacobian ``ht = -2 kb c r`` (zero where ``c`` is held); ``S = h P h^T + var``.

The robust likelihood ``rob = [kind, a, b, c_max]`` of a scalar innovation ``y`` with variance
``S``: ``kind`` 0 Gaussian with the NIS capped at ``a``; 1 Student-t with ``a`` degrees of freedom
and scale^2 ``S``; 2 ``(1 - a) N(y; 0, S) + a / b``, ``b`` the outliers' span (m; in log
space the density is carried over by the Jacobian ``z``). Each also gives the weight ``w``
(the iteratively reweighted least-squares weight: ``(nu + 1) / (nu + y^2/S)`` for Student-t,
the inlier responsibility for the mixture) by which the Kalman updates and the proposal's
Gauss-Newton steps divide the measurement variance. A reading's likelihood in one particle is
``log sum_k exp(lw_k + l_k)``.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from gateway.estimator.kernels import (
    KERNEL_OPTIONS,
    LOG_2PI,
    _inv3,
    _laplace_draw,
    _newton_step,
    _quad,
    _wrap,
)

NEG_INF = -np.inf


@njit(inline="always", **KERNEL_OPTIONS)
def _robust(y, s, kind, a, b, logsp, z):
    """(log-density, IRLS weight, NIS) of innovation ``y`` with variance ``s``."""
    nis = y * y / s
    if kind == 1.0:
        ll = (
            math.lgamma(0.5 * (a + 1.0)) - math.lgamma(0.5 * a) - 0.5 * math.log(a * math.pi * s)
            - 0.5 * (a + 1.0) * math.log1p(nis / a)
        )  # fmt: skip
        return ll, (a + 1.0) / (a + nis), nis
    if kind == 2.0:
        g = math.log1p(-a) - 0.5 * (nis + math.log(s) + LOG_2PI) if a < 1.0 else NEG_INF
        u = math.log(a / b) + (z if logsp == 1 else 0.0) if a > 0.0 else NEG_INF
        top = max(g, u)
        ll = top + math.log(math.exp(g - top) + math.exp(u - top))
        return ll, math.exp(g - ll), nis
    if nis > a:
        return -0.5 * (a + math.log(s) + LOG_2PI), 0.0, nis
    return -0.5 * (nis + math.log(s) + LOG_2PI), 1.0, nis


@njit(inline="always", **KERNEL_OPTIONS)
def _mode(x, y, th, mx, my, p11, p12, p22, z, var, logsp, kb, cmax):
    """Innovation, its variance, the target Jacobian row (h0, h1) and the observer heading
    Jacobian ``ht`` of one mode seen from pose (x, y, th)."""
    dx = mx - x
    dy = my - y
    r = math.sqrt(max(dx * dx + dy * dy, 1e-12))
    h0, h1 = dx / r, dy / r
    ht = 0.0
    if logsp == 1:
        h0, h1 = h0 / r, h1 / r
        inn = z - math.log(r)
    elif kb != 0.0:
        c = _wrap(math.atan2(dy, dx) - th)
        held = abs(c) >= cmax
        if held:
            c = math.copysign(cmax, c)
        g = 1.0 + kb * c * c
        inn = z - r * g
        h0, h1 = g * h0, g * h1
        if not held:
            q = 2.0 * kb * c / r  # r d(kb c^2)/dm = 2 kb c (-dy, dx) / r
            h0, h1 = h0 - q * dy, h1 + q * dx
            ht = -2.0 * kb * c * r
    else:
        inn = z - r
    s = h0 * h0 * p11 + 2.0 * h0 * h1 * p12 + h1 * h1 * p22 + var
    return inn, s, h0, h1, ht


@njit(inline="always", **KERNEL_OPTIONS)
def _reading_loglik(x, y, th, i, j, mu, p11, p12, p22, lw, z, var, space, kb, rob):
    """Log-likelihood of reading ``j`` for particle ``i`` at pose (x, y, th): the mixture."""
    top = NEG_INF
    acc = 0.0
    for k in range(mu.shape[2]):
        if lw[i, j, k] == NEG_INF:
            continue
        inn, s, _, _, _ = _mode(
            x, y, th, mu[i, j, k, 0], mu[i, j, k, 1], p11[i, j, k], p12[i, j, k], p22[i, j, k],
            z[j], var[j], space[j], kb[j], rob[3],
        )  # fmt: skip
        ll = lw[i, j, k] + _robust(inn, s, rob[0], rob[1], rob[2], space[j], z[j])[0]
        if ll > top:
            acc = acc * math.exp(top - ll) + 1.0
            top = ll
        else:
            acc += math.exp(ll - top)
    return top + math.log(acc) if acc > 0.0 else -1e300


@njit(**KERNEL_OPTIONS)
def loglik(pose, mu, p11, p12, p22, lw, z, var, space, kb, rob):
    """Total robust log-likelihood of the K readings per pose: ``(N,)``."""
    out = np.zeros(mu.shape[0])
    for i in range(mu.shape[0]):
        for j in range(mu.shape[1]):
            out[i] += _reading_loglik(
                pose[i, 0], pose[i, 1], pose[i, 2], i, j, mu, p11, p12, p22, lw, z, var, space,
                kb, rob,
            )  # fmt: skip
    return out


@njit(**KERNEL_OPTIONS)
def mean_nis(pose, mu, p11, p12, p22, lw, z, var, space, kb, cmax):
    """Mean over (particle, reading) of the mode-weight-averaged NIS at ``pose`` (1 = fit)."""
    n, kk, b = mu.shape[0], mu.shape[1], mu.shape[2]
    acc = 0.0
    for i in range(n):
        for j in range(kk):
            tot = 0.0
            wsum = 0.0
            for k in range(b):
                if lw[i, j, k] == NEG_INF:
                    continue
                inn, s, _, _, _ = _mode(
                    pose[i, 0], pose[i, 1], pose[i, 2], mu[i, j, k, 0], mu[i, j, k, 1],
                    p11[i, j, k], p12[i, j, k], p22[i, j, k], z[j], var[j], space[j], kb[j], cmax,
                )  # fmt: skip
                w = math.exp(lw[i, j, k])
                tot += w * inn * inn / s
                wsum += w
            acc += tot / max(wsum, 1e-300)
    return acc / max(n * kk, 1)


@njit(**KERNEL_OPTIONS)
def log_posterior(pose, xbar, prec, mu, p11, p12, p22, lw, z, var, space, kb, rob):
    """PSO fitness: ``log p(z|x) + log p(x|xbar)`` up to a constant, per pose (N,)."""
    out = loglik(pose, mu, p11, p12, p22, lw, z, var, space, kb, rob)
    for i in range(pose.shape[0]):
        e0 = pose[i, 0] - xbar[i, 0]
        e1 = pose[i, 1] - xbar[i, 1]
        e2 = _wrap(pose[i, 2] - xbar[i, 2])
        out[i] -= 0.5 * _quad(prec[i], e0, e1, e2)
    return out


@njit(inline="always", **KERNEL_OPTIONS)
def _info(m0, m1, m2, i, mu, p11, p12, p22, lw, z, var, space, kb, rob):
    """Gauss-Newton terms of all readings at pose (m0, m1, m2): the pose information ``F``
    (upper triangle f00 f01 f02 f11 f12 f22) and gradient ``g`` (g0, g1, g2) of the
    log-likelihood, each mode weighted by its responsibility and its IRLS weight. The heading
    terms are zero unless the sensor's range depends on the target's bearing (``kb``)."""
    f00 = f01 = f02 = f11 = f12 = f22 = g0 = g1 = g2 = 0.0
    for j in range(mu.shape[1]):
        top = NEG_INF
        for k in range(mu.shape[2]):  # the responsibilities' normaliser
            if lw[i, j, k] == NEG_INF:
                continue
            inn, s, _, _, _ = _mode(
                m0, m1, m2, mu[i, j, k, 0], mu[i, j, k, 1], p11[i, j, k], p12[i, j, k],
                p22[i, j, k], z[j], var[j], space[j], kb[j], rob[3],
            )  # fmt: skip
            top = max(top, lw[i, j, k] + _robust(inn, s, rob[0], rob[1], rob[2], space[j], z[j])[0])
        tot = a00 = a01 = a02 = a11 = a12 = a22 = b0 = b1 = b2 = 0.0
        for k in range(mu.shape[2]):
            if lw[i, j, k] == NEG_INF:
                continue
            inn, s, h0, h1, ht = _mode(
                m0, m1, m2, mu[i, j, k, 0], mu[i, j, k, 1], p11[i, j, k], p12[i, j, k],
                p22[i, j, k], z[j], var[j], space[j], kb[j], rob[3],
            )  # fmt: skip
            ll, w, _ = _robust(inn, s, rob[0], rob[1], rob[2], space[j], z[j])
            gam = math.exp(lw[i, j, k] + ll - top)
            tot += gam
            c = gam * w / s
            # Pose Jacobian of h: J = (-h0, -h1, ht); the information is c J J^T, the gradient
            # c J y.
            j0, j1, j2 = -h0, -h1, ht
            a00 += c * j0 * j0
            a01 += c * j0 * j1
            a02 += c * j0 * j2
            a11 += c * j1 * j1
            a12 += c * j1 * j2
            a22 += c * j2 * j2
            b0 += c * j0 * inn
            b1 += c * j1 * inn
            b2 += c * j2 * inn
        if tot > 0.0:
            f00, f01, f02 = f00 + a00 / tot, f01 + a01 / tot, f02 + a02 / tot
            f11, f12, f22 = f11 + a11 / tot, f12 + a12 / tot, f22 + a22 / tot
            g0, g1, g2 = g0 + b0 / tot, g1 + b1 / tot, g2 + b2 / tot
    return f00, f01, f02, f11, f12, f22, g0, g1, g2


@njit(**KERNEL_OPTIONS)
def laplace_sample(xbar, sigma, prec, lin, mu, p11, p12, p22, lw, z, var, space, kb, rob, steps,
                   eps):  # fmt: skip
    """Laplace proposal per particle from ``lin`` (N,3): Gauss-Newton steps on
    ``log p(z|x) + log N(x; xbar, sigma)``, a draw from ``N(m, C)``, and the weight increment
    ``log p(z|x) + log p(x|xbar) - log q(x)``. Ranges inform the position, and the heading
    only through a bearing-dependent range scale (``kb``); otherwise the heading keeps its
    prior (through its correlation with the position).

    The position ``(x0, x1)`` is drawn from ``q``'s marginal; the heading is not drawn but
    kept as ``q``'s Gaussian given that position (Rao-Blackwellised): ``x2`` is its mean and
    ``hvar`` (N,) its variance (rad^2), and the weight is taken at that mean, which for a
    Gaussian posterior in the heading is the weight of the position marginal. Returns
    ``(x, dlogw, hvar)``."""
    n = mu.shape[0]
    x_out = np.empty((n, 3))
    dlogw = np.empty(n)
    hvar = np.empty(n)
    e = np.zeros(3)
    for i in range(n):
        pr = prec[i]
        m0, m1, m2 = lin[i, 0], lin[i, 1], lin[i, 2]
        c00 = c01 = c02 = c11 = c12 = c22 = 0.0
        for _ in range(steps):
            f00, f01, f02, f11, f12, f22, g0, g1, g2 = _info(
                m0, m1, m2, i, mu, p11, p12, p22, lw, z, var, space, kb, rob
            )
            c00, c01, c02, c11, c12, c22 = _inv3(
                pr[0, 0] + f00, pr[0, 1] + f01, pr[0, 2] + f02, pr[1, 1] + f11, pr[1, 2] + f12,
                pr[2, 2] + f22,
            )  # fmt: skip
            m0, m1, m2 = _newton_step(pr, xbar[i], m0, m1, m2, c00, c01, c02, c11, c12, c22,
                                      g0, g1, g2)  # fmt: skip
        e[0], e[1] = eps[i, 0], eps[i, 1]  # e[2] = 0: the heading's conditional mean
        x0, x1, x2, log_p, log_q = _laplace_draw(
            pr, xbar[i], sigma[i], e, m0, m1, m2, c00, c01, c02, c11, c12, c22
        )
        x_out[i, 0], x_out[i, 1], x_out[i, 2] = x0, x1, x2
        hvar[i] = _heading_given_position(c00, c01, c02, c11, c12, c22)
        ll = 0.0
        for j in range(mu.shape[1]):
            ll += _reading_loglik(x0, x1, x2, i, j, mu, p11, p12, p22, lw, z, var, space, kb, rob)
        dlogw[i] = ll + log_p - log_q
    return x_out, dlogw, hvar


@njit(inline="always", **KERNEL_OPTIONS)
def _heading_given_position(c00, c01, c02, c11, c12, c22):
    """Variance of the heading given the position under the pose covariance ``C`` (upper
    triangle): ``c22 - c2p Cpp^-1 cp2`` (rad^2)."""
    det = c00 * c11 - c01 * c01
    if det <= 0.0:
        return c22
    q = (c11 * c02 * c02 - 2.0 * c01 * c02 * c12 + c00 * c12 * c12) / det
    return max(c22 - q, 0.0)


@njit(inline="always", **KERNEL_OPTIONS)
def _gaussian_update(x, y, th, m, P, z, var, logsp, kb, rob):
    """One Gaussian target ``m`` (2,), ``P`` (2,2) updated in place by a range from pose
    (x, y, th); returns the reading's robust log-likelihood under it (before the update)."""
    inn, s, h0, h1, _ = _mode(x, y, th, m[0], m[1], P[0, 0], P[0, 1], P[1, 1], z, var, logsp, kb,
                              rob[3])  # fmt: skip
    ll, w, _ = _robust(inn, s, rob[0], rob[1], rob[2], logsp, z)
    if w <= 1e-9:
        return ll
    a0 = P[0, 0] * h0 + P[0, 1] * h1  # P h
    a1 = P[0, 1] * h0 + P[1, 1] * h1
    se = a0 * h0 + a1 * h1 + var / w  # S with the reweighted variance
    k0, k1 = a0 / se, a1 / se
    m[0] += k0 * inn
    m[1] += k1 * inn
    n01 = P[0, 1] - k0 * a1
    P[0, 0] -= k0 * a0
    P[1, 1] -= k1 * a1
    P[0, 1] = P[1, 0] = n01
    return ll


@njit(**KERNEL_OPTIONS)
def update_slots(x, lm_mu, lm_P, idx, z, var, space, kb, rob):
    """Mapped landmarks (one Gaussian per particle, slot ``idx[j]``) updated by reading ``j``
    at poses ``x`` (N,3), in place."""
    for i in range(x.shape[0]):
        for j in range(idx.shape[0]):
            _gaussian_update(x[i, 0], x[i, 1], x[i, 2], lm_mu[i, idx[j]], lm_P[i, idx[j]], z[j],
                             var[j], space[j], kb[j], rob)  # fmt: skip


@njit(**KERNEL_OPTIONS)
def update_ring(x, mu, P, lw, z, var, logsp, kb, rob, prune):
    """A ring landmark (``mu (N,B,2)``, ``P (N,B,2,2)``, ``lw (N,B)``) updated by one reading
    at poses ``x``, in place: each mode's Kalman update, its weight times its likelihood,
    the weights renormalised, and modes ``prune`` (log) below the particle's best dropped."""
    n, b = mu.shape[0], mu.shape[1]
    for i in range(n):
        top = NEG_INF
        for k in range(b):
            if lw[i, k] == NEG_INF:
                continue
            lw[i, k] += _gaussian_update(
                x[i, 0], x[i, 1], x[i, 2], mu[i, k], P[i, k], z, var, logsp, kb, rob
            )
            top = max(top, lw[i, k])
        tot = 0.0
        for k in range(b):
            if lw[i, k] != NEG_INF:
                tot += math.exp(lw[i, k] - top)
        norm = top + math.log(tot)
        for k in range(b):
            if lw[i, k] == NEG_INF:
                continue
            if lw[i, k] - top < -prune:
                lw[i, k] = NEG_INF
            else:
                lw[i, k] -= norm


@njit(**KERNEL_OPTIONS)
def condition_on_range(xbar, sigma, x, z, var, logsp, kb, rob, floor):
    """Robot b's pose Gaussians ``(xbar, sigma)`` (N,3), (N,3,3) conditioned, in place, on
    "a at ``x`` (N,3) measured range ``z`` to b": a Kalman update with ``H = [u^T, 0]``."""
    for i in range(xbar.shape[0]):
        S = sigma[i]
        inn, s, h0, h1, _ = _mode(
            x[i, 0], x[i, 1], x[i, 2], xbar[i, 0], xbar[i, 1], S[0, 0] + floor, S[0, 1],
            S[1, 1] + floor, z, var, logsp, kb, rob[3],
        )  # fmt: skip
        _, w, _ = _robust(inn, s, rob[0], rob[1], rob[2], logsp, z)
        if w <= 1e-9:
            continue
        se = s - var + var / w
        k = np.empty(3)
        for a in range(3):
            k[a] = (S[a, 0] * h0 + S[a, 1] * h1) / se
        xbar[i, 0] += k[0] * inn
        xbar[i, 1] += k[1] * inn
        xbar[i, 2] = _wrap(xbar[i, 2] + k[2] * inn)
        hs = np.empty(3)
        for c in range(3):
            hs[c] = h0 * S[0, c] + h1 * S[1, c]
        for a in range(3):
            for c in range(a, 3):
                v = S[a, c] - k[a] * hs[c]
                S[a, c] = v
                S[c, a] = v
