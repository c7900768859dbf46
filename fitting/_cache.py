"""Caches on disk, on by default for fits, so a second `difflight fit` of a similar scene
neither compiles nor traces its programs again:

- JAX's persistent compilation cache (the compiled code), and
- `Program`: the traced programs themselves (`jax.export`), keyed by everything tracing
  depends on, so a later process skips tracing and lowering (0.4 s for the solve alone).

Where: `$DIFFLIGHT_CACHE` if set (`off` turns both off), else `$XDG_CACHE_HOME/difflight/jax`,
else `~/.cache/difflight/jax`; the traced programs in its `programs` folder. A process that
configured its own compilation cache (`jax_compilation_cache_dir`) keeps it.
"""

import functools
import hashlib
import importlib
import os
import pickle
import weakref
from pathlib import Path

import equinox as eqx
import jax
import jaxlib
import lineax
import optimistix

import difflight


OFF = ("off", "0", "false", "no", "")


def cache_dir() -> Path | None:
    """The folder the compilation cache uses, or `None` when it is turned off."""
    value = os.environ.get("DIFFLIGHT_CACHE")
    if value is not None:
        return None if value.strip().lower() in OFF else Path(value).expanduser()
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base) / "difflight" / "jax"


def use_compilation_cache() -> Path | None:
    """Turn the persistent compilation cache on (see the module docstring), once per process.

    Every program is kept, however quick its compile: a fit is many small programs, and
    jax's default (keep only those that took over a second) would keep almost none.

    **Returns:** the cache folder in use, or `None`.
    """
    global _programs
    configured = jax.config.jax_compilation_cache_dir
    if configured:
        _programs = Path(configured) / "programs"
        return Path(configured)
    path = cache_dir()
    if path is None:
        return None
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError:  # a read-only home: fit without the cache rather than fail
        return None
    jax.config.update("jax_compilation_cache_dir", str(path))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    _programs = path / "programs"
    return path


# Where `Program` keeps traced programs: set by `use_compilation_cache` (an exported program
# is only worth loading when its compiled code comes from the compilation cache too).
_programs: Path | None = None
# What else decides a trace: jax's numerics switches.
_CONFIG = ("jax_enable_x64", "jax_numpy_rank_promotion", "jax_numpy_dtype_promotion",
           "jax_default_matmul_precision")


@functools.cache
def _fingerprint() -> str:
    """The code that traces: difflight's and fitting's source, and the libraries' versions."""
    digest = hashlib.sha256()
    for folder in (Path(difflight.__file__).parent, Path(__file__).parent):
        for path in sorted(folder.rglob("*.py")):  # subpackages (`fitting._texels`) too
            digest.update(path.relative_to(folder).as_posix().encode() + path.read_bytes())
    versions = (jax.__version__, jaxlib.__version__, eqx.__version__, optimistix.__version__,
                lineax.__version__, jax.default_backend(), jax.devices()[0].device_kind)
    digest.update(repr(versions).encode())
    return digest.hexdigest()


def _static_repr(x) -> str | None:
    """A text that names a static (non-array) argument across processes, or `None` when
    there is none (a lambda, a local function, an object known only by its address)."""
    if callable(x) and not isinstance(x, type) and hasattr(x, "__qualname__"):
        name = x.__qualname__
        return None if "<" in name else f"{x.__module__}.{name}"
    text = repr(x)
    return None if " at 0x" in text else text


def _array_repr(x) -> str | None:
    """Shape, dtype and weak type of an array argument; `None` for a tracer (a program
    called inside another one's trace is part of that one) or an array spread over several
    devices (`fit(devices=...)`: shardings are left to jax's own tracing)."""
    if isinstance(x, jax.core.Tracer):
        return None
    sharding = getattr(x, "sharding", None)
    if sharding is not None and len(sharding.device_set) > 1:
        return None
    return f"{x.dtype}{list(x.shape)}{'w' if getattr(x, 'weak_type', False) else ''}"


def _key(fn, treedef, leaves) -> str | None:
    parts = [_fingerprint(), f"{fn.__module__}.{fn.__qualname__}", str(treedef)]
    parts += [repr(getattr(jax.config, name)) for name in _CONFIG]
    for leaf in leaves:
        parts.append(_array_repr(leaf) if eqx.is_array(leaf) else _static_repr(leaf))
    if any(part is None or " at 0x" in part for part in parts):
        return None
    return hashlib.sha256("\n".join(parts).encode()).hexdigest()


# The output's tree structure is pickled with the program. An equinox Module's structure holds
# equinox's `MISSING` sentinel, which its unflattening tests by identity: it is pickled by
# reference, so the loaded structure holds the loading process's own.
_MISSING_ID = "equinox-missing"


class _Pickler(pickle.Pickler):
    def persistent_id(self, obj):
        kind = type(obj)
        if kind.__name__ == "_Missing" and kind.__module__.startswith("equinox."):
            return f"{_MISSING_ID}:{kind.__module__}"
        return None


class _Unpickler(pickle.Unpickler):
    def persistent_load(self, pid):
        kind, _, module = pid.partition(":")
        if kind != _MISSING_ID:
            raise pickle.UnpicklingError(f"unknown reference {pid!r}")
        return importlib.import_module(module).MISSING


# Each compiled kernel keeps its code in memory mappings of its own (three per kernel on
# XLA's CPU backend), and a process past the kernel's `vm.max_map_count` (65530 by default)
# aborts in its next compilation, without a message (a test worker did, at the end of a
# suite that compiles thousands of programs). A fit that starts with more than this many
# mappings first drops every compiled program (`bound_compiled_code`).
MAX_MAPPINGS = 40_000


def bound_compiled_code(limit: int = MAX_MAPPINGS) -> bool:
    """Drop jax's compiled programs, and `Program`s' own, where this process holds more
    than `limit` memory mappings (they compile again where needed). **Returns:** whether
    it did."""
    try:
        with open("/proc/self/maps") as maps:
            count = sum(1 for _ in maps)
    except OSError:  # not Linux
        return False
    if count <= limit:
        return False
    jax.clear_caches()
    for program in Program.instances:
        program._compiled.clear()
    return True


class Program:
    """`fn` compiled as `equinox.filter_jit` compiles it (arrays traced, everything else
    static), its traced program kept on disk while the compilation cache is on: a later
    process with the same key (the code, the static arguments, the arrays' shapes and
    dtypes, jax's numerics switches) loads it instead of tracing `fn` again, and its
    compiled code from the compilation cache. Arguments with no name across processes (a
    lambda, a callback object) or spread over devices compile as `filter_jit` does."""

    instances: "weakref.WeakSet[Program]" = weakref.WeakSet()

    def __init__(self, fn):
        self.fn = fn
        self._jit = eqx.filter_jit(fn)
        self._compiled = {}
        Program.instances.add(self)

    def _cached(self, args):
        """The compiled program for `args` through the disk cache, or `None` where it does
        not apply (the cache off, or an argument without a name across processes)."""
        leaves, treedef = jax.tree.flatten(args)
        key = None if _programs is None else _key(self.fn, treedef, leaves)
        if key is None:
            return None
        if key not in self._compiled:
            arrays = [leaf for leaf in leaves if eqx.is_array(leaf)]
            loaded = self._load_or_export(key, treedef, leaves)
            self._compiled[key] = loaded and (
                jax.jit(loaded[0].call).lower(*arrays).compile(), loaded[1])
        if self._compiled[key] is None:
            return None
        compiled, out_tree = self._compiled[key]

        def run(*args):
            arrays = [leaf for leaf in jax.tree.leaves(args) if eqx.is_array(leaf)]
            return jax.tree.unflatten(out_tree, compiled(*arrays))

        return run

    def compile(self, *args):
        """**Returns:** a callable of `args` (the same shapes and statics) that runs `fn`."""
        return self._cached(args) or self._jit.lower(*args).compile()

    def __call__(self, *args):
        run = self._cached(args)
        return self._jit(*args) if run is None else run(*args)

    def _load_or_export(self, key: str, treedef, leaves):
        """`(exported program, output tree)` from disk, or traced and written there; `None`
        for a program `jax.export` cannot hold."""
        path = _programs / f"{key}.bin"
        try:
            with path.open("rb") as file:
                out_tree, blob = _Unpickler(file).load()
            return jax.export.deserialize(bytearray(blob)), out_tree
        except (OSError, pickle.UnpicklingError, ValueError, TypeError, EOFError,
                AttributeError, ImportError):
            pass  # not there yet, or unreadable: trace it (again)
        is_array = [eqx.is_array(leaf) for leaf in leaves]
        statics = [leaf for leaf, a in zip(leaves, is_array) if not a]
        out_trees = []

        def flat(*arrays):
            arrays, rest = iter(arrays), iter(statics)
            args = jax.tree.unflatten(treedef, [next(arrays) if a else next(rest)
                                                for a in is_array])
            outputs, out_tree = jax.tree.flatten(self.fn(*args))
            out_trees.append(out_tree)
            return outputs

        # jax checks that an exported program's custom calls (LAPACK's) are stable across
        # jaxlib versions; the key holds the exact versions, so every custom call may stay.
        try:
            exported = jax.export.export(jax.jit(flat), disabled_checks=[
                jax.export.DisabledSafetyCheck.custom_call("ALL")])(
                *[leaf for leaf, a in zip(leaves, is_array) if a])
        except (ValueError, NotImplementedError):  # what export cannot hold (a callback)
            return None
        try:
            _programs.mkdir(parents=True, exist_ok=True)
            tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
            with tmp.open("wb") as file:
                _Pickler(file).dump((out_trees[-1], bytes(exported.serialize())))
            os.replace(tmp, path)
        except OSError:  # a full or read-only disk: fit without keeping it
            pass
        return exported, out_trees[-1]
