"""`jaxflow run` of a case (or `--command calibrate` / `sensitivity`, with its defaults) in
a fresh process, with an empty and with a warm compilation cache, for one or more copies of
the code, alternated round by round so that the machine's drift falls on each alike
(bench.py's `run_cli_fresh_s` and `run_cli_cached_s`, repeated). Each copy is a folder
holding `jaxflow/` (a git worktree of another commit, say), run from there (`python -m`
puts the working folder first on the path).

    python benchmarks/cli_run.py --rounds 3 --code . --code /tmp/before --out FILE.json

With `--cached-observations FILE.json` (calibrate), the run on the warm cache observed
other values: a second back-analysis of the case, of other field data.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
from _timing import machine

ROOT = Path(__file__).resolve().parent.parent


def _seconds(code: Path, args: list[str], cache: str) -> float:
    env = {**os.environ, "JAXFLOW_CACHE_DIR": cache}
    t0 = time.perf_counter()
    subprocess.run([sys.executable, "-m", "jaxflow.cli", *args], check=True, env=env,
                   stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, cwd=code)
    return time.perf_counter() - t0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--case", default=str(ROOT / "cases" / "tsing_shan_1990.toml"))
    ap.add_argument("--code", action="append", help="a folder holding jaxflow/ (repeatable; "
                    "default this checkout)")
    ap.add_argument("--command", choices=("run", "calibrate", "sensitivity"), default="run")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--cached-observations", default=None, metavar="FILE.json",
                    help="the warm-cache run with these observations (calibrate)")
    ap.add_argument("--out", required=True)
    args = ap.parse_args(argv)
    codes = [Path(c).resolve() for c in (args.code or [str(ROOT)])]
    if args.cached_observations and args.command != "calibrate":
        ap.error("--cached-observations: for --command calibrate")
    again = (["--observations", str(Path(args.cached_observations).resolve())]
             if args.cached_observations else [])
    for c in codes:
        if not (c / "jaxflow" / "cli.py").is_file():
            ap.error(f"--code {c}: no jaxflow/cli.py there")
    rows = {str(c): {"fresh_s": [], "cached_s": []} for c in codes}
    with tempfile.TemporaryDirectory() as tmp:
        for k in range(args.rounds):
            for i, c in enumerate(codes):
                cache = os.path.join(tmp, f"cache{i}_{k}")
                run = [args.command, args.case, "--out", os.path.join(tmp, f"run{i}")]
                rows[str(c)]["fresh_s"].append(_seconds(c, run, cache))
                rows[str(c)]["cached_s"].append(_seconds(c, run + again, cache))
    out = {"machine": machine(), "command": args.command, "case": args.case,
           "rounds": args.rounds, "cached_observations": args.cached_observations,
           "codes": rows}
    Path(args.out).write_text(json.dumps(out, indent=1) + "\n")
    for c, r in rows.items():
        print(f"{c}: fresh {min(r['fresh_s']):.2f} s (of {len(r['fresh_s'])}), "
              f"cached {min(r['cached_s']):.2f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
