"""Where the command line keeps compiled XLA programs between runs.

A closed-loop sweep compiles its loop, recognizer and risk tables afresh in every process, and on
a 2-core CPU that is tens of seconds per command, often more than the trials themselves. The
``jaxrisk`` command line therefore turns on JAX's persistent compilation cache: a later command
that compiles the same programs (same config shapes, same JAX) loads them instead. Numbers do not
depend on it: a loaded program is the one that was compiled.

``JAXRISK_COMPILE_CACHE`` chooses the directory (``off`` disables the cache); the default is
``$XDG_CACHE_HOME/jaxrisk/xla`` (``~/.cache/jaxrisk/xla``). A ``JAX_COMPILATION_CACHE_DIR``
already set is left to JAX. Library users who import jaxrisk are not affected; they configure
JAX themselves.

Every program is written, however fast it compiled: a reproduction compiles about 650 small
host-side operations besides its large programs, and loading them is about four times faster
than compiling them again (a warm ``reproduce --quick --trials 20``: 186 s with only programs
over 0.5 s kept, 143 s with all). JAX's own size limit is not used: it scans the whole directory
on every write, which made a run that writes a thousand entries take twice as long. Instead
:func:`trim` keeps the directory under ``MAX_BYTES`` once per process, when the cache is turned
on, removing the entries read or written longest ago first (a run may exceed it by what it writes).
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

ENV = "JAXRISK_COMPILE_CACHE"
OFF = ("off", "0", "none", "false")
MAX_BYTES = 2 << 30
MIN_COMPILE_S = 0.0
"""Programs that compile faster than this are not written (JAX's default is 1 s; see above)."""
SUFFIX = "-cache"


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
    trim(path, MAX_BYTES)
    # max size -1: JAX keeps no access times and evicts nothing (``trim`` does that instead).
    settings = {"jax_compilation_cache_dir": str(path), "jax_compilation_cache_max_size": -1,
                "jax_persistent_cache_min_compile_time_secs": MIN_COMPILE_S}
    environ.update({name.upper(): str(value) for name, value in settings.items()})
    if "jax" in sys.modules:  # JAX reads those at import; one imported already takes them here
        import jax

        for name, value in settings.items():
            jax.config.update(name, value)
    return path


def trim(path, max_bytes: int) -> int:
    """Remove the compiled programs of ``path`` used longest ago (the later of a file's access
    and modification times) until the rest hold at most ``max_bytes``; returns how many were
    removed. Entries another process removes meanwhile are skipped."""
    path = Path(path)
    if not path.is_dir():
        return 0
    entries = []
    for p in path.glob(f"*{SUFFIX}"):
        try:
            st = p.stat()
        except FileNotFoundError:
            continue
        entries.append((max(st.st_atime, st.st_mtime), st.st_size, p))
    total = sum(size for _, size, _ in entries)
    removed = 0
    for _, size, p in sorted(entries, key=lambda e: e[0]):
        if total <= max_bytes:
            break
        # An older JAX-evicted cache also kept one access-time file per entry.
        for f in (p, p.with_name(p.name[: -len(SUFFIX)] + "-atime")):
            f.unlink(missing_ok=True)
        total -= size
        removed += 1
    return removed


def describe(path) -> dict:
    """What ``settings.json`` records of the cache directory ``path`` (None: off): where it is and
    how many compiled programs it holds (0: a run starting now compiles everything)."""
    if path is None:
        return {"dir": None, "entries": None}
    path = Path(path)
    entries = sum(1 for p in path.iterdir() if p.name.endswith(SUFFIX)) if path.is_dir() else 0
    return {"dir": str(path), "entries": entries}
