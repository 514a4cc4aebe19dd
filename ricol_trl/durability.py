"""Saves that survive power loss: fsync files and folders around every rename a resume relies on.

A rename makes a save atomic against a *kill* (the new name points at the whole folder or at
nothing), but not against a *power loss*: the kernel may persist the rename before the data of the
files it names, so a machine that comes back can hold a renamed folder of empty files. POSIX's
rule is that data is durable once ``fsync`` on the file returns, and a directory entry (a new
name, a rename, a deletion) once ``fsync`` on the directory holding it returns. The helpers here
apply that rule in the order that makes a save all-or-nothing across a power loss too:

1. write everything under a temporary name;
2. :func:`fsync_tree`: every file, then every folder bottom-up (a new folder's entries are only
   durable once the folder itself is synced);
3. ``os.replace`` to the final name;
4. fsync the folder that holds the final name (and its parent, which may be new as well).

The trainer saves this way its iteration rows, metrics, checkpoints and, once per iteration, the
reflection cache.
"""

from __future__ import annotations

import os
from pathlib import Path

__all__ = ["fsync_file", "fsync_dir", "fsync_tree", "durable_replace", "write_text_durably"]


def fsync_file(path: str | os.PathLike) -> None:
    """Make the data of the file at ``path`` durable (``fsync``)."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def fsync_dir(path: str | os.PathLike) -> None:
    """Make the entries of the folder at ``path`` (names created, renamed or removed in it)
    durable. A no-op where folders cannot be opened (Windows)."""
    try:
        fd = os.open(path, os.O_RDONLY | getattr(os, "O_DIRECTORY", 0))
    except (IsADirectoryError, PermissionError):   # Windows: no handle on a folder
        return
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def fsync_tree(root: str | os.PathLike, last: str | None = None) -> None:
    """fsync every file under ``root``, then every folder bottom-up, ``root`` itself last.

    ``last`` names a file of ``root`` (e.g. a checkpoint's ``trainer_state.json``) to sync after
    all the others, so that when it is durable everything else is."""
    root = Path(root)
    folders = []
    for folder, _, files in os.walk(root, topdown=False):
        for name in sorted(files):
            if not (last is not None and Path(folder) == root and name == last):
                fsync_file(os.path.join(folder, name))
        folders.append(folder)
    if last is not None and (root / last).is_file():
        fsync_file(root / last)
    for folder in folders:   # bottom-up: os.walk(topdown=False) lists children before parents
        fsync_dir(folder)


def durable_replace(source: str | os.PathLike, target: str | os.PathLike, durable: bool = True) -> None:
    """Rename the finished file or folder ``source`` to ``target`` so that after a power loss
    ``target`` is either absent (or its old version) or complete: ``source`` is synced first,
    the folders holding ``target`` after. ``durable=False``: the rename alone (whole or absent
    after a kill only)."""
    source, target = Path(source), Path(target)
    if durable:
        if source.is_dir():
            fsync_tree(source)
        else:
            fsync_file(source)
    os.replace(source, target)
    if durable:
        fsync_dir(target.parent)
        fsync_dir(target.parent.parent)   # the holding folder may itself be new (the first save)


def write_text_durably(path: str | os.PathLike, text: str, durable: bool = True) -> None:
    """Replace the file at ``path`` with ``text`` (UTF-8) through a temporary file: the old
    content or the new, never a mix, across a kill or (``durable``) a power loss."""
    path = Path(path)
    temporary = path.with_name(path.name + ".tmp")
    with open(temporary, "w", encoding="utf-8") as handle:
        handle.write(text)
        if durable:
            handle.flush()
            os.fsync(handle.fileno())
    os.replace(temporary, path)
    if durable:
        fsync_dir(path.parent)
