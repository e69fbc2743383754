"""A case's posterior beside the local methods (notebook 06): the `posterior.json` of a
`jaxflow posterior` run, and at its optimum the Gauss-Newton covariance and the thesis's
one-at-a-time study (`calibrate.posterior.local_view`), in one JSON.

    jaxflow posterior cases/niumian_2008.toml --out /tmp/post --chains 2 --warmup 50 \\
        --samples 60 --max-tree-depth 4 --predictive-draws 12 --seed 1
    python benchmarks/posterior_case.py cases/niumian_2008.toml /tmp/post/posterior.json \\
        --out benchmarks/results/posterior_niumian_cpu.json

The profiles are reconstructions from the thesis's text (cases/README.md).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)
sys.path.insert(0, str(Path(__file__).parent))
from _timing import machine

import calibrate as cal
from calibrate.posterior import local_view
from jaxflow import scene as jscene
from jaxflow.outputs import write_json


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("scene")
    ap.add_argument("posterior_json")
    ap.add_argument("--out", required=True)
    args = ap.parse_args(argv)
    post = json.loads(Path(args.posterior_json).read_text())
    problem = cal.Problem(jscene.load(args.scene), post["free"])
    local = local_view(problem, [post["optimum"][k] for k in post["free"]])
    out = {"machine": machine(), "scene": args.scene, "posterior": post, "local": local}
    write_json(out, Path(args.out))  # non-finite values as null
    return 0


if __name__ == "__main__":
    sys.exit(main())
