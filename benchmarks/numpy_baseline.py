"""The closed loop written in plain NumPy, batched over trajectories: the baseline a user
would otherwise write, and an independent reference for the tests on short runs.

It shares no code with ``quadjax`` beyond the parameter values: the plant, observer,
fuzzy basis (naive ratio, in float64), AFBC with the command filter, and the battery are
written again from SPEC.md. Gusts are optional: pass the gust velocities (n_steps, B, 3).

Run ``python benchmarks/numpy_baseline.py`` for its throughput on this machine.
"""

from __future__ import annotations

import math
import time

import numpy as np

from quadjax.params import BatteryParams, Gains, InitialConditions, PhysParams

CENTRES = np.array([[-0.26, 0.0, 0.26]] * 3 + [[-10.0, 0.0, 10.0]] * 3)  # (6, 3)
WIDTHS = np.array([0.1] * 3 + [4.0] * 3)  # (6,)


def circle(t):
    ph = math.pi * t / 30
    ref = np.array([1 - math.sin(ph + math.pi / 2), -2 * math.sin(ph + math.pi),
                    5 - 3 * math.sin(ph + math.pi / 2), 0.43 * math.sin(ph + math.pi)])  # fmt: skip
    w = math.pi / 30
    rate = np.array([-w * math.cos(ph + math.pi / 2), -2 * w * math.cos(ph + math.pi),
                     -3 * w * math.cos(ph + math.pi / 2), 0.43 * w * math.cos(ph + math.pi)])  # fmt: skip
    return ref, rate


def accel(x1, x2, u, gyro, ix, iy, iz, m, p):
    phi, th, psi = x1[:, 0], x1[:, 1], x1[:, 2]
    dphi, dth, dpsi = x2[:, 0], x2[:, 1], x2[:, 2]
    a = np.empty_like(x1)
    a[:, 0] = dth * dpsi * (iy - iz) / ix + dth * p.ir / ix * gyro + p.l / ix * u[:, 0]
    a[:, 1] = dphi * dpsi * (iz - ix) / iy - dphi * p.ir / iy * gyro + p.l / iy * u[:, 1]
    a[:, 2] = dphi * dth * (ix - iy) / iz + p.d / (p.b * iz) * u[:, 2]
    thrust = u[:, 3] / m
    a[:, 3] = -p.g + np.cos(phi) * np.cos(th) * thrust
    a[:, 4] = thrust * (np.cos(phi) * np.sin(th) * np.cos(psi) + np.sin(phi) * np.sin(psi))
    a[:, 5] = thrust * (np.cos(phi) * np.sin(th) * np.sin(psi) - np.sin(phi) * np.cos(psi))
    return a


def basis(v1, v2, c, s):
    """Naive normalised product rules (B, n, 9): fine in float64 near the centres."""
    mu1 = np.exp(-0.5 * ((v1[..., None] - c) / s[:, None]) ** 2)
    mu2 = np.exp(-0.5 * ((v2[..., None] - c) / s[:, None]) ** 2)
    rules = (mu1[..., :, None] * mu2[..., None, :]).reshape(*v1.shape, 9)
    return rules / rules.sum(axis=-1, keepdims=True)


def _battery_constants(bp):
    """MATLAB's extraction (Tremblay & Dessaint 2009) from the pack's datasheet points,
    written again from the issue's formulas: (q, R, v_cut, A, B, E0, K) of the pack."""
    ns, npar = bp.series, bp.parallel
    q, vn, qn = bp.q * npar, bp.v_nom * ns, bp.q_nom * npar
    v_full, v_exp, q_exp = bp.v_full * ns, bp.v_exp * ns, bp.q_exp * npar
    R, i_typ, v_cut = bp.r * ns / npar, bp.i_typ * npar, bp.v_cutoff * ns
    A, B = v_full - v_exp, 3 / q_exp
    e0 = v_full + R * i_typ - A
    K = (e0 - vn - R * i_typ + A * math.exp(-B * qn)) * (q - qn) / (q * (qn + i_typ))
    return q, R, v_cut, A, B, e0, K


def _control(ref, rate, h1, h2, theta, eps, r, rdot, g, p, dt, wn, one):
    """One step of the AFBC on the estimates: the six virtual controls ``us`` (B, 6) and the
    next fuzzy weights, robust gains and attitude-reference filter state."""
    batch = h1.shape[0]
    # position loops (z, x, y)
    pd = np.array([ref[2], ref[0], ref[1]])
    pdd = np.array([rate[2], rate[0], rate[1]])
    us = np.empty((batch, 6))
    dth = np.empty_like(theta)
    deps = np.empty_like(eps)
    z1 = pd - h1[:, 3:]
    z2 = pdd + g.c1[3:] * z1 - h2[:, 3:]
    phib = basis(z1, pdd - h2[:, 3:], CENTRES[3:], WIDTHS[3:])
    rob = np.tanh(z2 / g.iota[3:])
    us[:, 3:] = (theta[:, 3:] * phib).sum(-1) + eps[:, 3:] * rob + g.c2[3:] * z2
    dth[:, 3:] = g.gamma[3:, None] * z2[..., None] * phib - g.sigma1[3:, None] * theta[:, 3:]
    deps[:, 3:] = g.eta[3:] * z2 * rob - g.sigma2[3:] * eps[:, 3:]
    u5, u6, psi = us[:, 4], us[:, 5], h1[:, 2]
    th_d = np.arctan((u5 * np.cos(psi) + u6 * np.sin(psi)) / p.g)
    ph_d = np.arctan(np.cos(th_d) * (u5 * np.sin(psi) - u6 * np.cos(psi)) / p.g)
    rd = np.stack([ph_d, th_d], axis=1)
    ad = np.concatenate([r, ref[3] * one[:, None]], axis=1)
    add = np.concatenate([rdot, rate[3] * one[:, None]], axis=1)
    z1 = ad - h1[:, :3]
    z2 = add + g.c1[:3] * z1 - h2[:, :3]
    phib = basis(h1[:, :3], h2[:, :3], CENTRES[:3], WIDTHS[:3])
    rob = np.tanh(z2 / g.iota[:3])
    us[:, :3] = (theta[:, :3] * phib).sum(-1) + eps[:, :3] * rob + g.c2[:3] * z2
    dth[:, :3] = g.gamma[:3, None] * z2[..., None] * phib - g.sigma1[:3, None] * theta[:, :3]
    deps[:, :3] = g.eta[:3] * z2 * rob - g.sigma2[:3] * eps[:, :3]
    r, rdot = r + dt * rdot, rdot + dt * (wn**2 * (rd - r) - 2 * wn * rdot)
    theta, eps = theta + dt * dth, eps + dt * deps
    return us, theta, eps, r, rdot


def rollout_numpy(
    n_steps,
    dt=1e-3,
    factors=None,
    batch=1,
    gust=None,
    t_window=10.0,
    wn=20.0,
    observer_xy="virtual",
):
    """Run ``batch`` flights of scenario 1 (or 2 with ``gust``); returns a dict of metrics
    and the final true pose ``x1`` (B, 6). ``factors`` (B, 4) scale (Ix, Iy, Iz, m).
    ``observer_xy``: "virtual" (the paper's Eq 37: x2hat_x' = u5 + k2 e) or "thrust" (the
    plant's thrust expression at the estimated attitude)."""
    p, g, ic, bp = PhysParams(), Gains(), InitialConditions(), BatteryParams()
    f = np.ones((batch, 4)) if factors is None else np.asarray(factors, float)
    ix, iy, iz, m = p.ix * f[:, 0], p.iy * f[:, 1], p.iz * f[:, 2], p.m * f[:, 3]
    one = np.ones(batch)
    x1, x2 = np.tile(ic.x1, (batch, 1)), np.tile(ic.x2, (batch, 1))
    h1, h2 = np.tile(ic.x1hat, (batch, 1)), np.tile(ic.x2hat, (batch, 1))
    theta, eps = np.zeros((batch, 6, 9)), np.zeros((batch, 6))
    r, rdot = np.zeros((batch, 2)), np.zeros((batch, 2))
    q, R, v_cut, A, B, e0, K = _battery_constants(bp)
    it, ifilt, volt = np.zeros(batch), np.zeros(batch), np.full(batch, e0 + A)  # rest voltage
    sq, n_win, energy = np.zeros((batch, 4)), 0, np.zeros(batch)
    for k in range(n_steps):
        t = k * dt
        ref, rate = circle(t)
        us, theta, eps, r, rdot = _control(ref, rate, h1, h2, theta, eps, r, rdot, g, p, dt,
                                           wn, one)  # fmt: skip
        u5, u6 = us[:, 4], us[:, 5]
        # rotors
        u1, u2, u3, u4 = us[:, 0], us[:, 1], us[:, 2], us[:, 3]
        F = np.stack([(u4 + u3 - 2 * u1) / 4, (u4 - u3 - 2 * u2) / 4,
                      (u4 + u3 + 2 * u1) / 4, (u4 - u3 + 2 * u2) / 4], axis=1)  # fmt: skip
        F = np.clip(F, 0.0, p.f_max)
        u = np.stack(
            [F[:, 2] - F[:, 0], F[:, 3] - F[:, 1], F[:, 0] - F[:, 1] + F[:, 2] - F[:, 3], F.sum(1)],
            axis=1,
        )
        w = np.sqrt(F / p.b)
        gyro = w[:, 0] - w[:, 1] + w[:, 2] - w[:, 3]
        power = p.d * (w**3).sum(1)
        # errors and energy at t_k
        err = np.stack(
            [x1[:, 4] - ref[0], x1[:, 5] - ref[1], x1[:, 3] - ref[2], x1[:, 2] - ref[3]], axis=1
        )
        if t >= t_window - 0.5 * dt:
            sq += err**2
            n_win += 1
        energy += power * dt
        # plant, observer, battery
        wacc = np.zeros((batch, 6))
        if gust is not None:
            wacc[:, 3], wacc[:, 4], wacc[:, 5] = gust[k][:, 2], gust[k][:, 0], gust[k][:, 1]
        acc = accel(x1, x2, u, gyro, ix, iy, iz, m, p) + wacc
        e = x1 - h1
        acc_hat = accel(h1, h2, u, gyro, p.ix * one, p.iy * one, p.iz * one, p.m * one, p)
        if observer_xy == "virtual":  # SPEC 3: f5 = f6 = 0, g5 = g6 = 1
            acc_hat[:, 4], acc_hat[:, 5] = u5, u6
        x1, x2 = x1 + dt * x2, x2 + dt * acc
        h1, h2 = h1 + dt * (h2 + g.k1 * e), h2 + dt * (acc_hat + g.k2 * e)
        cur = power / (bp.kappa * np.maximum(volt, v_cut))
        it = it + cur * dt / 3600
        ifilt = ifilt + dt / bp.tau * (cur - ifilt)
        itc = np.clip(it, 0, 0.999 * q)
        kq = K * q / (q - itc)
        volt = e0 - kq * ifilt - kq * itc + A * np.exp(-B * itc) - R * cur
    return {"rms": np.sqrt(sq / max(n_win, 1)), "energy": energy, "x1": x1,
            "soc": 100 * (1 - it / q)}  # fmt: skip


def main():
    import platform

    for batch in (64, 1024):
        n = 500
        rollout_numpy(5, batch=batch)
        t0 = time.perf_counter()
        rollout_numpy(n, batch=batch)
        dt = time.perf_counter() - t0
        print(f"numpy baseline, batch {batch}: {batch * n / dt / 1e6:.3f} M trajectory-steps/s "
              f"({platform.processor() or platform.machine()}, numpy {np.__version__}, float64)")  # fmt: skip


if __name__ == "__main__":
    main()
