"""Host-side search in worker processes (``ClosedLoop(search_workers=N)``; the closed loop's default
is its own process, since the vehicle problem's RAO* is compiled, ``planner.compiled``).

A pure-Python search (the exact solver) would serialise on the interpreter lock in threads; these are
separate interpreters (``python -m jaxrisk.planner.workers``) that read pickled calls
``(function, args)`` on stdin and answer ``(ok, result or traceback)`` on stdout, one call
at a time. They are plain subprocesses rather than a ``multiprocessing`` pool so that the
calling program needs no ``if __name__ == "__main__"`` guard and the parent's JAX threads are
never forked. A worker exits when its stdin closes (at the parent's exit, or ``close``).
"""

from __future__ import annotations

import atexit
import os
import pickle
import queue
import struct
import subprocess
import sys
import traceback
from concurrent.futures import Future, ThreadPoolExecutor

_HEADER = struct.Struct("<Q")


def _send(stream, obj) -> None:
    data = pickle.dumps(obj, protocol=pickle.HIGHEST_PROTOCOL)
    stream.write(_HEADER.pack(len(data)))
    stream.write(data)
    stream.flush()


def _receive(stream):
    header = stream.read(_HEADER.size)
    if len(header) < _HEADER.size:
        raise EOFError("search worker closed its pipe")
    (size,) = _HEADER.unpack(header)
    return pickle.loads(stream.read(size))


class WorkerPool:
    """``submit(fn, *args) -> Future`` run in one of ``size`` worker processes; ``fn`` must be
    importable (a module-level function) and its arguments and result picklable."""

    def __init__(self, size: int):
        if size < 1:
            raise ValueError(f"a worker pool needs at least one process, got {size}")
        self._idle = queue.SimpleQueue()
        self._procs = []
        # The workers see the caller's import path, so that an uninstalled checkout works too.
        env = dict(os.environ, PYTHONPATH=os.pathsep.join(p for p in sys.path if p))
        for _ in range(size):
            proc = subprocess.Popen([sys.executable, "-m", __name__], stdin=subprocess.PIPE,
                                    stdout=subprocess.PIPE, env=env)
            self._procs.append(proc)
            self._idle.put(proc)
        # One thread per process does its blocking pipe I/O (which releases the GIL).
        self._threads = ThreadPoolExecutor(max_workers=size)

    def _call(self, fn, args):
        proc = self._idle.get()
        try:
            _send(proc.stdin, (fn, args))
            ok, value = _receive(proc.stdout)
        finally:
            self._idle.put(proc)
        if not ok:
            raise RuntimeError(f"search worker failed:\n{value}")
        return value

    def submit(self, fn, *args) -> Future:
        return self._threads.submit(self._call, fn, args)

    def close(self) -> None:
        self._threads.shutdown(wait=True)
        for proc in self._procs:
            if proc.poll() is None:
                proc.stdin.close()
                proc.wait(timeout=10)


_POOLS: dict[int, WorkerPool] = {}


def worker_pool(size: int) -> WorkerPool:
    """The process-wide pool of ``size`` workers, started on first use (about a second: each
    worker imports the package) and closed at exit."""
    pool = _POOLS.get(size)
    if pool is None:
        pool = _POOLS[size] = WorkerPool(size)
        atexit.register(pool.close)
    return pool


def _serve(stdin, stdout) -> None:
    while True:
        try:
            fn, args = _receive(stdin)
        except EOFError:
            return
        try:
            reply = (True, fn(*args))
        except Exception:  # reported to the caller, which raises it
            reply = (False, traceback.format_exc())
        _send(stdout, reply)


if __name__ == "__main__":
    # The protocol owns stdout; anything the called code prints goes to stderr.
    out, sys.stdout = sys.stdout.buffer, sys.stderr
    _serve(sys.stdin.buffer, out)
