"""jaxflow: differentiable debris-flow runout with progressive-scouring entrainment.

Implements the particle-scale entrainment model and the energy-based slice runout of
Wang's PhD thesis (see README.md). Public names are re-exported here; modules are private.

The names are loaded on first use (PEP 562), so that `import jaxflow` and the command
line start without importing JAX: `jaxflow run` starts the processes that draw its
figures first (`jaxflow._drawing`).
"""

from __future__ import annotations

import importlib
import importlib.util
from typing import TYPE_CHECKING

# each public name: the module that defines it
_PUBLIC = {
    "Alpha0Distribution": "_distribution",
    "alpha0_from_pivot_angle": "_distribution",
    "bishop_bulk_friction": "_distribution",
    "bishop_contact_friction": "_distribution",
    "caquot_bulk_friction": "_distribution",
    "caquot_contact_friction": "_distribution",
    "li_komar_pivot_angle_deg": "_distribution",
    "GRAVITY": "_grain",
    "MODES": "_grain",
    "Grain": "_grain",
    "alpha0_min": "_grain",
    "drag_from_stress": "_grain",
    "erosion_mode": "_grain",
    "minimum_contact_friction": "_grain",
    "rolling_threshold": "_grain",
    "shear_threshold": "_grain",
    "slip_onset_angle": "_grain",
    "stress_from_drag": "_grain",
    "ConstantRate": "_laws",
    "EntrainmentLaw": "_laws",
    "FlowAtBed": "_laws",
    "GrowthLaw": "_laws",
    "MedinaDynamic": "_laws",
    "MedinaStatic": "_laws",
    "RollingLaw": "_laws",
    "TabulatedRollingLaw": "_laws",
    "growth_rate_from_volumes": "_laws",
    "FlowPath": "_path",
    "bed_elevation": "_path",
    "GRAIN_RADIUS": "_rate",
    "Bed": "_rate",
    "RateTable": "_rate",
    "rolling_rate": "_rate",
    "rolling_rate_batch": "_rate",
    "rolling_rate_from_stress": "_rate",
    "phase_time_quadrature": "_rolling",
    "rolling_time": "_rolling",
    "rolling_trajectory": "_rolling",
    "RunoutConfig": "_runout",
    "RunoutParams": "_runout",
    "RunoutResult": "_runout",
    "RunoutState": "_runout",
    "depth_source": "_runout",
    "earth_pressure_coefficients": "_runout",
    "flow_depth": "_runout",
    "for_scheme": "_runout",
    "graded_fractions": "_runout",
    "initial_state": "_runout",
    "prepare": "_runout",
    "simulate": "_runout",
    "simulate_chunked": "_runout",
    "slice_velocity": "_runout",
    "step": "_runout",
    "uniform_source": "_runout",
}

__all__ = sorted(_PUBLIC)
__version__ = "0.1.0"


def __getattr__(name: str):
    """A public name, imported from its module on first use; or a submodule not imported
    yet (`jaxflow._rolling`, `jaxflow.scene`), as the package's eager imports gave."""
    module = _PUBLIC.get(name)
    if module is not None:
        value = getattr(importlib.import_module(f".{module}", __name__), name)
    elif not name.startswith("__") and importlib.util.find_spec(f"{__name__}.{name}"):
        value = importlib.import_module(f".{name}", __name__)
    else:
        raise AttributeError(f"module 'jaxflow' has no attribute {name!r}")
    globals()[name] = value
    return value


def __dir__():
    return sorted({*globals(), *_PUBLIC})


if TYPE_CHECKING:  # the names as a type checker or an editor sees them
    from ._distribution import Alpha0Distribution as Alpha0Distribution
    from ._distribution import alpha0_from_pivot_angle as alpha0_from_pivot_angle
    from ._distribution import bishop_bulk_friction as bishop_bulk_friction
    from ._distribution import bishop_contact_friction as bishop_contact_friction
    from ._distribution import caquot_bulk_friction as caquot_bulk_friction
    from ._distribution import caquot_contact_friction as caquot_contact_friction
    from ._distribution import li_komar_pivot_angle_deg as li_komar_pivot_angle_deg
    from ._grain import GRAVITY as GRAVITY
    from ._grain import MODES as MODES
    from ._grain import Grain as Grain
    from ._grain import alpha0_min as alpha0_min
    from ._grain import drag_from_stress as drag_from_stress
    from ._grain import erosion_mode as erosion_mode
    from ._grain import minimum_contact_friction as minimum_contact_friction
    from ._grain import rolling_threshold as rolling_threshold
    from ._grain import shear_threshold as shear_threshold
    from ._grain import slip_onset_angle as slip_onset_angle
    from ._grain import stress_from_drag as stress_from_drag
    from ._laws import ConstantRate as ConstantRate
    from ._laws import EntrainmentLaw as EntrainmentLaw
    from ._laws import FlowAtBed as FlowAtBed
    from ._laws import GrowthLaw as GrowthLaw
    from ._laws import MedinaDynamic as MedinaDynamic
    from ._laws import MedinaStatic as MedinaStatic
    from ._laws import RollingLaw as RollingLaw
    from ._laws import TabulatedRollingLaw as TabulatedRollingLaw
    from ._laws import growth_rate_from_volumes as growth_rate_from_volumes
    from ._path import FlowPath as FlowPath
    from ._path import bed_elevation as bed_elevation
    from ._rate import GRAIN_RADIUS as GRAIN_RADIUS
    from ._rate import Bed as Bed
    from ._rate import RateTable as RateTable
    from ._rate import rolling_rate as rolling_rate
    from ._rate import rolling_rate_batch as rolling_rate_batch
    from ._rate import rolling_rate_from_stress as rolling_rate_from_stress
    from ._rolling import phase_time_quadrature as phase_time_quadrature
    from ._rolling import rolling_time as rolling_time
    from ._rolling import rolling_trajectory as rolling_trajectory
    from ._runout import RunoutConfig as RunoutConfig
    from ._runout import RunoutParams as RunoutParams
    from ._runout import RunoutResult as RunoutResult
    from ._runout import RunoutState as RunoutState
    from ._runout import depth_source as depth_source
    from ._runout import earth_pressure_coefficients as earth_pressure_coefficients
    from ._runout import flow_depth as flow_depth
    from ._runout import for_scheme as for_scheme
    from ._runout import graded_fractions as graded_fractions
    from ._runout import initial_state as initial_state
    from ._runout import prepare as prepare
    from ._runout import simulate as simulate
    from ._runout import simulate_chunked as simulate_chunked
    from ._runout import slice_velocity as slice_velocity
    from ._runout import step as step
    from ._runout import uniform_source as uniform_source
