"""A simulated power loss: after it, a folder holds only what was fsynced before it.

On a real machine that loses power, a file's data is guaranteed to have survived only if
``fsync`` on it returned, and a name in a folder (a new file, a rename, a deletion) only if
``fsync`` on that folder returned; anything else may be gone -- a file never synced comes back
empty (ext4's delayed allocation does exactly that), a rename never synced is undone. This module
builds that worst case without pulling a plug, the way crash-consistency checkers of databases do
(record what each sync made durable, then materialise the state a crash would leave):

* :class:`FsyncJournal`, installed in the process under test, wraps ``os.fsync`` and
  ``os.fdatasync``. Every sync of a file under ``root`` records a copy of its bytes; every sync of
  a folder under ``root`` records its entries (name -> inode). What exists under ``root`` when it
  is installed counts as durable. The journal lives outside ``root`` and is written unbuffered,
  so it survives the SIGKILL that stands for the power cut.
* :func:`power_loss_image` replays the journal into a new folder: from ``root``'s last synced
  entries down, each file with the bytes of its last sync (empty if never synced), each folder
  with the entries of its last sync (none if never synced).

Code that forgets one fsync (of a file, or of the folder holding a rename) loses that data in the
image, so a resume from the image shows it.
"""

from __future__ import annotations

import json
import os
import shutil
import stat
from pathlib import Path

__all__ = ["FsyncJournal", "power_loss_image"]


class FsyncJournal:
    """Record what every ``os.fsync`` / ``os.fdatasync`` under ``root`` makes durable, in ``store``."""

    def __init__(self, root: str | os.PathLike, store: str | os.PathLike):
        self.root = os.path.realpath(root)
        self.store = Path(store)
        self.store.mkdir(parents=True, exist_ok=True)
        self._blobs = 0
        self._journal = open(self.store / "journal.jsonl", "ab", buffering=0)
        (self.store / "root.json").write_text(json.dumps({"inode": os.stat(self.root).st_ino}))
        for folder, dirs, files in os.walk(self.root):   # what exists now is durable
            self._record(folder)
            for name in files:
                self._record(os.path.join(folder, name))

    def _inside(self, path: str) -> bool:
        return path == self.root or path.startswith(self.root + os.sep)

    def _record(self, path: str) -> None:
        info = os.stat(path, follow_symlinks=False)
        if stat.S_ISDIR(info.st_mode):
            entries = {}
            for entry in os.scandir(path):
                kind = "dir" if entry.is_dir(follow_symlinks=False) else "file"
                entries[entry.name] = [entry.inode(), kind]
            line = {"kind": "dir", "inode": info.st_ino, "entries": entries}
        elif stat.S_ISREG(info.st_mode):
            self._blobs += 1
            blob = f"blob-{self._blobs:06d}"
            shutil.copyfile(path, self.store / blob)
            line = {"kind": "file", "inode": info.st_ino, "blob": blob}
        else:
            return
        self._journal.write((json.dumps(line) + "\n").encode())

    def install(self) -> None:
        """Wrap ``os.fsync`` and ``os.fdatasync`` in this process (the sync itself still happens)
        until :meth:`uninstall`."""
        self._originals = {}
        for name in ("fsync", "fdatasync"):
            real = getattr(os, name, None)
            if real is None:
                continue
            self._originals[name] = real

            def synced(fd, _real=real):
                _real(fd)
                number = fd if isinstance(fd, int) else fd.fileno()
                path = os.readlink(f"/proc/self/fd/{number}")
                if self._inside(path):
                    self._record(path)

            setattr(os, name, synced)

    def uninstall(self) -> None:
        for name, real in getattr(self, "_originals", {}).items():
            setattr(os, name, real)
        self._originals = {}
        self._journal.close()


def power_loss_image(store: str | os.PathLike, target: str | os.PathLike) -> Path:
    """Write into ``target`` (created) what ``root`` holds after a power loss at the end of the
    journal in ``store``; return ``target``."""
    store, target = Path(store), Path(target)
    files: dict[int, str] = {}
    folders: dict[int, dict] = {}
    with open(store / "journal.jsonl", encoding="utf-8") as handle:
        for line in handle:
            if not line.endswith("\n"):   # the cut came while this line was written: it never counted
                break
            entry = json.loads(line)
            if entry["kind"] == "file":
                files[entry["inode"]] = entry["blob"]
            else:
                folders[entry["inode"]] = entry["entries"]

    def build(inode: int, path: Path) -> None:
        path.mkdir(parents=True, exist_ok=True)
        for name, (child, kind) in folders.get(inode, {}).items():
            if kind == "dir":
                build(child, path / name)
            elif child in files:
                shutil.copyfile(store / files[child], path / name)
            else:
                (path / name).write_bytes(b"")   # named durably, its data never synced

    build(json.loads((store / "root.json").read_text())["inode"], target)
    return target
