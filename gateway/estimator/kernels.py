"""Compiled per-particle kernels of the particle filter's observation step (numba).

Why compiled: an observation event at N = 100 particles is a few thousand floating-point
operations per particle, but written as whole-array numpy expressions it is ~500 separate
array operations of ~2-5 us overhead each (1.5-2 ms an event); these kernels do one pass over
the particles per stage instead (~20-60 us). Each kernel is the same maths as the docstring
states, one particle at a time; arrays stay structure-of-arrays and are owned by the caller.

Conventions (world frame, metres, radians): poses ``(N,3)`` = x, y, yaw; targets ``mu (N,K,2)``
with covariance entries ``p11, p12, p22 (N,K)``; measurements ``z (K,2)`` = range, bearing (body
frame) with variances ``r11, r22 (K,)``. The observation model is eq. 8,
``h = (|m - p|, atan2(m_y - y, m_x - x) - theta)``, and every likelihood is the marginal
``N(z; h(x, m), S)``, ``S = H_m P_m H_m^T + R`` (eq. 9's fitness in log form), robust: the NIS is
capped at ``gate``. Random draws are passed in (the caller's ``numpy.random.Generator``), so
results do not depend on numba's own generator.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

LOG_2PI = math.log(2.0 * math.pi)
INFO_GATE = 30.0  # terms with a larger NIS are left out of the proposal's Gauss-Newton steps
KERNEL_OPTIONS = {"cache": True, "nogil": True, "error_model": "numpy"}


@njit(inline="always", **KERNEL_OPTIONS)
def _wrap(a: float) -> float:
    return (a + math.pi) % (2.0 * math.pi) - math.pi


@njit(inline="always", **KERNEL_OPTIONS)
def _innovation(x, y, th, mx, my, p11, p12, p22, zr, zb, r11, r22):
    """Innovation (nu_r, nu_b), target Jacobian rows, S^-1 and log det S for one pair."""
    dx = mx - x
    dy = my - y
    q = max(dx * dx + dy * dy, 1e-12)
    r = math.sqrt(q)
    h11, h12 = dx / r, dy / r
    h21, h22 = -dy / q, dx / q
    a11 = h11 * p11 + h12 * p12
    a12 = h11 * p12 + h12 * p22
    a21 = h21 * p11 + h22 * p12
    a22 = h21 * p12 + h22 * p22
    s11 = a11 * h11 + a12 * h12 + r11
    s12 = a11 * h21 + a12 * h22
    s22 = a21 * h21 + a22 * h22 + r22
    det = max(s11 * s22 - s12 * s12, 1e-300)
    i11, i12, i22 = s22 / det, -s12 / det, s11 / det
    nu_r = zr - r
    nu_b = _wrap(zb - (math.atan2(dy, dx) - th))
    nis = nu_r * nu_r * i11 + 2.0 * nu_r * nu_b * i12 + nu_b * nu_b * i22
    return nu_r, nu_b, dx, dy, r, q, i11, i12, i22, math.log(det), nis


@njit(inline="always", **KERNEL_OPTIONS)
def _particle_loglik(x, y, th, i, mu, p11, p12, p22, z, r11, r22, gate):
    """Robust log-likelihood of all K observations for particle ``i`` at pose (x, y, th)."""
    acc = 0.0
    for j in range(mu.shape[1]):
        inn = _innovation(
            x, y, th, mu[i, j, 0], mu[i, j, 1], p11[i, j], p12[i, j], p22[i, j],
            z[j, 0], z[j, 1], r11[j], r22[j],
        )  # fmt: skip
        acc += -0.5 * (min(inn[10], gate) + inn[9] + 2.0 * LOG_2PI)
    return acc


@njit(**KERNEL_OPTIONS)
def loglik(pose, mu, p11, p12, p22, z, r11, r22, gate):
    """Total robust log-likelihood of the K observations per pose: ``(N,)``."""
    out = np.empty(mu.shape[0])
    for i in range(mu.shape[0]):
        out[i] = _particle_loglik(
            pose[i, 0], pose[i, 1], pose[i, 2], i, mu, p11, p12, p22, z, r11, r22, gate
        )
    return out


@njit(**KERNEL_OPTIONS)
def mean_nis(pose, mu, p11, p12, p22, z, r11, r22):
    """Mean NIS over all (particle, observation) pairs at ``pose``: the swarm's trigger."""
    n, k = mu.shape[0], mu.shape[1]
    acc = 0.0
    for i in range(n):
        for j in range(k):
            acc += _innovation(
                pose[i, 0], pose[i, 1], pose[i, 2], mu[i, j, 0], mu[i, j, 1],
                p11[i, j], p12[i, j], p22[i, j], z[j, 0], z[j, 1], r11[j], r22[j],
            )[10]  # fmt: skip
    return acc / max(n * k, 1)


@njit(inline="always", **KERNEL_OPTIONS)
def _inv3(a, b, c, d, e, f):
    """Inverse of symmetric [[a,b,c],[b,d,e],[c,e,f]] as its six entries (adjugate)."""
    c00 = d * f - e * e
    c01 = c * e - b * f
    c02 = b * e - c * d
    inv = 1.0 / (a * c00 + b * c01 + c * c02)
    return (
        c00 * inv, c01 * inv, c02 * inv,
        (a * f - c * c) * inv, (b * c - a * e) * inv, (a * d - b * b) * inv,
    )  # fmt: skip


@njit(inline="always", **KERNEL_OPTIONS)
def _chol3(a, b, c, d, e, f):
    """Lower Cholesky factor of symmetric [[a,b,c],[b,d,e],[c,e,f]]: (l00,l10,l11,l20,l21,l22)."""
    l00 = math.sqrt(max(a, 1e-300))
    l10 = b / l00
    l20 = c / l00
    l11 = math.sqrt(max(d - l10 * l10, 1e-300))
    l21 = (e - l20 * l10) / l11
    l22 = math.sqrt(max(f - l20 * l20 - l21 * l21, 1e-300))
    return l00, l10, l11, l20, l21, l22


@njit(**KERNEL_OPTIONS)
def prior_sample(xbar, sigma, eps):
    """Draws ``xbar + chol(sigma) eps`` (N,3) and the prior precisions (N,3,3)."""
    n = xbar.shape[0]
    x = np.empty((n, 3))
    prec = np.empty((n, 3, 3))
    for i in range(n):
        s = sigma[i]
        l00, l10, l11, l20, l21, l22 = _chol3(s[0, 0], s[0, 1], s[0, 2], s[1, 1], s[1, 2], s[2, 2])
        e0, e1, e2 = eps[i, 0], eps[i, 1], eps[i, 2]
        x[i, 0] = xbar[i, 0] + l00 * e0
        x[i, 1] = xbar[i, 1] + l10 * e0 + l11 * e1
        x[i, 2] = _wrap(xbar[i, 2] + l20 * e0 + l21 * e1 + l22 * e2)
        q = _inv3(s[0, 0], s[0, 1], s[0, 2], s[1, 1], s[1, 2], s[2, 2])
        prec[i, 0, 0], prec[i, 0, 1], prec[i, 0, 2] = q[0], q[1], q[2]
        prec[i, 1, 0], prec[i, 1, 1], prec[i, 1, 2] = q[1], q[3], q[4]
        prec[i, 2, 0], prec[i, 2, 1], prec[i, 2, 2] = q[2], q[4], q[5]
    return x, prec


@njit(inline="always", **KERNEL_OPTIONS)
def _quad(p, e0, e1, e2):
    return (
        p[0, 0] * e0 * e0 + p[1, 1] * e1 * e1 + p[2, 2] * e2 * e2
        + 2.0 * (p[0, 1] * e0 * e1 + p[0, 2] * e0 * e2 + p[1, 2] * e1 * e2)
    )  # fmt: skip


@njit(inline="always", **KERNEL_OPTIONS)
def _newton_step(pr, xb, m0, m1, m2, c00, c01, c02, c11, c12, c22, g0, g1, g2):
    """One Gauss-Newton step of the Laplace proposal from ``m``: ``m + C (g - prec (m - xb))``,
    ``C`` the posterior covariance's six entries, ``g`` the likelihood's gradient (3,) and
    ``prec`` the prior precision (3,3) about the predicted pose ``xb`` (3,)."""
    e0, e1, e2 = m0 - xb[0], m1 - xb[1], _wrap(m2 - xb[2])
    h0 = g0 - (pr[0, 0] * e0 + pr[0, 1] * e1 + pr[0, 2] * e2)
    h1 = g1 - (pr[1, 0] * e0 + pr[1, 1] * e1 + pr[1, 2] * e2)
    h2 = g2 - (pr[2, 0] * e0 + pr[2, 1] * e1 + pr[2, 2] * e2)
    return (
        m0 + (c00 * h0 + c01 * h1 + c02 * h2),
        m1 + (c01 * h0 + c11 * h1 + c12 * h2),
        _wrap(m2 + c02 * h0 + c12 * h1 + c22 * h2),
    )


@njit(inline="always", **KERNEL_OPTIONS)
def _laplace_draw(pr, xb, s, eps, m0, m1, m2, c00, c01, c02, c11, c12, c22):
    """A draw ``x = m + chol(C) eps`` from the Laplace proposal N(m, C), with the two terms
    of its importance weight, ``log p(x|xb)`` (the prior N(xb, s), precision ``pr``) and
    ``log q(x)``, up to the same constant: returns ``(x0, x1, x2, log_p, log_q)``."""
    l00, l10, l11, l20, l21, l22 = _chol3(c00, c01, c02, c11, c12, c22)
    e0, e1, e2 = eps[0], eps[1], eps[2]
    x0 = m0 + l00 * e0
    x1 = m1 + l10 * e0 + l11 * e1
    x2 = _wrap(m2 + l20 * e0 + l21 * e1 + l22 * e2)
    log_q = -0.5 * (e0 * e0 + e1 * e1 + e2 * e2) - math.log(l00 * l11 * l22)
    p00, _, p11, _, _, p22 = _chol3(s[0, 0], s[0, 1], s[0, 2], s[1, 1], s[1, 2], s[2, 2])
    d0, d1, d2 = x0 - xb[0], x1 - xb[1], _wrap(x2 - xb[2])
    log_p = -0.5 * _quad(pr, d0, d1, d2) - math.log(p00 * p11 * p22)
    return x0, x1, x2, log_p, log_q


@njit(**KERNEL_OPTIONS)
def log_posterior(pose, xbar, prec, mu, p11, p12, p22, z, r11, r22, gate):
    """PSO fitness: ``log p(z|x) + log p(x|xbar)`` up to a constant, per pose (N,)."""
    out = loglik(pose, mu, p11, p12, p22, z, r11, r22, gate)
    for i in range(pose.shape[0]):
        e0 = pose[i, 0] - xbar[i, 0]
        e1 = pose[i, 1] - xbar[i, 1]
        e2 = _wrap(pose[i, 2] - xbar[i, 2])
        out[i] -= 0.5 * _quad(prec[i], e0, e1, e2)
    return out


@njit(**KERNEL_OPTIONS)
def laplace_sample(xbar, sigma, prec, lin, mu, p11, p12, p22, z, r11, r22, gate, steps, eps):
    """Laplace proposal per particle, a draw from it, and the importance-weight increment.

    From ``lin`` (N,3), ``steps`` Gauss-Newton steps on ``log p(z|x) + log N(x; xbar, sigma)``
    give the mean ``m`` and covariance ``C = (sigma^-1 + sum H^T S^-1 H)^-1``; ``x = m + chol(C)
    eps``; returns ``x (N,3)`` and ``log p(z|x) + log p(x|xbar) - log q(x)`` (N,).
    """
    n, k = mu.shape[0], mu.shape[1]
    x_out = np.empty((n, 3))
    dlogw = np.empty(n)
    for i in range(n):
        pr = prec[i]
        m0, m1, m2 = lin[i, 0], lin[i, 1], lin[i, 2]
        c00 = c01 = c02 = c11 = c12 = c22 = 0.0
        for _ in range(steps):
            f00 = f01 = f02 = f11 = f12 = f22 = 0.0
            g0 = g1 = g2 = 0.0
            for j in range(k):
                nu_r, nu_b, dx, dy, r, q, i11, i12, i22, _ld, nis = _innovation(
                    m0, m1, m2, mu[i, j, 0], mu[i, j, 1], p11[i, j], p12[i, j], p22[i, j],
                    z[j, 0], z[j, 1], r11[j], r22[j],
                )  # fmt: skip
                if nis > INFO_GATE:
                    continue  # an outlier: do not let the proposal chase it
                # Pose Jacobian rows: range [-dx/r, -dy/r, 0], bearing [dy/q, -dx/q, -1].
                a0, a1 = -dx / r, -dy / r
                b0, b1, b2 = dy / q, -dx / q, -1.0
                # S^-1 H columns
                u0, u1 = i11 * a0 + i12 * b0, i11 * a1 + i12 * b1
                u2 = i12 * b2
                v0, v1 = i12 * a0 + i22 * b0, i12 * a1 + i22 * b1
                v2 = i22 * b2
                f00 += a0 * u0 + b0 * v0
                f01 += a0 * u1 + b0 * v1
                f02 += a0 * u2 + b0 * v2
                f11 += a1 * u1 + b1 * v1
                f12 += a1 * u2 + b1 * v2
                f22 += b2 * v2
                g0 += u0 * nu_r + v0 * nu_b
                g1 += u1 * nu_r + v1 * nu_b
                g2 += u2 * nu_r + v2 * nu_b
            c00, c01, c02, c11, c12, c22 = _inv3(
                pr[0, 0] + f00, pr[0, 1] + f01, pr[0, 2] + f02,
                pr[1, 1] + f11, pr[1, 2] + f12, pr[2, 2] + f22,
            )  # fmt: skip
            m0, m1, m2 = _newton_step(pr, xbar[i], m0, m1, m2, c00, c01, c02, c11, c12, c22,
                                      g0, g1, g2)  # fmt: skip
        x0, x1, x2, log_p, log_q = _laplace_draw(
            pr, xbar[i], sigma[i], eps[i], m0, m1, m2, c00, c01, c02, c11, c12, c22
        )
        x_out[i, 0], x_out[i, 1], x_out[i, 2] = x0, x1, x2
        ll = _particle_loglik(x0, x1, x2, i, mu, p11, p12, p22, z, r11, r22, gate)
        dlogw[i] = ll + log_p - log_q
    return x_out, dlogw


@njit(**KERNEL_OPTIONS)
def update_landmarks(x, lm_mu, lm_P, idx, z, r11, r22, gate):
    """FastSLAM landmark EKF updates at poses ``x`` (N,3), in place: slot ``idx[j]`` takes
    observation ``j``; innovations with NIS above ``gate`` leave the landmark unchanged."""
    n = x.shape[0]
    for i in range(n):
        for j in range(idx.shape[0]):
            s = idx[j]
            P = lm_P[i, s]
            p11, p12, p22 = P[0, 0], P[0, 1], P[1, 1]
            nu_r, nu_b, dx, dy, r, q, i11, i12, i22, _ld, nis = _innovation(
                x[i, 0], x[i, 1], x[i, 2], lm_mu[i, s, 0], lm_mu[i, s, 1], p11, p12, p22,
                z[j, 0], z[j, 1], r11[j], r22[j],
            )  # fmt: skip
            if nis > gate:
                continue
            h11, h12, h21, h22 = dx / r, dy / r, -dy / q, dx / q
            # P H^T
            a11 = p11 * h11 + p12 * h12
            a12 = p11 * h21 + p12 * h22
            a21 = p12 * h11 + p22 * h12
            a22 = p12 * h21 + p22 * h22
            # K = P H^T S^-1
            k11 = a11 * i11 + a12 * i12
            k12 = a11 * i12 + a12 * i22
            k21 = a21 * i11 + a22 * i12
            k22 = a21 * i12 + a22 * i22
            lm_mu[i, s, 0] += k11 * nu_r + k12 * nu_b
            lm_mu[i, s, 1] += k21 * nu_r + k22 * nu_b
            # P - K H P = P - K (P H^T)^T, symmetrised
            n11 = p11 - (k11 * a11 + k12 * a12)
            n12 = p12 - 0.5 * ((k11 * a21 + k12 * a22) + (k21 * a11 + k22 * a12))
            n22 = p22 - (k21 * a21 + k22 * a22)
            P[0, 0], P[0, 1], P[1, 0], P[1, 1] = n11, n12, n12, n22


@njit(**KERNEL_OPTIONS)
def path_moments(segs, alpha_v, q_v, alpha_w, q_w):
    """One run of odometry segments ``(K,3)`` = dt s, v m/s, w rad/s integrated in the frame of
    the start pose (midpoint heading, eq. 7), with its linearised noise.

    Returns ``(px, py, dtheta, bxx, bxy, byy, bxt, byt, btt, duration)``: the end position and
    heading change in the start frame, and the process-noise covariance of the end pose in that
    frame (continuous-time noise: distance variance ``(alpha_v v^2 + q_v) dt``, heading variance
    ``(alpha_w w^2 + q_w) dt``; a heading error at step k moves the end by the lever arm from
    step k's end to the final position, rotated by +90 degrees).
    """
    k = segs.shape[0]
    pxb = np.empty(k)
    pyb = np.empty(k)
    cb = np.empty(k)
    sb = np.empty(k)
    phi = 0.0
    px = py = 0.0
    for j in range(k):
        dth = segs[j, 2] * segs[j, 0]
        mid = phi + 0.5 * dth
        phi += dth
        c, s = math.cos(mid), math.sin(mid)
        ds = segs[j, 1] * segs[j, 0]
        px += ds * c
        py += ds * s
        pxb[j], pyb[j], cb[j], sb[j] = px, py, c, s
    bxx = bxy = byy = bxt = byt = btt = 0.0
    duration = 0.0
    for j in range(k):
        dt, v, w = segs[j, 0], segs[j, 1], segs[j, 2]
        var_s = (alpha_v * v * v + q_v) * dt
        var_t = (alpha_w * w * w + q_w) * dt
        lx, ly = -(py - pyb[j]), px - pxb[j]
        bxx += var_s * cb[j] * cb[j] + var_t * lx * lx
        byy += var_s * sb[j] * sb[j] + var_t * ly * ly
        bxy += var_s * cb[j] * sb[j] + var_t * lx * ly
        bxt += var_t * lx
        byt += var_t * ly
        btt += var_t
        duration += dt
    return px, py, phi, bxx, bxy, byy, bxt, byt, btt, duration


@njit(inline="always", **KERNEL_OPTIONS)
def _in_frame(theta, m, q_xy):
    """Path moments ``m`` rotated into the frame of a start heading ``theta`` (rad): world-frame
    displacement ``(dx, dy)`` and noise ``Q`` entries ``q00, q01, q11, q02, q12`` (``Q_xy = R B
    R^T``, ``Q_xt = R b``; the isotropic ``q_xy`` diffusion is rotation invariant)."""
    px, py, _, bxx, bxy, byy, bxt, byt, _, duration = m
    qxy = q_xy * duration
    c0, s0 = math.cos(theta), math.sin(theta)
    cc, ss, cs = c0 * c0, s0 * s0, c0 * s0
    return (
        c0 * px - s0 * py,
        s0 * px + c0 * py,
        cc * bxx - 2.0 * cs * bxy + ss * byy + qxy,
        cs * (bxx - byy) + (cc - ss) * bxy,
        ss * bxx + 2.0 * cs * bxy + cc * byy + qxy,
        c0 * bxt - s0 * byt,
        s0 * bxt + c0 * byt,
    )


@njit(**KERNEL_OPTIONS)
def motion_in_frames(pose, m, q_xy):
    """End poses (N,3), Jacobians G (N,3,3) and process noise Q (N,3,3) of a path with moments
    ``m`` started from each of ``pose`` (N,3) (EKF-SLAM needs G and Q themselves)."""
    n = pose.shape[0]
    end = np.empty((n, 3))
    G = np.zeros((n, 3, 3))
    Q = np.empty((n, 3, 3))
    for i in range(n):
        dx, dy, q00, q01, q11, q02, q12 = _in_frame(pose[i, 2], m, q_xy)
        end[i, 0], end[i, 1] = pose[i, 0] + dx, pose[i, 1] + dy
        end[i, 2] = _wrap(pose[i, 2] + m[2])
        G[i, 0, 0] = G[i, 1, 1] = G[i, 2, 2] = 1.0
        G[i, 0, 2], G[i, 1, 2] = -dy, dx
        Q[i, 0, 0], Q[i, 0, 1], Q[i, 0, 2] = q00, q01, q02
        Q[i, 1, 0], Q[i, 1, 1], Q[i, 1, 2] = q01, q11, q12
        Q[i, 2, 0], Q[i, 2, 1], Q[i, 2, 2] = q02, q12, m[8]
    return end, G, Q


@njit(**KERNEL_OPTIONS)
def propagate(xbar, sigma, m, q_xy):
    """Move every particle's pose Gaussian along a path with moments ``m`` (from
    :func:`path_moments`): ``xbar <- f(xbar)``, ``sigma <- G sigma G^T + Q`` in place, where the
    start-frame moments are rotated into each particle's heading (exact: the commands are the
    same for every particle)."""
    btt, phi = m[8], m[2]
    for i in range(xbar.shape[0]):
        dx, dy, q00, q01, q11, q02, q12 = _in_frame(xbar[i, 2], m, q_xy)
        # G = I + e_x (-dy) e_theta^T + e_y dx e_theta^T
        S = sigma[i]
        a00, a01, a02 = S[0, 0], S[0, 1], S[0, 2]
        a11, a12, a22 = S[1, 1], S[1, 2], S[2, 2]
        g0, g1 = -dy, dx
        r0 = a02 + g0 * a22  # (G S)[0,2]
        r1 = a12 + g1 * a22
        n00 = a00 + 2.0 * g0 * a02 + g0 * g0 * a22 + q00
        n01 = a01 + g0 * a12 + g1 * a02 + g0 * g1 * a22 + q01
        n11 = a11 + 2.0 * g1 * a12 + g1 * g1 * a22 + q11
        S[0, 0], S[0, 1], S[1, 0], S[1, 1] = n00, n01, n01, n11
        S[0, 2] = S[2, 0] = r0 + q02
        S[1, 2] = S[2, 1] = r1 + q12
        S[2, 2] = a22 + btt
        xbar[i, 0] += dx
        xbar[i, 1] += dy
        xbar[i, 2] = _wrap(xbar[i, 2] + phi)


@njit(**KERNEL_OPTIONS)
def condition_on_sighting(xbar, sigma, x, r, b, r11, r22, floor, gate):
    """Robot b's pose Gaussians ``(xbar, sigma)`` conditioned, in place, on "a at ``x`` (N,3)
    saw b at range ``r`` m, bearing ``b`` rad" (variances ``r11``, ``r22``): a linear update with
    the position fix ``x + r (cos, sin)(theta + b)``, whose covariance is ``G R G^T``,
    ``G = d(fix)/d(r, b)``. Particles whose fix has NIS above ``gate`` are left unchanged."""
    for i in range(xbar.shape[0]):
        phi = x[i, 2] + b
        c, s = math.cos(phi), math.sin(phi)
        S = sigma[i]
        s11 = c * c * r11 + (r * s) ** 2 * r22 + S[0, 0] + floor
        s12 = c * s * r11 - r * r * s * c * r22 + S[0, 1]
        s22 = s * s * r11 + (r * c) ** 2 * r22 + S[1, 1] + floor
        det = s11 * s22 - s12 * s12
        i11, i12, i22 = s22 / det, -s12 / det, s11 / det
        n0 = x[i, 0] + r * c - xbar[i, 0]
        n1 = x[i, 1] + r * s - xbar[i, 1]
        if n0 * n0 * i11 + 2.0 * n0 * n1 * i12 + n1 * n1 * i22 > gate:
            continue
        # K = S[:, :2] S_fix^-1 (3x2); sigma <- sigma - K S[:2, :]
        k = np.empty((3, 2))
        for a in range(3):
            k[a, 0] = S[a, 0] * i11 + S[a, 1] * i12
            k[a, 1] = S[a, 0] * i12 + S[a, 1] * i22
        xbar[i, 0] += k[0, 0] * n0 + k[0, 1] * n1
        xbar[i, 1] += k[1, 0] * n0 + k[1, 1] * n1
        xbar[i, 2] = _wrap(xbar[i, 2] + k[2, 0] * n0 + k[2, 1] * n1)
        new = np.empty((3, 3))
        for a in range(3):
            for c2 in range(3):
                new[a, c2] = S[a, c2] - (k[a, 0] * S[0, c2] + k[a, 1] * S[1, c2])
        for a in range(3):
            for c2 in range(3):
                S[a, c2] = 0.5 * (new[a, c2] + new[c2, a])


@njit(**KERNEL_OPTIONS)
def swarm_move(x, vel, pbest, gbest, r1, r2, w, c1, c2, v_max):
    """One move of the particle swarm (eq. 4-5), in place, per member i and dimension d:
    ``vel <- w vel + c1 r1 (pbest - x) + c2 r2 (gbest - x)`` (heading differences wrapped),
    clamped to ``[-v_max, v_max]`` as ``numpy.clip`` does, then ``x <- x + vel`` with the heading
    wrapped. ``x, vel, pbest, r1, r2, v_max (N,3)`` (poses m, m, rad and their steps; ``r1, r2``
    uniform draws in [0, 1)), ``gbest (3,)`` the swarm's best pose."""
    for i in range(x.shape[0]):
        for d in range(3):
            dp = pbest[i, d] - x[i, d]
            dg = gbest[d] - x[i, d]
            if d == 2:
                dp = _wrap(dp)
                dg = _wrap(dg)
            v = w * vel[i, d] + c1 * r1[i, d] * dp + c2 * r2[i, d] * dg
            hi = v_max[i, d]
            if not math.isnan(v):  # numpy.clip: max(v, -hi), then min(., hi); NaN stays
                v = v if v > -hi else -hi
                v = v if v < hi else hi
            vel[i, d] = v
            x[i, d] = x[i, d] + v
        x[i, 2] = _wrap(x[i, 2])


@njit(**KERNEL_OPTIONS)
def swarm_best(x, f, pbest, pfit):
    """Members whose fitness ``f (N,)`` at ``x (N,3)`` beats their best ``pfit (N,)`` take ``x``
    as their best ``pbest (N,3)`` (in place); returns the index of the best member as
    ``numpy.argmax(pfit)`` does (the first of equals; a NaN counts as the largest)."""
    n = x.shape[0]
    for i in range(n):
        if f[i] > pfit[i]:
            pfit[i] = f[i]
            for d in range(3):
                pbest[i, d] = x[i, d]
    g = 0
    best = pfit[0]
    if math.isnan(best):
        return 0
    for i in range(1, n):
        v = pfit[i]
        if math.isnan(v):
            return i
        if v > best:
            best = v
            g = i
    return g


@njit(**KERNEL_OPTIONS)
def pose_mixture(w, xbar, sigma, mean, cov):
    """One robot's served estimate from its particles (eq. 18-19), into ``mean (3,)`` and
    ``cov (3,3)``: the weighted mean position and circular mean heading, and the weighted
    spread about it (heading differences wrapped) plus the weighted particles' own Gaussians.
    ``w (N,)`` normalised weights, ``xbar (N,3)`` particle poses (m, m, rad), ``sigma
    (N,3,3)`` their covariances."""
    mx, my, s, c = 0.0, 0.0, 0.0, 0.0
    for i in range(xbar.shape[0]):
        mx += w[i] * xbar[i, 0]
        my += w[i] * xbar[i, 1]
        s += w[i] * math.sin(xbar[i, 2])
        c += w[i] * math.cos(xbar[i, 2])
    mean[0], mean[1], mean[2] = mx, my, math.atan2(s, c)
    spread = np.zeros((3, 3))
    own = np.zeros((3, 3))
    e = np.empty(3)
    for i in range(xbar.shape[0]):
        e[0] = xbar[i, 0] - mx
        e[1] = xbar[i, 1] - my
        e[2] = _wrap(xbar[i, 2] - mean[2])
        for a in range(3):
            for b in range(3):
                spread[a, b] += w[i] * e[a] * e[b]
                own[a, b] += w[i] * sigma[i, a, b]
    for a in range(3):
        for b in range(3):
            cov[a, b] = spread[a, b] + own[a, b]


@njit(**KERNEL_OPTIONS)
def gather_targets(lm_mu, lm_P, idx):
    """Landmark slots ``idx (K,)`` of every particle's map as targets: means ``mu (N,K,2)``
    and covariance entries ``p11, p12, p22 (N,K)`` (world frame, m, m^2), contiguous copies
    of ``lm_mu[:, idx]`` and ``lm_P[:, idx]``'s entries."""
    n, k = lm_mu.shape[0], idx.shape[0]
    mu = np.empty((n, k, 2))
    p11 = np.empty((n, k))
    p12 = np.empty((n, k))
    p22 = np.empty((n, k))
    for i in range(n):
        for j in range(k):
            s = idx[j]
            mu[i, j, 0], mu[i, j, 1] = lm_mu[i, s, 0], lm_mu[i, s, 1]
            p11[i, j], p12[i, j], p22[i, j] = lm_P[i, s, 0, 0], lm_P[i, s, 0, 1], lm_P[i, s, 1, 1]
    return mu, p11, p12, p22


@njit(**KERNEL_OPTIONS)
def consider_sighted(sd_sum, weight, info, idx, var, r, r11, r22, placed, independent):
    """``map_consider.MapConsider.sighted``'s arithmetic for a frame's K sightings: slots
    ``idx (K,)``, the variance each inherits from the observer ``var (K,)`` (m^2 per axis),
    ranges ``r`` (m), variances ``r11`` (m^2), ``r22`` (rad^2); the terms ``sd_sum, weight,
    info`` updated in place (every sighting's addition computed from the terms before the
    frame; a slot twice in the frame takes them one after the other). Returns the mean
    variance (m^2) of the slots ``placed`` (bool (K,)) after the frame, NaN if none."""
    k = idx.shape[0]
    add_sd = np.empty(k)
    add_w = np.empty(k)
    add_info = np.empty(k)
    for j in range(k):
        v = 0.0 if var[j] < 0.0 else var[j]  # numpy.maximum(var, 0) (NaN stays)
        # Per-axis information of a sighting's position fix: range along, r*bearing across.
        inf = 2.0 / (r11[j] + r[j] * r[j] * r22[j])
        inf_all = inf
        if independent:  # the part beyond the landmark's persistent sigma is independent
            s = idx[j]
            held = sd_sum[s] / weight[s] if weight[s] > 0 else math.inf
            excess = v - held * held
            excess = excess if excess > 0.0 else 0.0
            v = v - excess
            inf_all = 1.0 / (1.0 / inf + excess)
        add_sd[j], add_w[j], add_info[j] = inf * math.sqrt(v), inf, inf_all
    for j in range(k):
        s = idx[j]
        sd_sum[s] += add_sd[j]
        weight[s] += add_w[j]
        info[s] += add_info[j]
    # numpy's mean: the sum in order (as numpy's for fewer than 8), over the count
    acc, m = 0.0, 0
    for j in range(k):
        if placed[j]:
            s = idx[j]
            q = sd_sum[s] / weight[s]
            acc += q * q + 1.0 / info[s]
            m += 1
    return acc / m if m else math.nan


@njit(**KERNEL_OPTIONS)
def placement_var(pose_cov, heading, r, b):
    """``map_consider.placement_var``: per-axis variance (m^2, (K,)) that sightings at ranges
    ``r`` (m) and bearings ``b`` (rad) inherit from an observer at ``heading`` (rad) with pose
    covariance ``pose_cov`` (3,3): ``trace(J P J^T) / 2``, ``J = [I, r (-sin phi, cos phi)]``,
    ``phi = heading + b``."""
    out = np.empty(r.shape[0])
    for j in range(r.shape[0]):
        phi = heading + b[j]
        jx, jy = -r[j] * math.sin(phi), r[j] * math.cos(phi)
        xx = pose_cov[0, 0] + 2.0 * jx * pose_cov[0, 2] + jx * jx * pose_cov[2, 2]
        yy = pose_cov[1, 1] + 2.0 * jy * pose_cov[1, 2] + jy * jy * pose_cov[2, 2]
        out[j] = 0.5 * (xx + yy)
    return out


@njit(**KERNEL_OPTIONS)
def follow_lineage(steps, start, stop, xbar, sigma):
    """A robot's pose arrays ``xbar (N,3)``, ``sigma (N,3,3)`` of an older generation copied
    to the current one: ``steps[k] (N,)`` are the indices of resampling ``k``'s particles into
    the previous generation's, rows ``start`` to ``stop - 1`` the resamplings since; particle
    ``i`` takes its ancestor through them, newest first (the values of one index copy per
    resampling)."""
    n = xbar.shape[0]
    x = np.empty((n, 3))
    s = np.empty((n, 3, 3))
    for i in range(n):
        j = i
        for k in range(stop - 1, start - 1, -1):
            j = steps[k, j]
        for a in range(3):
            x[i, a] = xbar[j, a]
            for b in range(3):
                s[i, a, b] = sigma[j, a, b]
    return x, s
