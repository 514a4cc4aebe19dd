"""A cache of reflections: same reflector, same inputs, same answer -- in memory and in a JSON-lines file."""

from __future__ import annotations

import json
import os
import threading
from collections import OrderedDict

from ..durability import fsync_dir, fsync_file
from .base import Reflection, make_cache_key

__all__ = ["ReflectionCache"]


class ReflectionCache:
    """Cache of reflections: same reflector fingerprint and step input, same answer.

    Args:
        path: optional JSON-lines file. Existing entries are loaded at construction (a truncated
            last line, e.g. from a crash, is skipped); every new entry is appended as one line
            with a single ``write`` on a file opened in append mode, then flushed, so concurrent
            appenders never interleave within a line and an interrupted run loses at most the entry
            being written.
        fsync: also ``os.fsync`` after every entry (slower; survives power loss).
        max_entries: keep at most this many entries in memory, forgetting the least recently used
            (the file keeps them all; on load the most recent ones are kept). ``None``: no bound.
            A long run's memory then stays flat while a resumed iteration still finds its own.

    Keys are sha256 hex digests from :meth:`make_key`; values are :class:`Reflection`. Only
    successful reflections (``error is None``) are stored by :meth:`Reflector.reflect`.
    """

    def __init__(self, path: str | os.PathLike | None = None, fsync: bool = False, max_entries: int | None = None):
        if max_entries is not None and max_entries < 1:
            raise ValueError(f"max_entries must be >= 1 or None, got {max_entries}")
        self.path = None if path is None else os.fspath(path)
        self.fsync = bool(fsync)
        self.max_entries = max_entries
        self._data: OrderedDict[str, Reflection] = OrderedDict()
        self._lock = threading.Lock()
        self.hits = 0
        self.misses = 0
        if self.path is not None and os.path.exists(self.path):
            self._load()

    @staticmethod
    def make_key(fingerprint: str, step_input: str, sample: int | None = None) -> str:
        """sha256 of ``(fingerprint, step_input, sample)`` (:func:`~ricol_trl.reflectors.base.make_cache_key`)."""
        return make_cache_key(fingerprint, step_input, sample)

    def _load(self) -> None:
        with open(self.path, "rb") as handle:
            size = handle.seek(0, os.SEEK_END)
            if size:
                handle.seek(size - 1)
            ends_cleanly = size == 0 or handle.read(1) == b"\n"
        if not ends_cleanly:   # an interrupted write: start the next entry on a line of its own
            with open(self.path, "ab") as handle:
                handle.write(b"\n")
        with open(self.path, "r", encoding="utf-8", errors="replace") as handle:
            for line in handle:
                line = line.strip()
                if not line:
                    continue
                try:
                    entry = json.loads(line)
                    self._remember(entry["key"], Reflection.from_dict(entry["reflection"]))
                except (ValueError, KeyError, TypeError):
                    continue  # a partial line from an interrupted write

    def _remember(self, key: str, reflection: Reflection) -> None:
        self._data[key] = reflection
        self._data.move_to_end(key)
        if self.max_entries is not None:
            while len(self._data) > self.max_entries:
                self._data.popitem(last=False)

    def get(self, key: str) -> Reflection | None:
        """The cached reflection for ``key``, or ``None`` (counts hits and misses)."""
        with self._lock:
            hit = self._data.get(key)
            if hit is None:
                self.misses += 1
                return None
            self._data.move_to_end(key)
            self.hits += 1
            return Reflection.from_dict(hit.to_dict())  # a copy: callers may mutate theirs

    def put(self, key: str, reflection: Reflection) -> None:
        """Store ``reflection`` under ``key`` (and append it to the file, if any)."""
        with self._lock:
            self._remember(key, Reflection.from_dict(reflection.to_dict()))
            if self.path is None:
                return
            line = json.dumps({"key": key, "reflection": reflection.to_dict()}, ensure_ascii=False) + "\n"
            directory = os.path.dirname(os.path.abspath(self.path))
            os.makedirs(directory, exist_ok=True)
            fd = os.open(self.path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
            try:
                os.write(fd, line.encode("utf-8"))
                if self.fsync:
                    os.fsync(fd)
            finally:
                os.close(fd)

    def sync(self) -> None:
        """Make every entry appended so far durable (``fsync`` of the file and its folder): one
        call per batch of entries costs what ``fsync=True`` costs per entry."""
        with self._lock:
            if self.path is not None and os.path.exists(self.path):
                fsync_file(self.path)
                fsync_dir(os.path.dirname(os.path.abspath(self.path)))

    def __contains__(self, key: str) -> bool:
        return key in self._data

    def __len__(self) -> int:
        return len(self._data)

    def clear(self) -> None:
        """Forget the in-memory entries (the file, if any, is left alone)."""
        with self._lock:
            self._data.clear()

    def __repr__(self) -> str:
        return f"ReflectionCache(path={self.path!r}, entries={len(self._data)})"
