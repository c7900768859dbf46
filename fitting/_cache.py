"""JAX's persistent compilation cache, on by default for fits: a second `difflight fit` of a
similar scene loads its compiled programs from disk instead of compiling them again.

Where: `$DIFFLIGHT_CACHE` if set (`off` turns the cache off), else
`$XDG_CACHE_HOME/difflight/jax`, else `~/.cache/difflight/jax`. A process that configured its
own cache (`jax_compilation_cache_dir`) keeps it.
"""

import os
from pathlib import Path

import jax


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
    configured = jax.config.jax_compilation_cache_dir
    if configured:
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
    return path
