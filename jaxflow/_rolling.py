"""The time t(alpha0) for a grain to pivot over its neighbour: two public paths.

Both solve the rolling equation [A-9],
    alpha'' = (T R sin(alpha) - m g R cos(alpha + theta)) / (I + m R^2),
from alpha(0) = alpha0, alpha'(0) = 0 to alpha = pi/2 - theta, and, where the contact
friction is finite, the slip law derived in docs/slip.md,
    m R alpha'' = T sin(alpha) - m g cos(alpha + theta) - mu N,  N from [A-16],
on [alpha_s, pi/2 - theta] (at most one stick-to-slip switch, at the angle alpha_s).

Each phase has an acceleration of the form c_s sin(alpha) + c_c cos(alpha), so each has a
first integral (docs/model.md §1): 1/2 alpha'^2 = 1/2 v0^2 + int P.

* ``method="quadrature"`` integrates dt = d alpha / alpha' by Gauss-Legendre after a
  substitution fitted to each phase (:func:`phase_time_quadrature`) that removes the
  1/sqrt singularity of a start from rest and the logarithmic near-threshold layer.
* ``method="ode"`` integrates the equations of motion with diffrax; the arrival time is
  a diffrax ``Event`` located by a Newton root find, so it is differentiable.

A grain whose drag does not exceed T_R(alpha0) does not move: t = inf (rate zero), with
finite gradients (the "double where").
"""

from __future__ import annotations

import functools
from typing import TYPE_CHECKING, Literal

import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike

from ._compiled import compiled
from ._grain import GRAVITY, Grain, slip_onset_angle

if TYPE_CHECKING:
    import diffrax

Method = Literal["quadrature", "ode"]


@functools.cache
def gauss_legendre(n: int) -> tuple[np.ndarray, np.ndarray]:
    """Gauss-Legendre nodes and weights on [0, 1] (NumPy constants, folded at trace)."""
    x, w = np.polynomial.legendre.leggauss(n)
    return (x + 1) / 2, w / 2


def _safe_sqrt(x):
    """sqrt with a finite (zero) gradient at 0."""
    pos = x > 0
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, x, 1.0)), 0.0)


def _sinh(e):
    """sinh(x) from e = expm1(x), accurate at small x and free of overflow below sinh's."""
    return e / 2 * ((e + 2) / (e + 1))


def _cosh(e):
    """cosh(x) from e = expm1(x)."""
    return 1 + e / 2 * (e / (e + 1))


def _sinusoid(c_s, c_c, a):
    return c_s * jnp.sin(a) + c_c * jnp.cos(a)


def rolling_coefficients(grain: Grain, drag_n, slope_rad):
    """(c_s, c_c) of the rolling acceleration [A-9]: A sin a - B cos(a + theta)."""
    j = grain.pivot_inertia
    a_ = drag_n * grain.radius_m / j
    b_ = grain.mass * GRAVITY * grain.radius_m / j
    return a_ + b_ * jnp.sin(slope_rad), -b_ * jnp.cos(slope_rad)


def slip_coefficients(grain: Grain, drag_n, slope_rad):
    """(c_s, c_c) of the slip acceleration (docs/slip.md): (D - mu N) / (m R)."""
    mu = grain.contact_friction
    mg = grain.mass * GRAVITY
    mr = grain.mass * grain.radius_m
    st, ct = jnp.sin(slope_rad), jnp.cos(slope_rad)
    return (drag_n + mg * st - mu * mg * ct) / mr, (-mg * ct - mu * (mg * st + drag_n)) / mr


def phase_time_quadrature(a_start, v0_sq, a_end, c_s, c_c, n_nodes: int):
    """Time to go from a_start (speed^2 v0_sq) to a_end under alpha'' = c_s sin + c_c cos.

    Requires the acceleration to be positive on [a_start, a_end] (true on every phase the
    kernel hands it). Returns 0 for an empty interval.

    With alpha = a_start + Delta sigma the time is int_0^1 Delta dsigma / sqrt(Q(sigma)),
    Q = v0^2 + 4 sin(Delta sigma / 2) P(a_start + Delta sigma / 2) the exact speed^2
    (first integral). Q is close to the quadratic c + b sigma + a sigma^2 (c = v0^2,
    b = 2 Delta P(a_start), a = Delta^2 P'(a_start)); the substitution that makes
    dsigma / sqrt(quadratic) = dv / sqrt(a) (sigma + b/2a = l cosh v or l sinh v) removes the
    1/sqrt singularity at a start from rest and the logarithmic layer near the rolling
    threshold, leaving a smooth integrand for Gauss-Legendre in v.
    """
    delta = a_end - a_start
    empty = delta <= 0
    d = jnp.where(empty, 1.0, delta)
    p0 = _sinusoid(c_s, c_c, a_start)
    dp0 = c_s * jnp.cos(a_start) - c_c * jnp.sin(a_start)
    c = v0_sq
    b = jnp.maximum(2 * d * p0, 0.0)
    a = jnp.maximum(d**2 * dp0, 1e-9 * (b + c) + 1e-300)
    sigma0 = b / (2 * a)
    disc = c / a - sigma0**2  # >= 0: no real root (sinh map); < 0: roots < 0 (cosh map)
    hyperbolic = disc < 0
    ell = _safe_sqrt(jnp.abs(disc))
    ell = jnp.where(ell > 0, ell, 1e-300)
    # cosh(lo) = sigma0 / l  <=>  sinh(lo) = sqrt(c / a) / l (stable at c = 0).
    lo = jnp.arcsinh(jnp.where(hyperbolic, _safe_sqrt(c / a), sigma0) / ell)
    hi_arg = (1 + sigma0) / ell
    hi = jnp.where(
        hyperbolic,
        jnp.arccosh(jnp.where(hyperbolic, jnp.maximum(hi_arg, 1.0 + 1e-15), 2.0)),
        jnp.arcsinh(hi_arg),
    )
    x, w = gauss_legendre(n_nodes)
    half = (hi - lo) * x / 2  # v = lo + 2 half at the nodes; mid = lo + half
    # sigma = l (cosh v - cosh lo) or l (sinh v - sinh lo), written without cancellation:
    # 2 l sinh(half) times sinh(mid) or cosh(mid); all four hyperbolic functions from
    # expm1 of lo (once per phase) and of half (once per node): e^mid = e^lo e^half,
    # e^v = e^mid e^half.
    e_lo, e_half = jnp.expm1(lo), jnp.expm1(half)
    e_mid = e_lo + e_half + e_lo * e_half
    e_v = e_mid + e_half + e_mid * e_half
    sigma = 2 * ell * _sinh(e_half) * jnp.where(hyperbolic, _sinh(e_mid), _cosh(e_mid))
    dsigma_dv = ell * jnp.where(hyperbolic, _sinh(e_v), _cosh(e_v)) * (hi - lo)
    u = d * sigma
    # Q = c + 4 sin(u/2) P(a_start + u/2), P(a_start + u/2) = p0 cos(u/2) + P'(a_start) sin(u/2);
    # 0 <= u <= pi/2 (a phase ends at pi/2 - theta), so cos(u/2) = sqrt(1 - sin^2) >= 0.7.
    s_half = jnp.sin(u / 2)
    speed_sq = c + 4 * s_half * (p0 * jnp.sqrt(1 - s_half**2) + dp0 * s_half)
    integrand = d * dsigma_dv / jnp.sqrt(jnp.maximum(speed_sq, 1e-300))
    return jnp.where(empty, 0.0, jnp.sum(w * integrand))


def _phase_speed_sq(a_start, v0_sq, a_end, c_s, c_c):
    """alpha'^2 at a_end from the first integral of one phase."""
    u = a_end - a_start
    return v0_sq + 4 * jnp.sin(u / 2) * _sinusoid(c_s, c_c, a_start + u / 2)


def _phase_time_ode(a_start, v0_sq, a_end, c_s, c_c, t_max, solver, rtol, atol, max_steps):
    def vector_field(t, y, args):
        a, omega = y
        return jnp.stack([omega, _sinusoid(c_s, c_c, a)])

    def arrived(t, y, args, **kwargs):
        return y[0] - a_end

    import diffrax  # the ODE path's only: imported when used (~0.5 s of every CLI start)
    import optimistix as optx

    event = diffrax.Event(arrived, root_finder=optx.Newton(rtol=1e-12, atol=1e-14))
    sol = diffrax.diffeqsolve(
        diffrax.ODETerm(vector_field),
        solver,
        t0=0.0,
        t1=t_max,
        dt0=None,
        y0=jnp.stack([a_start, _safe_sqrt(v0_sq)]),
        stepsize_controller=diffrax.PIDController(rtol=rtol, atol=atol),
        event=event,
        saveat=diffrax.SaveAt(t1=True),
        max_steps=max_steps,
        throw=False,
    )
    ok = sol.result == diffrax.RESULTS.event_occurred
    return jnp.where(ok, sol.ts[-1], jnp.nan)


def _time_bound(a_start, v0_sq, a_end, c_s, c_c):
    """An upper bound on a phase's time (acceleration grows along a phase): the window."""
    p0 = jnp.maximum(_sinusoid(c_s, c_c, a_start), 1e-300)
    d = jnp.maximum(a_end - a_start, 0.0)
    bound = _safe_sqrt(2 * d / p0)
    bound = jnp.where(v0_sq > 0, jnp.minimum(bound, d / jnp.maximum(_safe_sqrt(v0_sq), 1e-300)), bound)
    return 2 * bound + 1e-6


@compiled
def rolling_time(
    grain: Grain,
    drag_n: ArrayLike,
    slope_rad: ArrayLike,
    alpha0_rad: ArrayLike,
    *,
    method: Method = "quadrature",
    n_nodes: int = 16,
    solver: diffrax.AbstractSolver | None = None,
    rtol: float = 1e-10,
    atol: float = 1e-12,
    max_steps: int = 4096,
) -> Array:
    """t(alpha0): the time for a grain at rest at alpha0 to reach pi/2 - theta (s).

    Scalar inputs (vmap for batches). `inf` where T <= T_R(alpha0) or alpha0 is outside
    [0, pi/2 - theta). With `grain.contact_friction` set, the grain rolls until alpha_s
    (:func:`slip_onset_angle`) and slips after it; the time is the sum of both phases.

    **Arguments:**

    - `method`: `"quadrature"` (first integral, `n_nodes` Gauss-Legendre nodes per phase)
      or `"ode"` (diffrax, `solver` default `Tsit5`, PID control at `rtol`/`atol`).
    """
    drag_n = jnp.asarray(drag_n, dtype=float)
    theta = jnp.asarray(slope_rad, dtype=float)
    a0 = jnp.asarray(alpha0_rad, dtype=float)
    a_end = jnp.pi / 2 - theta
    rc_s, rc_c = rolling_coefficients(grain, drag_n, theta)
    moving = (_sinusoid(rc_s, rc_c, a0) > 0) & (a0 < a_end) & (a0 >= 0)
    # Double where: evaluate non-moving grains at a harmless mobile angle.
    a0_safe = jnp.where(moving, a0, jnp.maximum(a_end - 1e-3, 0.0))
    drag_safe = jnp.where(moving, drag_n, jnp.maximum(drag_n, 0.0) + grain.mass * GRAVITY)
    rc_s, rc_c = rolling_coefficients(grain, drag_safe, theta)

    a_switch = jnp.clip(slip_onset_angle(grain, drag_safe, theta), a0_safe, a_end)
    phases = [(a0_safe, jnp.zeros_like(a0_safe), a_switch, rc_s, rc_c)]
    if grain.contact_friction is not None:
        v1_sq = _phase_speed_sq(a0_safe, 0.0, a_switch, rc_s, rc_c)
        sc_s, sc_c = slip_coefficients(grain, drag_safe, theta)
        phases.append((a_switch, v1_sq, a_end, sc_s, sc_c))

    total = 0.0
    for a_s, v_sq, a_e, c_s, c_c in phases:
        if method == "quadrature":
            total = total + phase_time_quadrature(a_s, v_sq, a_e, c_s, c_c, n_nodes)
        elif method == "ode":
            import diffrax

            total = total + _ode_phase(
                a_s, v_sq, a_e, c_s, c_c, solver or diffrax.Tsit5(), rtol, atol, max_steps
            )
        else:
            raise ValueError(f"method must be 'quadrature' or 'ode', got {method!r}")
    return jnp.where(moving, total, jnp.inf)


def _ode_phase(a_s, v_sq, a_e, c_s, c_c, solver, rtol, atol, max_steps):
    """One phase by diffrax; an empty phase is replaced by a dummy one and gives 0."""
    empty = a_e <= a_s
    a_e_safe = jnp.where(empty, a_s + 1.0, a_e)
    c_s_safe = jnp.where(empty, 1.0, c_s)
    c_c_safe = jnp.where(empty, 0.0, c_c)
    v_safe = jnp.where(empty, 1.0, v_sq)
    t_max = _time_bound(a_s, v_safe, a_e_safe, c_s_safe, c_c_safe)
    t = _phase_time_ode(a_s, v_safe, a_e_safe, c_s_safe, c_c_safe, t_max, solver, rtol, atol,
                        max_steps)
    return jnp.where(empty, 0.0, t)


def rolling_trajectory(
    grain: Grain, drag_n, slope_rad, alpha0_rad, ts, *, rtol: float = 1e-10, atol: float = 1e-12
):
    """alpha(t), alpha'(t) and the particle spin omega(t) on the times `ts` (pure rolling
    then slip), by diffrax, for plots (Fig. 3-19, 3-20). Values after arrival are held.

    Returns a dict of arrays: `alpha`, `alpha_dot`, `spin`, `slipping`, `mu_min`.
    """
    import diffrax

    theta = jnp.asarray(slope_rad, dtype=float)
    a_end = jnp.pi / 2 - theta
    a_sw = slip_onset_angle(grain, drag_n, theta)
    rc = rolling_coefficients(grain, drag_n, theta)
    sc = slip_coefficients(grain, drag_n, theta) if grain.contact_friction is not None else rc
    mu = grain.contact_friction if grain.contact_friction is not None else 0.0
    mg, r = grain.mass * GRAVITY, grain.radius_m

    def vector_field(t, y, args):
        a, w, spin = y
        done = a >= a_end
        slip = a >= a_sw
        acc = jnp.where(slip, _sinusoid(*sc, a), _sinusoid(*rc, a))
        n = mg * jnp.sin(a + theta) + drag_n * jnp.cos(a)
        spin_acc = jnp.where(slip, mu * n * r / grain.moment_of_inertia, acc)
        return jnp.where(done, 0.0, jnp.stack([w, acc, spin_acc]))

    sol = diffrax.diffeqsolve(
        diffrax.ODETerm(vector_field), diffrax.Tsit5(), 0.0, ts[-1], None,
        jnp.stack([jnp.asarray(alpha0_rad, float), 0.0, 0.0]),
        saveat=diffrax.SaveAt(ts=ts),
        stepsize_controller=diffrax.PIDController(rtol=rtol, atol=atol),
        max_steps=100_000,
    )
    a, w, spin = sol.ys.T
    from ._grain import minimum_contact_friction

    return {
        "alpha": a,
        "alpha_dot": w,
        "spin": spin,
        "slipping": a >= a_sw,
        "mu_min": minimum_contact_friction(grain, drag_n, theta, a),
    }

