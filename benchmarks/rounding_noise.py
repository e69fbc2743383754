"""How much a scene's summary moves under rounding-level changes of its parameters.

Runs the scene 8 times with the basal friction raised by k * 1e-11 deg and the internal
friction lowered by k * 3e-12 deg (k = 0..7) and prints, per summary figure, the spread
(max - min) / |mean|. Smooth outputs move by ~1e-12; outputs set by discrete events (which
step a slice is held in, maxima over steps and cells) move by more. The golden test's
tolerances and docs/hard_cases.md come from this.

    python benchmarks/rounding_noise.py cases/usgs_flume_2009.toml [--set KEY=VALUE ...]
"""

from __future__ import annotations

import argparse

import jax

jax.config.update("jax_enable_x64", True)
import numpy as np  # noqa: E402

from jaxflow import outputs  # noqa: E402
from jaxflow import scene as sc  # noqa: E402
from jaxflow._runout import simulate_chunked  # noqa: E402


def spread(scene: sc.Scene, n: int = 8) -> dict[str, tuple[float, float]]:
    phi_b = scene.data["basal"]["friction_deg"]
    phi = scene.data["material"]["internal_friction_deg"]
    rows = []
    for k in range(n):
        s = scene.with_overrides([f"basal.friction_deg={phi_b + k * 1e-11!r}",
                                  f"material.internal_friction_deg={phi - k * 3e-12!r}"])
        p = s.path()
        rows.append(outputs.summary(s, simulate_chunked(p, s.initial_state(p), s.params(),
                                                       s.config(), n_chunks=20)))
    out = {}
    for key, v in rows[0].items():
        if isinstance(v, float) and key != "mass_balance_error":
            vals = np.array([r[key] for r in rows])
            out[key] = (float(vals.mean()),
                        float((vals.max() - vals.min()) / max(abs(vals.mean()), 1e-300)))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("scene")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    args = ap.parse_args()
    for key, (mean, rel) in spread(sc.load(args.scene).with_overrides(args.set)).items():
        print(f"{key:28s} {mean:.10g}  spread {rel:.2e}")


if __name__ == "__main__":
    main()
