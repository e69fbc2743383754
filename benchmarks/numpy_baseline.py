"""The runout step loop as a user would write it in plain NumPy: the baseline that
`jaxflow bench` times jaxflow's compiled `lax.scan` against. Not part of the library.

It is a line-by-line port of `jaxflow._runout.step` / `refresh_rate` / `_erode` for one
configuration (Voellmy, Rankine with the rate-based k, curvature, energy form, entrained
mass at rest) with a prescribed erosion rate under every moving slice (jaxflow's
`ConstantRate`; the rolling kernel is compared separately, against scipy's solve_ivp).
Same equations, same order, same time-step rule (to `t_end`, landing on it): `python benchmarks/numpy_baseline.py`
checks that both give the same final state.
"""

from __future__ import annotations

import numpy as np

G = 9.81


def _interp_bed(x_edges, z, x):
    centres = (x_edges[1:] + x_edges[:-1]) / 2
    xs = np.concatenate([x_edges[:1], centres, x_edges[-1:]])
    zs = np.concatenate([[z[0] + (z[0] - z[1]) / 2], z, [z[-1] + (z[-1] - z[-2]) / 2]])
    return np.interp(x, xs, zs)


def _if(v):
    return np.concatenate([v[:1], (v[1:] + v[:-1]) / 2, v[-1:]])


def _cos_mean(cos_t, sin_t):
    """cos of `_if` of the slopes, from the bisector (jaxflow's _mean_direction)."""
    c, s = cos_t[1:] + cos_t[:-1], sin_t[1:] + sin_t[:-1]
    return np.concatenate([cos_t[:1], c / np.sqrt(c**2 + s**2), cos_t[-1:]])


def _if_mw(u, m):
    s = m[1:] + m[:-1]
    s = np.where(s > 0, s, 1.0)
    return np.concatenate([u[:1], (m[1:] * u[1:] + m[:-1] * u[:-1]) / s, u[-1:]])


def _tridiagonal_solve(lower, diag, upper, rhs):
    """Thomas algorithm (the matrix is diagonally dominant: no pivoting needed)."""
    n = diag.shape[0]
    c, d = np.zeros(n), np.zeros(n)
    c[0], d[0] = upper[0] / diag[0], rhs[0] / diag[0]
    for i in range(1, n):
        w = diag[i] - lower[i] * c[i - 1]
        c[i] = upper[i] / w if i < n - 1 else 0.0
        d[i] = (rhs[i] - lower[i] * d[i - 1]) / w
    for i in range(n - 2, -1, -1):
        d[i] -= c[i] * d[i + 1]
    return d


def run(x_edges, z0, z_rigid, width, x, volume, *, phi_b, xi, phi, rho, bulking, rate_mps,
        t_end, dt_max=0.25, cfl=0.2, u_e=0.1, tau_e=1.0, c_ref=0.05):
    """Advance the slices to `t_end`; returns (x, u, volume, z_bed, t, steps)."""
    x, volume, z = x.astype(float).copy(), volume.astype(float).copy(), z0.astype(float).copy()
    u = np.zeros_like(volume)
    dx_cells = np.diff(x_edges)
    s = np.sin(phi)
    k_a, k_p = (1 - s) / (1 + s), (1 + s) / (1 - s)
    k0 = 1 - s
    t, steps = 0.0, 0
    while t < t_end:
        zi = _interp_bed(x_edges, z, x)
        dxs = np.maximum(np.diff(x), 1e-9)
        dz = zi[:-1] - zi[1:]
        theta = np.arctan2(dz, dxs)
        length = np.sqrt(dxs**2 + dz**2)
        h = volume / (width * length)
        h_ok = h > 1e-9
        m = rho * volume
        cos_t, sin_t = dxs / length, dz / length  # jaxflow's _slices
        wave = np.sqrt(k_p * G * cos_t * np.maximum(h, 0.0))
        dt = min(dt_max, cfl * np.min(length / (np.abs(u) + wave + 1e-9)))
        lands = t_end - t <= dt
        dt = max(t_end - t, 0.0) if lands else dt
        u_if = _if_mw(u, m)
        theta_if = _if(theta)
        cos_if = _cos_mean(cos_t, sin_t)
        gap = (length[1:] + length[:-1]) / 2
        sgn = np.tanh(-(u[1:] - u[:-1]) / gap / c_ref)
        k_in = k0 + np.where(sgn > 0, sgn * (k_p - k0), sgn * (k0 - k_a))
        h_in = (h[1:] + h[:-1]) / 2
        p_unit = 0.5 * rho * G * cos_if[1:-1] * h_in**2 * width
        coupling = p_unit * (1 - sgn**2) / c_ref * np.where(sgn > 0, k_p - k0, k0 - k_a) / gap
        p_if = np.concatenate([[0.0], k_in * p_unit, [0.0]])
        p_l, p_r = p_if[:-1], p_if[1:]
        m_safe = np.where(m > 0, m, 1.0)
        acc = G * sin_t + (p_l - p_r) / m_safe
        k_bar = _if(k_in)
        eps = (u_if[1:] - u_if[:-1]) / length
        work = (p_l * (u_if[:-1] - u) - p_r * (u_if[1:] - u) + 0.5 * m * G * cos_t * h * eps
                + 0.5 * rho * G * cos_t * h**2 * length * width * (k_bar - 1) * eps)
        a_x = work / m_safe
        c2 = u_e**2 + tau_e * np.abs(a_x)
        q = u**2 + c2
        acc = acc + a_x * u / q
        damping = np.maximum(-a_x * (c2 - u**2) / q**2, 0.0)
        # linearly implicit in the interslice coupling and the damping (jaxflow's
        # _implicit_increment)
        dtc = np.concatenate([[0.0], dt * coupling, [0.0]])
        diag = m_safe * (1 + dt * damping) + dtc[:-1] + dtc[1:]
        u_star = u + _tridiagonal_solve(-dtc[:-1], diag, -dtc[1:], dt * m_safe * acc)
        normal = np.maximum(G * cos_t - (theta_if[1:] - theta_if[:-1]) / length * u**2, 0.0)
        coulomb = normal * np.tan(phi_b)
        held = np.abs(u_star) <= dt * coulomb
        speed = np.maximum(np.abs(u_star) - dt * coulomb, 0.0)
        speed = speed / (1 + dt * G / (xi * np.where(h_ok, h, 1e-9)) * speed)
        u_new = np.sign(u_star) * speed
        # erosion at the rate of the state at the start of the step
        rate = np.where((u != 0) & h_ok, rate_mps, 0.0)
        r = np.where(held | ~h_ok, 0.0, rate)
        x_new = x + dt * _if_mw(u_new, m) * cos_if
        b = np.maximum(x_new[1:] - x_new[:-1], 1e-12)
        disp = np.abs((x_new[1:] + x_new[:-1]) - (x[1:] + x[:-1])) / 2
        depth = r / cos_t * dt * np.maximum(b, disp) / b
        f_if = np.concatenate([[0.0], np.cumsum(depth * b)])
        demand = np.diff(np.interp(x_edges, x_new, f_if)) / dx_cells
        taken = np.minimum(demand, np.maximum(z - z_rigid, 0.0))
        share = np.where(demand > 0, taken / np.where(demand > 0, demand, 1.0), 0.0)
        g_edges = np.concatenate([[0.0], np.cumsum(share * width * dx_cells)])
        removed = depth * np.diff(np.interp(x_new, x_edges, g_edges))
        z = z - taken
        gained = bulking * removed
        u_new = u_new * m / np.where(m + rho * gained > 0, m + rho * gained, 1.0)
        volume = volume + gained
        x = x + dt * _if_mw(u_new, rho * volume) * cos_if
        u = u_new
        t = t_end if lands else t + dt
        steps += 1
    return x, u, volume, z, t, steps


if __name__ == "__main__":
    import sys
    from pathlib import Path

    import jax

    jax.config.update("jax_enable_x64", True)
    sys.path.insert(0, str(Path(__file__).parent))
    from bench import numpy_case, run_jaxflow_case

    case = numpy_case(t_end=60.0)
    ours = run_jaxflow_case(case)
    base = run(**case)[:4]
    for name, a, b in zip(("x", "u", "volume", "z_bed"), ours, base):
        print(f"{name}: max |jaxflow - numpy| = {np.max(np.abs(np.asarray(a) - b)):.3e}")
