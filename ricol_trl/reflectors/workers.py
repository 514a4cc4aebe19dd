"""Where a reflector call runs when it has a time limit, so a hung call can be stopped.

:func:`ricol_trl.reflectors.reflect_dataset` with a ``timeout`` runs each chunk's
``reflector.reflect`` through one of two runners:

* :class:`ProcessRunner` -- in a worker process forked from this one (the reflector is inherited,
  not pickled; episodes and answers cross a pipe). A call past its time limit gets its worker
  SIGKILLed, and the next call forks a fresh one, so hung calls never pile up: at most one worker
  lives at a time. The worker reads the parent's reflection cache as it was at the fork and sends
  back the entries it would have added; the parent stores them (so the cache file has one
  writer). For pure-Python reflectors (the scripted experts, user code), on Linux.
* :class:`ThreadRunner` -- in a thread. Python cannot stop a thread, so a call past its time
  limit is abandoned and runs on; at most ``max_abandoned`` abandoned calls may be alive at once in
  the process, and while that many are, a new call fails at once instead of starting another.
  For reflectors that hold a model or an event loop (``HFReflector``, ``OpenAIReflector``:
  ``runs_in_process = False``), which must not be forked, and on platforms without ``fork``.

:func:`make_runner` picks one (``worker="auto"``: the process where the reflector allows it).
"""

from __future__ import annotations

import multiprocessing
import os
import sys
import threading
from concurrent.futures import Future
from typing import Any, Callable

__all__ = ["ProcessRunner", "ThreadRunner", "RemoteReflectorError", "make_runner", "WORKERS", "MAX_ABANDONED_THREADS"]

WORKERS = ("auto", "process", "thread")
#: abandoned (timed-out) thread calls allowed alive at once in a process, over all runners
MAX_ABANDONED_THREADS = 4


class RemoteReflectorError(RuntimeError):
    """A reflector call failed inside its worker process; the message is the worker's error."""


class _CollectingCache:
    """The worker's view of the parent's cache: reads the copy inherited at the fork, collects
    what would be added instead of writing the file."""

    def __init__(self, cache: Any):
        self.cache = cache
        self.added: list[tuple[str, Any]] = []

    def get(self, key: str):
        return None if self.cache is None else self.cache.get(key)

    def put(self, key: str, reflection) -> None:
        self.added.append((key, reflection))


def _serve(reflector, cache, connection) -> None:
    """The worker process: answer ``(chunk, sample)`` requests until ``None`` or a closed pipe."""
    while True:
        try:
            request = connection.recv()
        except (EOFError, OSError):
            return
        if request is None:
            return
        chunk, sample = request
        view = _CollectingCache(cache)
        try:
            answers = reflector.reflect(chunk, sample=sample, cache=view if cache is not None else None)
            connection.send((True, answers, view.added))
        except BaseException as error:  # noqa: BLE001 -- the parent decides; the worker keeps serving
            connection.send((False, f"{type(error).__name__}: {error}", []))


class ProcessRunner:
    """Run ``reflector.reflect`` calls in a forked worker process, killed when a call runs past
    its time limit. Use as a context manager (or call :meth:`close`)."""

    def __init__(self, reflector, cache=None):
        if not hasattr(os, "fork"):
            raise RuntimeError("a worker process needs os.fork (use worker='thread' on this platform)")
        self.reflector = reflector
        self.cache = cache
        self._process = None
        self._connection = None
        self.kills = 0

    def _start(self) -> None:
        context = multiprocessing.get_context("fork")
        parent, child = context.Pipe()
        self._process = context.Process(target=_serve, args=(self.reflector, self.cache, child), daemon=True,
                                        name="ricol-reflector")
        self._process.start()
        child.close()
        self._connection = parent

    def _kill(self) -> None:
        if self._process is not None:
            self._process.kill()
            self._process.join()
            self._process.close()
        if self._connection is not None:
            self._connection.close()
        self._process = self._connection = None

    def __call__(self, chunk, sample: int, timeout: float):
        if self._process is None or not self._process.is_alive():
            self._kill()
            self._start()
        try:
            self._connection.send((chunk, sample))
            ready = self._connection.poll(timeout)
        except (BrokenPipeError, OSError):
            ready = None
        if ready is None:   # the pipe broke: the worker had died
            code = self._process.exitcode
            self._kill()
            raise RemoteReflectorError(f"the reflector's worker process died (exit code {code})")
        if not ready:
            self._kill()
            self.kills += 1
            raise TimeoutError(f"no answer within {timeout:g} s (its worker process was stopped)")
        try:
            ok, value, added = self._connection.recv()
        except (EOFError, OSError):
            code = self._process.exitcode
            self._kill()
            raise RemoteReflectorError(f"the reflector's worker process died (exit code {code})") from None
        if not ok:
            raise RemoteReflectorError(value)
        if self.cache is not None:
            for key, reflection in added:
                self.cache.put(key, reflection)
        return value

    def close(self) -> None:
        if self._connection is not None and self._process is not None and self._process.is_alive():
            try:
                self._connection.send(None)
                self._process.join(timeout=5)
            except (BrokenPipeError, OSError):
                pass
        self._kill()

    def __enter__(self) -> "ProcessRunner":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


_abandoned: list[threading.Thread] = []
_abandoned_lock = threading.Lock()


def abandoned_threads() -> int:
    """How many timed-out thread calls are still running in this process."""
    with _abandoned_lock:
        _abandoned[:] = [t for t in _abandoned if t.is_alive()]
        return len(_abandoned)


class ThreadRunner:
    """Run ``reflector.reflect`` calls in a thread each; a call past its time limit is abandoned
    (at most ``max_abandoned`` alive in the process; past that, calls fail at once)."""

    def __init__(self, reflector, cache=None, max_abandoned: int = MAX_ABANDONED_THREADS):
        self.reflector = reflector
        self.cache = cache
        self.max_abandoned = max_abandoned

    def __call__(self, chunk, sample: int, timeout: float):
        alive = abandoned_threads()
        if alive >= self.max_abandoned:
            raise RuntimeError(f"{alive} earlier reflector calls are still running past their time limit; no new "
                               f"call is started (a reflector that cannot be stopped: run it with worker='process')")
        result: Future = Future()

        def run() -> None:
            try:
                result.set_result(self.reflector.reflect(chunk, sample=sample, cache=self.cache))
            except BaseException as error:  # noqa: BLE001 -- handed to the caller
                result.set_exception(error)

        thread = threading.Thread(target=run, name="ricol-reflector", daemon=True)
        thread.start()
        thread.join(timeout)
        if thread.is_alive():
            with _abandoned_lock:
                _abandoned.append(thread)
            raise TimeoutError(f"no answer within {timeout:g} s (the call runs on in a thread)")
        return result.result()

    def close(self) -> None:
        pass

    def __enter__(self) -> "ThreadRunner":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def make_runner(reflector, cache=None, worker: str = "auto") -> Callable:
    """The runner for ``worker``: ``"process"``, ``"thread"``, or ``"auto"`` (a process on Linux
    for reflectors whose ``runs_in_process`` is true, a thread otherwise)."""
    if worker not in WORKERS:
        raise ValueError(f"worker must be one of {WORKERS}, got {worker!r}")
    if worker == "auto":
        worker = "process" if sys.platform.startswith("linux") and getattr(reflector, "runs_in_process", True) else "thread"
    return ProcessRunner(reflector, cache) if worker == "process" else ThreadRunner(reflector, cache)
