"""A surrogate of a problem's residuals for the posterior's delayed acceptance: a Gaussian
process per residual, conditioned on the solver's values *and* forward-mode Jacobians at a
few design points (gradient-enhanced kriging; Rasmussen & Williams 2006, "Gaussian
Processes for Machine Learning", §9.4, derivative observations).

In whitened coordinates x = L^-1 (z - c) each residual is r(x) = a + b.x + f(x), the linear
part fitted to the values and gradients by least squares, f a zero-mean process with the
squared-exponential covariance s^2 exp(-|x - y|^2 / (2 l^2)). Its length l and the
nuggets on the values and the gradients (the solver's outputs are smooth only to ~0.1-1 %,
and their autodiff slopes can disagree with their secants: docs/calibration.md "Non-smooth
outputs") are chosen per residual over a grid by the leave-one-out error of the values
(Rasmussen & Williams eq. 5.12; the marginal likelihood was tried and rewards the
near-singular covariances of a rough output). The posterior mean at x is the surrogate:

    r(x) = a + b.x + k(x)^T K^-1 (y - m),

with y the stacked values and gradients, m the linear part's, K their joint covariance and
k(x) the covariance of r(x) with each of them. The fit is NumPy; the prediction is a JAX
function of a padded pytree (`Surrogate.arrays`) of a fixed number of points, so one
compiled sampler serves every round of the design and every twin of a problem.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np

LENGTHS = np.geomspace(1.0, 30.0, 9)  # the grid of l (whitened units)
# nuggets of the gradients' variance s^2 / l^2 and of the values' s^2; their floors keep
# an interpolant of a rough output from ripples that NUTS would find and stay in
GRADIENT_NUGGETS = (1e-2, 1e-1, 0.3, 1.0)
VALUE_NUGGETS = (1e-4, 1e-3, 1e-2)
GRADIENT_OUTLIER = 20.0  # a gradient this many times the residual's median norm is left out
LEFT_OUT = 1e12  # the nugget of a gradient left out
FAR = 1e6  # where padded points sit: their covariance with any x underflows to 0


@dataclass
class Surrogate:
    """The fitted surrogate of m residuals of d parameters from n design points."""

    centre: np.ndarray  # (d,) c
    chol: np.ndarray  # (d, d) L, lower triangular
    x: np.ndarray  # (n, d) the design points, whitened
    linear: np.ndarray  # (m, d + 1) a, b per residual
    weights: np.ndarray  # (m, n, d + 1) s^2 K^-1 (y - m): per point, value and gradient parts
    length: np.ndarray  # (m,) l
    nugget: np.ndarray  # (m, 2) the chosen nuggets of the gradients and the values

    def arrays(self, n_max: int) -> dict:
        """The prediction's inputs with the points padded to `n_max` (far away, weight 0)."""
        n, d = self.x.shape
        if n > n_max:
            raise ValueError(f"the surrogate has {n} design points, more than {n_max}")
        x = np.full((n_max, d), FAR)
        x[:n] = self.x
        w = np.zeros((self.weights.shape[0], n_max, d + 1))
        w[:, :n] = self.weights
        return {"centre": jnp.asarray(self.centre), "chol": jnp.asarray(self.chol),
                "x": jnp.asarray(x), "linear": jnp.asarray(self.linear),
                "weights": jnp.asarray(w), "length": jnp.asarray(self.length)}

    def __call__(self, z):
        """The residuals at z (d,), by one compiled program per power-of-two padding of
        the design (8, 16, ...): a design that grows round by round compiles a few times,
        not once per size, and no operation runs on its own."""
        n = self.x.shape[0]
        return _predict(self.arrays(max(8, 1 << (n - 1).bit_length())), z)


def predict(arrays: dict, z):
    """The surrogate's residuals (m,) at z (d,): the module docstring's posterior mean."""
    x = jnp.linalg.solve(arrays["chol"], z - arrays["centre"])  # L is small (d x d)
    diff = x[None, :] - arrays["x"]  # (n, d)
    dist2 = jnp.sum(diff**2, axis=1)
    ell2 = arrays["length"][:, None] ** 2  # (m, 1)
    k = jnp.exp(-0.5 * dist2[None, :] / ell2)  # (m, n)
    # covariance of r(x) with the value at x_j: k; with its gradient: d k / d x_j = k diff / l^2
    kg = k[:, :, None] * diff[None, :, :] / ell2[:, :, None]  # (m, n, d)
    w = arrays["weights"]
    gp = jnp.sum(k * w[:, :, 0], axis=1) + jnp.sum(kg * w[:, :, 1:], axis=(1, 2))
    lin = arrays["linear"]
    return lin[:, 0] + lin[:, 1:] @ x + gp


_predict = jax.jit(predict)


def _joint_covariance(x: np.ndarray, ell: float) -> np.ndarray:
    """The unit-variance covariance of the stacked [values (n); gradients (n*d)] at x."""
    n, d = x.shape
    diff = x[:, None, :] - x[None, :, :]  # (n, n, d): x_i - x_j
    k = np.exp(-0.5 * np.sum(diff**2, axis=2) / ell**2)
    k_fg = k[:, :, None] * diff / ell**2  # cov(f_i, g_j) = d k / d y
    k_gg = k[:, :, None, None] * (np.eye(d)[None, None] / ell**2
                                  - diff[:, :, :, None] * diff[:, :, None, :] / ell**4)
    top = np.concatenate([k, k_fg.reshape(n, n * d)], axis=1)
    bottom = np.concatenate([-k_fg.transpose(0, 2, 1).reshape(n * d, n),
                             k_gg.transpose(0, 2, 1, 3).reshape(n * d, n * d)], axis=1)
    return np.concatenate([top, bottom], axis=0)


def _stack(values: np.ndarray, grads: np.ndarray) -> np.ndarray:
    """[values (n); gradients (n*d), point by point] of one residual."""
    return np.concatenate([values, grads.reshape(-1)])


def fit_surrogate(z: np.ndarray, r: np.ndarray, jac: np.ndarray, centre: np.ndarray,
                  chol: np.ndarray) -> Surrogate:
    """The surrogate of residuals r (n, m) with Jacobians jac (n, m, d) = d r / d z at the
    points z (n, d), in the coordinates x = chol^-1 (z - centre)."""
    z, r, jac = np.asarray(z, float), np.asarray(r, float), np.asarray(jac, float)
    n, m = r.shape
    d = z.shape[1]
    x = whiten(z, centre, chol)
    gx = jac @ chol  # d r / d x = (d r / d z) L
    linear = np.zeros((m, d + 1))
    weights = np.zeros((m, n, d + 1))
    length, nugget = np.zeros(m), np.zeros((m, 2))
    design = np.concatenate([np.concatenate([np.ones((n, 1)), x], axis=1),
                             np.concatenate([np.zeros((n * d, 1)),
                                             np.tile(np.eye(d), (n, 1))], axis=1)])
    for j in range(m):
        # a gradient far above the others (autodiff through an event: the front reaching a
        # station, a slice stopping) says nothing of the slope at the design's scale: it
        # is left out (an infinite nugget), its value kept
        norm = np.linalg.norm(gx[:, j, :], axis=1)
        wild = np.repeat(norm > GRADIENT_OUTLIER * max(np.median(norm), 1e-12), d)
        y = _stack(r[:, j], np.where(wild.reshape(n, d), 0.0, gx[:, j, :]))
        rows = np.concatenate([np.ones(n, dtype=bool), ~wild])
        coef = np.linalg.lstsq(design[rows], y[rows], rcond=None)[0]
        resid = np.where(rows, y - design @ coef, 0.0)
        best = None
        for ell in LENGTHS:
            k1 = _joint_covariance(x, ell)
            for eps, eps_v in itertools.product(GRADIENT_NUGGETS, VALUE_NUGGETS):
                diag = np.concatenate([np.full(n, eps_v),
                                       np.where(wild, LEFT_OUT, eps / ell**2)])
                try:
                    c = np.linalg.cholesky(k1 + np.diag(diag))
                except np.linalg.LinAlgError:
                    continue
                inverse = np.linalg.inv(c)
                inverse = inverse.T @ inverse  # (c c^T)^-1
                alpha1 = inverse @ resid
                # leave-one-out errors of the values (R&W eq. 5.12), invariant to s^2
                loo = float(np.sum((alpha1[:n] / np.diag(inverse)[:n]) ** 2))
                if best is None or loo < best[0]:
                    best = (loo, ell, (eps, eps_v), alpha1)
        if best is None:
            raise ValueError("the surrogate's covariance is singular at every length")
        _, ell, eps, alpha1 = best
        linear[j] = coef
        # K = s^2 (K1 + nuggets) and k(x) = s^2 k1(x): the mean needs k1^T alpha1 only, so
        # s^2 (which the leave-one-out errors do not depend on) is never needed
        weights[j, :, 0] = alpha1[:n]
        weights[j, :, 1:] = alpha1[n:].reshape(n, d)
        length[j], nugget[j] = ell, eps
    return Surrogate(np.asarray(centre, float), np.asarray(chol, float), x, linear, weights,
                     length, nugget)


def whiten(z, centre, chol) -> np.ndarray:
    """Points z (k, d) in the coordinates x = chol^-1 (z - centre)."""
    return np.linalg.solve(chol, (np.asarray(z, float) - centre).T).T


def whitening(cov: np.ndarray, floor: float = 1e-4, cap: float = 4.0) -> np.ndarray:
    """A lower-triangular L with L L^T = `cov`, its eigenvalues clipped to [floor, cap]
    and to at least 1e-3 of the largest (in z, whose prior sd under a uniform prior is
    ~1.8) so that a degenerate or unbounded direction still gets a finite scale."""
    cov = np.asarray(cov, float)
    cov = 0.5 * (cov + cov.T)
    w, v = np.linalg.eigh(cov)
    w = np.where(np.isfinite(w), w, cap)
    w = np.clip(w, max(floor, 1e-3 * min(w.max(), cap)), cap)
    return np.linalg.cholesky((v * w) @ v.T)


def maximin(candidates: np.ndarray, design: np.ndarray, k: int,
            min_distance: float = 0.25) -> np.ndarray:
    """Up to k rows of `candidates` picked one by one, each the farthest from the design and
    the rows already picked (whitened coordinates), none closer than `min_distance` to
    them: a space-filling batch (empty where the candidates add nothing)."""
    cand = np.asarray(candidates, float)
    placed = np.asarray(design, float)
    d2 = np.min(np.sum((cand[:, None, :] - placed[None, :, :]) ** 2, axis=2), axis=1)
    picked = []
    for _ in range(min(k, len(cand))):
        i = int(np.argmax(d2))
        if d2[i] < min_distance**2:
            break
        picked.append(i)
        d2 = np.minimum(d2, np.sum((cand - cand[i]) ** 2, axis=1))
        d2[i] = -1.0
    return np.asarray(picked, dtype=int)
