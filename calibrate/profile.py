"""Which segment of a reconstructed profile decides the answer: the derivatives of a run's
outputs with respect to the elevations of the profile's knots (a scene's `[profile] z_m`),
by forward-mode autodiff through the whole run (docs/calibration.md, "The profile's
knots").

The bed is the piecewise-linear interpolation of the knots on the cells
(`jaxflow.FlowPath.from_profile`), so raising knot k by dz_k raises every cell centre by
B[:, k] dz_k, with B the hat functions of the knots on the cells (`knot_basis`; the last
knot also carries the flat run-out appended after it). The erodible layer keeps its
thickness (the rigid floor moves with the bed) and the source keeps its plan position and
volume. Each derivative is reported per metre of raise and as a relief elasticity,
(H / y) dy/dz_k with H the profile's relief (its highest knot minus its lowest): the
relative change of y when knot k moves by the whole relief, which compares knots and
cases on one scale (an elasticity in z itself would depend on the datum).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

import jaxflow as jf
from jaxflow.scene import Scene

OUTPUTS = ("runout_distance_m", "final_volume_m3")


@dataclass
class KnotSensitivity:
    x_m: np.ndarray  # the knots (horizontal, m)
    z_m: np.ndarray  # their elevations (m)
    outputs: tuple[str, ...]
    values: np.ndarray  # (outputs,) at the profile as given
    per_m: np.ndarray  # (outputs, knots): dy / dz_k, the output's units per metre of raise
    relief_m: float  # H, the highest knot minus the lowest

    @property
    def relief_elasticity(self) -> np.ndarray:
        """(outputs, knots): (H / y) dy / dz_k."""
        return self.per_m * self.relief_m / self.values[:, None]


def knot_basis(scene: Scene) -> np.ndarray:
    """(cells, knots): d z0 / d z_k, the hat function of each knot at the cell centres."""
    prof = scene.data["profile"]
    x = np.asarray(prof["x_m"], dtype=float)
    centres = np.asarray(scene.path().x_centres)
    if prof["extend_m"] > 0:  # the run-out appended after the last knot is at its elevation
        x = np.append(x, x[-1] + prof["extend_m"])
    basis = np.zeros((len(centres), len(prof["x_m"])))
    for k in range(len(prof["x_m"])):
        unit = np.zeros(len(x))
        unit[k] = 1.0
        if k == len(prof["x_m"]) - 1:
            unit[k:] = 1.0
        basis[:, k] = np.interp(centres, x, unit)
    return basis


def raised_run(scene: Scene, outputs: tuple[str, ...] = OUTPUTS):
    """dz (knots,) -> the `outputs` (RunoutResult attributes) of the scene's run with knot
    k raised by dz_k (traceable: `knot_sensitivities` differentiates it)."""
    path, s0, params, config = (scene.path(), scene.initial_state(), scene.params(),
                                scene.config())
    basis = jnp.asarray(knot_basis(scene))

    def run(dz):
        d = basis @ dz
        raised = eqx.tree_at(lambda p: (p.z0, p.z_rigid), path, (path.z0 + d, path.z_rigid + d))
        r = jf.simulate(raised, dataclasses.replace(s0, z_bed=s0.z_bed + d), params, config)
        return jnp.stack([getattr(r, k) for k in outputs])

    return run


def knot_sensitivities(scene: Scene, outputs: tuple[str, ...] = OUTPUTS) -> KnotSensitivity:
    """dy / dz_k of each of `outputs` at the scene as given, all knots in one forward-mode
    pass (one tangent per knot). The derivative is the local one: where an output jumps
    with the bed (a slice held or not), central differences agree with it only over steps
    smaller than the jumps' spacing (measured on the twin scene: ~0.05 m)."""
    run = raised_run(scene, outputs)

    def with_value(dz):  # the run traced once: its value rides along as jacfwd's aux
        y = run(dz)
        return y, y

    z = np.asarray(scene.data["profile"]["z_m"], dtype=float)
    jac, y = jax.jit(jax.jacfwd(with_value, has_aux=True))(jnp.zeros(len(z)))
    return KnotSensitivity(np.asarray(scene.data["profile"]["x_m"], dtype=float), z,
                           tuple(outputs), np.asarray(y), np.asarray(jac),
                           float(z.max() - z.min()))
