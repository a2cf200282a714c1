"""Where the command line keeps compiled XLA programs between runs.

A closed-loop sweep compiles its loop, recognizer and risk tables afresh in every process, and on
a 2-core CPU that is tens of seconds per command, often more than the trials themselves. The
``jaxrisk`` command line therefore turns on JAX's persistent compilation cache: a later command
that compiles the same programs (same config shapes, same JAX) loads them instead. Numbers do not
depend on it: a loaded program is the one that was compiled.

``JAXRISK_COMPILE_CACHE`` chooses the directory (``off`` disables the cache); the default is
``$XDG_CACHE_HOME/jaxrisk/xla`` (``~/.cache/jaxrisk/xla``), kept under ``MAX_BYTES`` by JAX's
least-recently-used eviction. A ``JAX_COMPILATION_CACHE_DIR`` already set is left to JAX.
Library users who import jaxrisk are not affected; they configure JAX themselves.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

ENV = "JAXRISK_COMPILE_CACHE"
OFF = ("off", "0", "none", "false")
MAX_BYTES = 2 << 30
MIN_COMPILE_S = 0.5
"""Programs that compile faster than this are not written (JAX's default is 1 s; the loop's
pieces that take 0.5-1 s are many)."""


def cache_dir(environ=None) -> Path | None:
    """The directory ``environ`` (default ``os.environ``) asks for; None when it is off."""
    environ = os.environ if environ is None else environ
    value = environ.get(ENV, "").strip()
    if value.lower() in OFF:
        return None
    if value:
        return Path(value).expanduser()
    base = environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base) / "jaxrisk" / "xla"


def enable(environ=None) -> Path | None:
    """Turn the cache on for this process and the processes it starts (sweep workers, Ray
    actors). Returns the directory in use (JAX's own setting if one was given), or None."""
    environ = os.environ if environ is None else environ
    if environ.get("JAX_COMPILATION_CACHE_DIR"):
        return Path(environ["JAX_COMPILATION_CACHE_DIR"])
    path = cache_dir(environ)
    if path is None:
        return None
    environ.update(JAX_COMPILATION_CACHE_DIR=str(path), JAX_COMPILATION_CACHE_MAX_SIZE=str(MAX_BYTES),
                   JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS=str(MIN_COMPILE_S))
    if "jax" in sys.modules:  # JAX reads those at import; one imported already takes them here
        import jax

        jax.config.update("jax_compilation_cache_dir", str(path))
        jax.config.update("jax_compilation_cache_max_size", MAX_BYTES)
        jax.config.update("jax_persistent_cache_min_compile_time_secs", MIN_COMPILE_S)
    return path


def describe(path) -> dict:
    """What ``settings.json`` records of the cache directory ``path`` (None: off): where it is and
    how many compiled programs it holds (0: a run starting now compiles everything)."""
    if path is None:
        return {"dir": None, "entries": None}
    path = Path(path)
    entries = sum(1 for p in path.iterdir() if p.name.endswith("-cache")) if path.is_dir() else 0
    return {"dir": str(path), "entries": entries}
