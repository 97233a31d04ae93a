"""Compiled per-particle kernels for range-only readings (numba), vectorised over particles.

A range target is a Gaussian mixture in each particle: ``B`` modes with means ``mu (N,K,B,2)``,
covariance entries ``p11, p12, p22 (N,K,B)`` and normalised log-weights ``lw (N,K,B)`` (``-inf``
for an unused mode). A mapped landmark or an observed robot is the one-mode case; a landmark
seen so far by range alone is a ring of modes (``gateway.estimator.range_map``). Reading ``j``
is ``z[j]`` with variance ``var[j]`` in metres, or in log metres when ``space[j]`` is 1 (an
RSSI range: the path-loss model is Gaussian in ``ln d``). Per mode the prediction is
``h = |m - p|`` (or ``ln |m - p|``) with target Jacobian ``u^T`` (``u`` the unit line of sight,
divided by ``|m - p|`` in log space), ``S = u^T P u + var``.

The robust likelihood ``rob = [kind, a, b]`` of a scalar innovation ``y`` with variance ``S``:
``kind`` 0 Gaussian with the NIS capped at ``a``; 1 Student-t with ``a`` degrees of freedom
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
def _mode(x, y, mx, my, p11, p12, p22, z, var, logsp):
    """Innovation, its variance and the target Jacobian row (h0, h1) of one mode."""
    dx = mx - x
    dy = my - y
    r = math.sqrt(max(dx * dx + dy * dy, 1e-12))
    h0, h1 = dx / r, dy / r
    if logsp == 1:
        h0, h1 = h0 / r, h1 / r
        inn = z - math.log(r)
    else:
        inn = z - r
    s = h0 * h0 * p11 + 2.0 * h0 * h1 * p12 + h1 * h1 * p22 + var
    return inn, s, h0, h1


@njit(inline="always", **KERNEL_OPTIONS)
def _reading_loglik(x, y, i, j, mu, p11, p12, p22, lw, z, var, space, rob):
    """Log-likelihood of reading ``j`` for particle ``i`` at position (x, y): the mixture."""
    top = NEG_INF
    acc = 0.0
    for k in range(mu.shape[2]):
        if lw[i, j, k] == NEG_INF:
            continue
        inn, s, _, _ = _mode(
            x, y, mu[i, j, k, 0], mu[i, j, k, 1], p11[i, j, k], p12[i, j, k], p22[i, j, k],
            z[j], var[j], space[j],
        )  # fmt: skip
        ll = lw[i, j, k] + _robust(inn, s, rob[0], rob[1], rob[2], space[j], z[j])[0]
        if ll > top:
            acc = acc * math.exp(top - ll) + 1.0
            top = ll
        else:
            acc += math.exp(ll - top)
    return top + math.log(acc) if acc > 0.0 else -1e300


@njit(**KERNEL_OPTIONS)
def loglik(pose, mu, p11, p12, p22, lw, z, var, space, rob):
    """Total robust log-likelihood of the K readings per pose: ``(N,)``."""
    out = np.zeros(mu.shape[0])
    for i in range(mu.shape[0]):
        for j in range(mu.shape[1]):
            out[i] += _reading_loglik(
                pose[i, 0], pose[i, 1], i, j, mu, p11, p12, p22, lw, z, var, space, rob
            )
    return out


@njit(**KERNEL_OPTIONS)
def mean_nis(pose, mu, p11, p12, p22, lw, z, var, space):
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
                inn, s, _, _ = _mode(
                    pose[i, 0], pose[i, 1], mu[i, j, k, 0], mu[i, j, k, 1], p11[i, j, k],
                    p12[i, j, k], p22[i, j, k], z[j], var[j], space[j],
                )  # fmt: skip
                w = math.exp(lw[i, j, k])
                tot += w * inn * inn / s
                wsum += w
            acc += tot / max(wsum, 1e-300)
    return acc / max(n * kk, 1)


@njit(**KERNEL_OPTIONS)
def log_posterior(pose, xbar, prec, mu, p11, p12, p22, lw, z, var, space, rob):
    """PSO fitness: ``log p(z|x) + log p(x|xbar)`` up to a constant, per pose (N,)."""
    out = loglik(pose, mu, p11, p12, p22, lw, z, var, space, rob)
    for i in range(pose.shape[0]):
        e0 = pose[i, 0] - xbar[i, 0]
        e1 = pose[i, 1] - xbar[i, 1]
        e2 = _wrap(pose[i, 2] - xbar[i, 2])
        out[i] -= 0.5 * _quad(prec[i], e0, e1, e2)
    return out


@njit(inline="always", **KERNEL_OPTIONS)
def _info(m0, m1, i, mu, p11, p12, p22, lw, z, var, space, rob):
    """Gauss-Newton terms of all readings at position (m0, m1): the position information
    ``F`` (f00, f01, f11) and gradient ``g`` (g0, g1) of the log-likelihood, each mode
    weighted by its responsibility and its IRLS weight."""
    f00 = f01 = f11 = g0 = g1 = 0.0
    for j in range(mu.shape[1]):
        top = NEG_INF
        for k in range(mu.shape[2]):  # the responsibilities' normaliser
            if lw[i, j, k] == NEG_INF:
                continue
            inn, s, _, _ = _mode(
                m0, m1, mu[i, j, k, 0], mu[i, j, k, 1], p11[i, j, k], p12[i, j, k],
                p22[i, j, k], z[j], var[j], space[j],
            )  # fmt: skip
            top = max(top, lw[i, j, k] + _robust(inn, s, rob[0], rob[1], rob[2], space[j], z[j])[0])
        tot = a00 = a01 = a11 = b0 = b1 = 0.0
        for k in range(mu.shape[2]):
            if lw[i, j, k] == NEG_INF:
                continue
            inn, s, h0, h1 = _mode(
                m0, m1, mu[i, j, k, 0], mu[i, j, k, 1], p11[i, j, k], p12[i, j, k],
                p22[i, j, k], z[j], var[j], space[j],
            )  # fmt: skip
            ll, w, _ = _robust(inn, s, rob[0], rob[1], rob[2], space[j], z[j])
            gam = math.exp(lw[i, j, k] + ll - top)
            tot += gam
            c = gam * w / s
            # Pose Jacobian of h: -(h0, h1); the information is c h h^T, the gradient c h y.
            a00 += c * h0 * h0
            a01 += c * h0 * h1
            a11 += c * h1 * h1
            b0 -= c * h0 * inn
            b1 -= c * h1 * inn
        if tot > 0.0:
            f00 += a00 / tot
            f01 += a01 / tot
            f11 += a11 / tot
            g0 += b0 / tot
            g1 += b1 / tot
    return f00, f01, f11, g0, g1


@njit(**KERNEL_OPTIONS)
def laplace_sample(xbar, sigma, prec, lin, mu, p11, p12, p22, lw, z, var, space, rob, steps, eps):
    """Laplace proposal per particle from ``lin`` (N,3): Gauss-Newton steps on
    ``log p(z|x) + log N(x; xbar, sigma)``, a draw ``x`` from ``N(m, C)``, and the weight
    increment ``log p(z|x) + log p(x|xbar) - log q(x)``. Ranges inform the position only;
    the heading keeps its prior (through its correlation with the position)."""
    n = mu.shape[0]
    x_out = np.empty((n, 3))
    dlogw = np.empty(n)
    for i in range(n):
        pr = prec[i]
        m0, m1, m2 = lin[i, 0], lin[i, 1], lin[i, 2]
        c00 = c01 = c02 = c11 = c12 = c22 = 0.0
        for _ in range(steps):
            f00, f01, f11, g0, g1 = _info(m0, m1, i, mu, p11, p12, p22, lw, z, var, space, rob)
            c00, c01, c02, c11, c12, c22 = _inv3(
                pr[0, 0] + f00, pr[0, 1] + f01, pr[0, 2], pr[1, 1] + f11, pr[1, 2], pr[2, 2]
            )
            m0, m1, m2 = _newton_step(pr, xbar[i], m0, m1, m2, c00, c01, c02, c11, c12, c22,
                                      g0, g1, 0.0)  # fmt: skip
        x0, x1, x2, log_p, log_q = _laplace_draw(
            pr, xbar[i], sigma[i], eps[i], m0, m1, m2, c00, c01, c02, c11, c12, c22
        )
        x_out[i, 0], x_out[i, 1], x_out[i, 2] = x0, x1, x2
        ll = 0.0
        for j in range(mu.shape[1]):
            ll += _reading_loglik(x0, x1, i, j, mu, p11, p12, p22, lw, z, var, space, rob)
        dlogw[i] = ll + log_p - log_q
    return x_out, dlogw


@njit(inline="always", **KERNEL_OPTIONS)
def _gaussian_update(x, y, m, P, z, var, logsp, rob):
    """One Gaussian target ``m`` (2,), ``P`` (2,2) updated in place by a range from (x, y);
    returns the reading's robust log-likelihood under it (before the update)."""
    inn, s, h0, h1 = _mode(x, y, m[0], m[1], P[0, 0], P[0, 1], P[1, 1], z, var, logsp)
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
def update_slots(x, lm_mu, lm_P, idx, z, var, space, rob):
    """Mapped landmarks (one Gaussian per particle, slot ``idx[j]``) updated by reading ``j``
    at poses ``x`` (N,3), in place."""
    for i in range(x.shape[0]):
        for j in range(idx.shape[0]):
            _gaussian_update(x[i, 0], x[i, 1], lm_mu[i, idx[j]], lm_P[i, idx[j]], z[j], var[j],
                             space[j], rob)  # fmt: skip


@njit(**KERNEL_OPTIONS)
def update_ring(x, mu, P, lw, z, var, logsp, rob, prune):
    """A ring landmark (``mu (N,B,2)``, ``P (N,B,2,2)``, ``lw (N,B)``) updated by one reading
    at poses ``x``, in place: each mode's Kalman update, its weight times its likelihood,
    the weights renormalised, and modes ``prune`` (log) below the particle's best dropped."""
    n, b = mu.shape[0], mu.shape[1]
    for i in range(n):
        top = NEG_INF
        for k in range(b):
            if lw[i, k] == NEG_INF:
                continue
            lw[i, k] += _gaussian_update(x[i, 0], x[i, 1], mu[i, k], P[i, k], z, var, logsp, rob)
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
def condition_on_range(xbar, sigma, x, z, var, logsp, rob, floor):
    """Robot b's pose Gaussians ``(xbar, sigma)`` (N,3), (N,3,3) conditioned, in place, on
    "a at ``x`` (N,3) measured range ``z`` to b": a Kalman update with ``H = [u^T, 0]``."""
    for i in range(xbar.shape[0]):
        S = sigma[i]
        inn, s, h0, h1 = _mode(
            x[i, 0], x[i, 1], xbar[i, 0], xbar[i, 1], S[0, 0] + floor, S[0, 1], S[1, 1] + floor,
            z, var, logsp,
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
