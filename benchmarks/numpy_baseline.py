"""The runout step loop as a user would write it in plain NumPy: the baseline that
`jaxflow bench` times jaxflow's compiled `lax.scan` against. Not part of the library.

It is a line-by-line port of `jaxflow._runout.step` / `refresh_rate` / `_erode` for one
configuration (Voellmy, Rankine with the rate-based k, curvature, energy form, entrained
mass at rest) with a prescribed erosion rate under every moving slice (jaxflow's
`ConstantRate`; the rolling kernel is compared separately, against scipy's solve_ivp).
Same equations, same order, same time-step rule: `python benchmarks/numpy_baseline.py`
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


def _if_mw(u, m):
    s = m[1:] + m[:-1]
    s = np.where(s > 0, s, 1.0)
    return np.concatenate([u[:1], (m[1:] * u[1:] + m[:-1] * u[:-1]) / s, u[-1:]])


def run(x_edges, z0, z_rigid, width, x, volume, *, phi_b, xi, phi, rho, bulking, rate_mps,
        n_steps, dt_max=0.005, cfl=0.4, entrain_every=10, u_e=0.1, tau_e=1.0, c_ref=0.05):
    """Advance the slices `n_steps` steps; returns (x, u, volume, z_bed, t)."""
    x, volume, z = x.astype(float).copy(), volume.astype(float).copy(), z0.astype(float).copy()
    u = np.zeros_like(volume)
    rate = np.zeros_like(volume)
    dx_cells = np.diff(x_edges)
    s = np.sin(phi)
    k_a, k_p = (1 - s) / (1 + s), (1 + s) / (1 - s)
    k0 = 1 - s
    t = 0.0
    for n in range(n_steps):
        zi = _interp_bed(x_edges, z, x)
        dxs = np.maximum(np.diff(x), 1e-9)
        dz = zi[:-1] - zi[1:]
        theta = np.arctan2(dz, dxs)
        length = np.sqrt(dxs**2 + dz**2)
        h = volume / (width * length)
        h_ok = h > 1e-9
        m = rho * volume
        cos_t, sin_t = np.cos(theta), np.sin(theta)
        wave = np.sqrt(k_p * G * cos_t * np.maximum(h, 0.0))
        dt = min(dt_max, cfl * np.min(length / (np.abs(u) + wave + 1e-9)))
        u_if = _if_mw(u, m)
        theta_if = _if(theta)
        comp = -(u[1:] - u[:-1]) * 2 / (length[1:] + length[:-1])
        sgn = np.tanh(comp / c_ref)
        k_in = k0 + np.where(sgn > 0, sgn * (k_p - k0), sgn * (k0 - k_a))
        h_in = (h[1:] + h[:-1]) / 2
        p_if = np.concatenate([[0.0], 0.5 * k_in * rho * G * np.cos(theta_if[1:-1]) * h_in**2
                               * width, [0.0]])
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
        u_star = u + dt * acc / (1 + dt * np.maximum(-a_x * (c2 - u**2) / q**2, 0.0))
        normal = np.maximum(G * cos_t - (theta_if[1:] - theta_if[:-1]) / length * u**2, 0.0)
        coulomb = normal * np.tan(phi_b)
        held = np.abs(u_star) <= dt * coulomb
        speed = np.maximum(np.abs(u_star) - dt * coulomb, 0.0)
        speed = speed / (1 + dt * G / (xi * np.where(h_ok, h, 1e-9)) * speed)
        u_new = np.sign(u_star) * speed
        # erosion with the rate held since the last refresh
        r = np.where(held | ~h_ok | (dt <= 0), 0.0, rate)
        x_new = x + dt * _if_mw(u_new, m) * np.cos(theta_if)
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
        x = x + dt * _if_mw(u_new, rho * volume) * np.cos(theta_if)
        u = u_new
        t += dt
        if n % entrain_every == 0:  # refresh_rate after the block's first step
            zi = _interp_bed(x_edges, z, x)
            dxs = np.maximum(np.diff(x), 1e-9)
            length = np.sqrt(dxs**2 + (zi[:-1] - zi[1:]) ** 2)
            h = volume / (width * length)
            rate = np.where((u != 0) & (h > 1e-9), rate_mps, 0.0)
    return x, u, volume, z, t


if __name__ == "__main__":
    import sys
    from pathlib import Path as FsPath

    import jax

    jax.config.update("jax_enable_x64", True)
    sys.path.insert(0, str(FsPath(__file__).parent))
    from bench import numpy_case, run_jaxflow_case

    case = numpy_case(n_steps=2000)
    ours = run_jaxflow_case(case)
    base = run(**case)
    for name, a, b in zip(("x", "u", "volume", "z_bed"), ours, base):
        print(f"{name}: max |jaxflow - numpy| = {np.max(np.abs(np.asarray(a) - b)):.3e}")
