"""XLA's options for programs whose compiling costs more than their calls (a `jaxflow run`,
a calibration's few dozen runs, every program's outputs): optimisation level 1 and XLA's
elemental emitters. They compile the Tsing Shan run in about half the time, and it runs
~10 % slower (docs/benchmarks.md, "Quick compilation"). The CLI passes them per program
(`jaxflow._compiled`); the test suite compiles every program with them, as `XLA_FLAGS`
(tests/conftest.py). This module imports nothing, so that the flags can be set before JAX
starts."""

QUICK_COMPILE = {"xla_backend_optimization_level": 1, "xla_cpu_use_fusion_emitters": False}


def as_xla_flags(options: dict) -> dict[str, str]:
    """`options` as the values of `XLA_FLAGS`' `--name=value` flags."""
    return {k: str(v).lower() if isinstance(v, bool) else str(v) for k, v in options.items()}
