"""Compiled programs: one per call signature for the public kernel functions (`compiled`),
and the CLI's programs kept on disk between processes (`ExecutableStore`).

Called outside a trace, a JAX function runs op by op, each op a small program of its own:
the rolling rate's first eager call compiled ~10 s of such programs (measured on the 2-core
development machine), where the same function as one program compiles in ~1 s. `compiled`
wraps a function in `equinox.filter_jit` and turns its positional numbers into arrays
first, so that a new value (a Python float) does not compile a new program; keyword
arguments are options and stay as given (static where they are not arrays)."""

from __future__ import annotations

import contextlib
import contextvars
import functools
import hashlib
import numbers
import os
import pickle
import platform
import sys
import tempfile
import threading
import types
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.experimental import serialize_executable

from ._xla_flags import QUICK_COMPILE, as_xla_flags


def _as_array(a):
    if isinstance(a, (numbers.Number, np.ndarray, np.generic)) and not isinstance(a, bool):
        return jnp.asarray(a)
    return a


def compiled(fn):
    program = eqx.filter_jit(fn)

    @functools.wraps(fn)
    def call(*args, **kwargs):
        return program(*map(_as_array, args), **kwargs)

    return call


def _unknown_option(error: RuntimeError) -> bool:
    # (XLA's runtime error: jax.errors.JaxRuntimeError, a RuntimeError, in recent versions)
    return "No such compile option" in str(error)


def compile_lowered(lowered, options: dict):
    """`lowered.compile(options)`, or with XLA's defaults where this XLA lacks an option."""
    if options:
        try:
            return lowered.compile(options)
        except RuntimeError as e:
            if not _unknown_option(e):
                raise
    return lowered.compile()


def _nested(error: ValueError) -> bool:
    # JAX refuses compile options on a jit inside a trace, even where no argument is traced
    # (the function called from a traced one with constants only)
    return "top-level" in str(error)


_KEPT = contextvars.ContextVar("jaxflow_kept_programs", default=None)


@contextlib.contextmanager
def programs_kept_in(store: ExecutableStore | None):
    """Within the block, in this thread, the `quick_jit` programs called outside a trace run
    through `store` (`ExecutableStore.call`): a later process loads them without tracing
    or lowering them. The CLI's commands that call them once or a few times (`jaxflow run`,
    `compare`) keep them beside their run's programs; None keeps nothing."""
    token = _KEPT.set(store)
    try:
        yield store
    finally:
        _KEPT.reset(token)


def _code_key(code: types.CodeType) -> tuple:
    """A function's code as a key that another process computes alike: its line, bytecode,
    names and constants, a nested code object (a comprehension's, a lambda's) by its own key
    (its repr holds its address)."""
    return (code.co_firstlineno, code.co_code.hex(), code.co_names,
            tuple(_code_key(c) if isinstance(c, types.CodeType) else repr(c)
                  for c in code.co_consts))


def quick_jit(fn):
    """`equinox.filter_jit(fn)`, compiled with QUICK_COMPILE where it is called outside a
    trace (XLA's defaults where this XLA lacks one of them): for a small program a process
    calls once or a few times. Inside a trace it is part of the traced program. Inside
    `programs_kept_in(store)` it runs through the store, keyed also by its code (which
    tells apart the lambdas of a module); a function with a closure or default values,
    which the key would miss, is not kept."""
    quick, plain = eqx.filter_jit(fn, compiler_options=QUICK_COMPILE), eqx.filter_jit(fn)
    known = True  # whether this XLA knows the options
    keepable = not (fn.__closure__ or fn.__defaults__ or fn.__kwdefaults__)
    key = _code_key(fn.__code__)

    @functools.wraps(fn)
    def call(*args, **kwargs):
        nonlocal known
        traced = any(isinstance(a, jax.core.Tracer) for a in jax.tree.leaves((args, kwargs)))
        store = _KEPT.get()
        if store is not None and keepable and not traced and not kwargs:
            return store.call(plain, *args, key=key)
        if known and not traced:
            try:
                return quick(*args, **kwargs)
            except RuntimeError as e:
                if not _unknown_option(e):
                    raise
                known = False
            except ValueError as e:
                if not _nested(e):
                    raise
        return plain(*args, **kwargs)

    return call


def _beyond_xla_flags(options: dict) -> dict:
    """`options` less those that the process's `XLA_FLAGS` already sets to the same value:
    either way the same program is compiled, so it gets one key in `ExecutableStore` (the
    test suite sets QUICK_COMPILE as flags, and the CLI's commands with and without quick
    compilation then share their programs)."""
    given = dict(flag[2:].split("=", 1) for flag in os.environ.get("XLA_FLAGS", "").split()
                 if flag.startswith("--") and "=" in flag)
    wanted = as_xla_flags(options)
    return {k: v for k, v in options.items() if given.get(k) != wanted[k]}


def _is_array(a) -> bool:
    return eqx.is_array(a) or isinstance(a, jax.ShapeDtypeStruct)


class _Slot:
    """Where an output array goes in a stored program's output skeleton."""


def _split_arrays(tree):
    """(the array leaves of `tree`, `tree` with each of them replaced by a `_Slot`)."""
    leaves, treedef = jax.tree.flatten(tree)
    arrays = [a for a in leaves if eqx.is_array(a)]
    return arrays, jax.tree.unflatten(treedef, [_Slot() if eqx.is_array(a) else a
                                                for a in leaves])


def _fill(skeleton, arrays):
    leaves, treedef = jax.tree.flatten(skeleton)
    it = iter(arrays)
    return jax.tree.unflatten(treedef, [next(it) if isinstance(a, _Slot) else a
                                        for a in leaves])


def _host_cpu() -> str:
    """The host CPU: its model and instruction-set flags (Linux's /proc/cpuinfo), else what
    `platform` says. XLA compiles for the CPU it runs on, and the device kind is "cpu" on
    every one, so without this a store folder shared by machines of different CPUs (a home
    directory on a cluster) would hold one program for all: XLA's loader refuses a program
    built for features the host lacks, and each machine would then compile and overwrite
    the other's."""
    try:
        lines = Path("/proc/cpuinfo").read_text().splitlines()
    except OSError:
        return f"{platform.machine()} {platform.processor()}"
    fields = ("model name", "flags", "Features", "CPU implementer", "CPU part")
    kept = sorted({line for line in lines if line.split(":")[0].strip() in fields})
    return hashlib.sha256("\n".join(kept).encode()).hexdigest()[:16]


@functools.cache
def _environment() -> str:
    """What a compiled program depends on besides its arguments: this package's source,
    the JAX and jaxlib versions, XLA's flags, the backend's device, the host CPU
    (`_host_cpu`) and the float64 switch."""
    import jaxlib

    digest = hashlib.sha256()
    for file in sorted(Path(__file__).parent.rglob("*.py")):
        digest.update(file.name.encode())
        digest.update(file.read_bytes())
    device = jax.devices()[0]
    return (f"{digest.hexdigest()} jax {jax.__version__} jaxlib {jaxlib.__version__} "
            f"{device.platform} {device.device_kind} {_host_cpu()} x64 {jax.config.jax_enable_x64} "
            f"python {sys.version_info[:2]} XLA_FLAGS {os.environ.get('XLA_FLAGS', '')!r}")


_HITS = threading.local()  # per thread: `ExecutableStore.prepare` compiles beside the caller


@functools.cache
def _listen_for_cache_hits() -> None:
    def count(event: str, **_):  # (called in the thread that compiles)
        if event == "/jax/compilation_cache/cache_hits":
            _HITS.n = getattr(_HITS, "n", 0) + 1

    jax.monitoring.register_event_listener(count)


def _persistent_cache_hits() -> int:
    """How many programs this thread has loaded from JAX's persistent compilation cache."""
    _listen_for_cache_hits()
    return getattr(_HITS, "n", 0)


def _scipy_lapack_modules() -> None:
    """Load the two Cython modules whose function tables jaxlib's LAPACK initialisation
    reads (`scipy.linalg.cython_blas`, `cython_lapack`) from their files, under their own
    names, without importing the `scipy.linalg` package around them (0.13-0.18 s of every
    process that loads a stored program: docs/benchmarks.md, "Programs kept between
    processes"). A later `import scipy.linalg` works as usual and finds them in
    `sys.modules`; the package then has no attributes for them, and `import
    scipy.linalg.cython_blas` or `from scipy.linalg import cython_blas` reach them. Where
    SciPy's files are not where this expects them, nothing is loaded and jaxlib imports
    them itself."""
    import importlib.machinery
    import importlib.util

    try:
        scipy_spec = importlib.util.find_spec("scipy")
    except (ImportError, ValueError):
        return
    if scipy_spec is None or scipy_spec.origin is None:
        return
    folder = Path(scipy_spec.origin).parent / "linalg"
    for name in ("cython_blas", "cython_lapack"):
        full = f"scipy.linalg.{name}"
        if full in sys.modules:
            continue
        files = [folder / f"{name}{s}" for s in importlib.machinery.EXTENSION_SUFFIXES]
        file = next((f for f in files if f.is_file()), None)
        if file is None:
            return
        spec = importlib.util.spec_from_file_location(full, file)
        module = importlib.util.module_from_spec(spec)
        sys.modules[full] = module
        try:
            spec.loader.exec_module(module)
        except Exception:  # noqa: BLE001 - not loadable here: left to jaxlib's own import
            del sys.modules[full]
            return


_LAPACK_LOCK = threading.Lock()  # `_loads_safely`'s first calls, one thread at a time


@functools.cache
def _loads_safely() -> bool:
    """A program loaded without being lowered in this process finds its LAPACK calls (the
    tridiagonal solve) only once jaxlib's LAPACK table is initialised, which lowering
    otherwise does; without it the call crashes the process. Only the CPU backend is
    known to load safely (the one the store has been run on): elsewhere nothing is
    loaded, and every process compiles as it would without the store."""
    if jax.devices()[0].platform != "cpu":
        return False
    try:
        from jaxlib import lapack

        with _LAPACK_LOCK:  # (functools.cache does not keep two threads from both running)
            _scipy_lapack_modules()
            lapack._lapack.initialize()
    except (ImportError, AttributeError):
        return False
    return True


class ExecutableStore:
    """Compiled programs kept in `directory` between processes, found without tracing.

    JAX's persistent compilation cache skips compiling, but every process still traces and
    lowers a program to find its cache entry (~1 s for a run of Tsing Shan on the 2-core
    development machine). A stored program is keyed by what it is compiled from without
    tracing it: the package's source and JAX's version (`_environment`), the function's
    name, the static part of its arguments (their exact repr) and the shapes and dtypes of
    their arrays. A key whose static part holds an object without a stable repr (one
    printed with its address) is not stored. A file that cannot be read is removed and
    compiled again; a program is written whole or not at all. CPU only (`_loads_safely`):
    on another backend the program runs as it is. `quick_compile`: compiled with
    QUICK_COMPILE (less what `XLA_FLAGS` already sets: `_beyond_xla_flags`), for programs
    whose compiling costs more than their calls."""

    def __init__(self, directory, quick_compile: bool = False):
        self.directory = Path(directory)
        self.options = _beyond_xla_flags(QUICK_COMPILE) if quick_compile else {}
        self._programs: dict[str, tuple | Future] = {}
        self._lock = threading.Lock()
        self._pool = None

    def _key(self, fn, static, dyn_def, arrays, key) -> str | None:
        static_leaves, static_def = jax.tree.flatten(static)
        text = repr((fn.__module__, fn.__qualname__, str(static_def),
                     [repr(a) for a in static_leaves], str(dyn_def),
                     [(a.shape, str(a.dtype), bool(getattr(a, "weak_type", False)))
                      for a in arrays], key, sorted(self.options.items())))
        if " at 0x" in text:
            return None
        return hashlib.sha256(f"{_environment()}\n{text}".encode()).hexdigest()

    def _entry(self, program, args, key):
        """(digest, the function, the static part, its treedef, the arrays) of a call, or
        None where the store does not keep it (inside a trace, off the CPU, no stable key).
        An array may be a `jax.ShapeDtypeStruct` (`prepare`)."""
        fn = program.__wrapped__
        dyn, static = eqx.partition(args, _is_array)
        arrays, dyn_def = jax.tree.flatten(dyn)
        if any(isinstance(a, jax.core.Tracer) for a in arrays) or not _loads_safely():
            return None
        digest = self._key(fn, static, dyn_def, arrays, key)
        return None if digest is None else (digest, fn, static, dyn_def, arrays)

    def _get(self, digest, fn, static, dyn_def, arrays):
        """The (compiled, skeleton) pair: kept, being prepared or compiled by another thread
        (waited for), or loaded or compiled here. A program is loaded or compiled once
        however many threads ask for it at a time (the chains of a sampler, a program
        prepared ahead and then called)."""
        with self._lock:
            entry = self._programs.get(digest)
            mine = entry is None
            if mine:  # the others wait on this thread's result
                entry = self._programs[digest] = Future()
        if not mine:
            return entry.result() if isinstance(entry, Future) else entry
        try:
            result = self._load_or_compile(digest, fn, static, dyn_def, arrays)
        except BaseException as e:
            with self._lock:
                del self._programs[digest]
            entry.set_exception(e)
            raise
        with self._lock:
            self._programs[digest] = result
        entry.set_result(result)
        return result

    def call(self, program, *args, key=()):
        """`program(*args)` (`program` a `jax.jit` or `equinox.filter_jit` function, which
        runs as it is inside a trace); `key`, anything else the program depends on (a
        closure's data), as a repr."""
        entry = self._entry(program, args, key)
        if entry is None:
            return program(*args)
        compiled, skeleton = self._get(*entry)
        return _fill(skeleton, compiled(*entry[4]))

    def holds(self, program, *args, key=()) -> bool:
        """Whether the program for these arguments is kept here, in memory or on disk."""
        entry = self._entry(program, args, key)
        if entry is None:
            return False
        with self._lock:
            if entry[0] in self._programs:
                return True
        return (self.directory / f"{entry[0]}.bin").exists()

    def prepare(self, program, *args, key=()) -> None:
        """Load or compile the program of `call(program, *args)` in a background thread
        (`args` may hold `jax.ShapeDtypeStruct`s for its arrays), so that it overlaps
        other work; a `call` with such arguments waits for it. XLA compiles without
        Python's lock, so on two cores two programs compile side by side."""
        entry = self._entry(program, args, key)
        if entry is None:
            return
        with self._lock:
            if entry[0] in self._programs:
                return
            if self._pool is None:
                self._pool = ThreadPoolExecutor(max_workers=2, thread_name_prefix="jaxflow")
            self._programs[entry[0]] = self._pool.submit(self._load_or_compile, *entry)

    def ready(self, program, *args, key=()) -> None:
        """Load or compile the program of `call(program, *args)` now (`args` may hold
        `jax.ShapeDtypeStruct`s), so that the calls after it only run it."""
        entry = self._entry(program, args, key)
        if entry is not None:
            self._get(*entry)

    def _load_or_compile(self, digest, fn, static, dyn_def, arrays):
        return self._load(digest) or self._compile(fn, static, dyn_def, arrays, digest)

    def _load(self, digest):
        file = self.directory / f"{digest}.bin"
        if not file.exists():
            return None
        try:
            payload, in_tree, out_tree, skeleton = pickle.loads(file.read_bytes())
            return serialize_executable.deserialize_and_load(payload, in_tree, out_tree), skeleton
        except Exception:  # noqa: BLE001 - a stale or damaged file: compiled again
            try:
                file.unlink(missing_ok=True)
            except OSError:  # a read-only store: left as it is
                pass
            return None

    def _compile(self, fn, static, dyn_def, arrays, digest):
        skeletons = []

        def flat(*leaves):
            out, skeleton = _split_arrays(fn(*eqx.combine(jax.tree.unflatten(dyn_def, leaves),
                                                          static)))
            skeletons.append(skeleton)
            return out

        # Named by its key and this store's folder, so that JAX's persistent cache holds it
        # only if this store compiled it before; a program loaded from that cache is used
        # but not stored (its re-serialised form is incomplete: it fails to run with
        # "Function ... not found", jax 0.10.2 on CPU).
        name = hashlib.sha256(f"{digest} {self.directory.resolve()}".encode()).hexdigest()
        flat.__name__ = flat.__qualname__ = f"{fn.__name__}_{name[:16]}"
        hits = _persistent_cache_hits()
        compiled = compile_lowered(jax.jit(flat).lower(*arrays), self.options)
        if _persistent_cache_hits() > hits:
            return compiled, skeletons[0]
        try:
            blob = pickle.dumps((*serialize_executable.serialize(compiled), skeletons[0]))
        except (ValueError, pickle.PicklingError, NotImplementedError, TypeError):
            return compiled, skeletons[0]  # not storable: compiled again by the next process
        self._write(blob, self.directory / f"{digest}.bin")
        return compiled, skeletons[0]

    def _write(self, blob: bytes, target: Path) -> None:
        tmp = None
        try:
            self.directory.mkdir(parents=True, exist_ok=True)
            fd, tmp = tempfile.mkstemp(dir=self.directory, suffix=".part")
            with os.fdopen(fd, "wb") as fh:
                fh.write(blob)
            os.replace(tmp, target)
        except OSError:  # a read-only or full disk: the program is not kept
            if tmp is not None and os.path.exists(tmp):
                os.remove(tmp)
