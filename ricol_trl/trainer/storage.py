"""What a RICOL run keeps on disk and reads back to resume: iteration folders, checkpoints, space.

* An **iteration folder** ``output_dir/trajectories/iteration-XXXX[-rankR]`` holds the
  iteration's scored rows (``rows/``, a ``datasets`` folder), its ``metrics.json`` and, for
  self-distillation, the vocabulary teacher (:data:`TEACHER_FILE`). :func:`save_iteration`
  writes it under a temporary name and renames it, so a kill leaves the whole iteration or
  nothing; with ``durable=True`` fsynced around the rename (:mod:`ricol_trl.durability`), so a
  power loss does too.
* A **checkpoint** is the Trainer's ``checkpoint-N`` folder, sealed by RICOL's
  :data:`CHECKPOINT_MANIFEST` (every file and its size, written last);
  :func:`last_complete_checkpoint` is the one a resume takes.
* The **disk checks**: :func:`check_writable` before any work, :func:`free_space_problem` before
  each iteration, :func:`disk_failure` to tell a full or read-only disk from other errors.
"""

from __future__ import annotations

import errno
import json
import os
import shutil
import warnings
from pathlib import Path

import datasets
import torch

from ..durability import durable_replace, fsync_dir, fsync_tree, write_text_durably

__all__ = [
    "TEACHER_FILE", "TRAINER_STATE", "CHECKPOINT_MANIFEST", "save_iteration", "load_iteration",
    "rewrite_metrics", "complete_checkpoint", "seal_checkpoint", "last_complete_checkpoint", "check_writable",
    "free_disk_bytes", "folder_bytes", "free_space_problem", "disk_failure", "iteration_records",
]

TEACHER_FILE = "teacher_logprobs.pt"   # an iteration's self-distillation teacher, beside its rows
TRAINER_STATE = "trainer_state.json"   # the Trainer writes it last into a checkpoint
CHECKPOINT_MANIFEST = "checkpoint_manifest.json"   # RICOL's, after the Trainer's files

_DISK_ERRORS = {errno.ENOSPC, errno.EDQUOT, errno.EROFS, errno.EACCES, errno.EPERM, errno.EFBIG}


# ------------------------------------------------------------------------------- iteration folders
def _save_teacher(teacher: list[torch.Tensor], path: Path) -> None:
    """One iteration's vocabulary teacher (one ``[n_tokens, vocab]`` tensor per row) as a single
    ``[sum n_tokens, vocab]`` tensor and the row lengths."""
    lengths = torch.tensor([t.shape[0] for t in teacher], dtype=torch.long)
    flat = torch.cat(list(teacher)) if teacher else torch.zeros(0, 0)
    torch.save({"logprobs": flat, "lengths": lengths}, path)


def load_teacher(path: Path) -> list[torch.Tensor]:
    """A saved teacher's rows, memory-mapped: views of the file, read from disk when used."""
    saved = torch.load(path, mmap=True, weights_only=True)
    return list(torch.split(saved["logprobs"], saved["lengths"].tolist())) if len(saved["lengths"]) else []


def save_iteration(final: Path, data: datasets.Dataset, record: dict, teacher: list[torch.Tensor] | None,
                   durable: bool, iteration: int) -> None:
    """Write an iteration's rows, metrics (and teacher) to ``final``: under a temporary name,
    then renamed, so a kill leaves the whole iteration or nothing (``durable``: a power loss
    too). An existing ``final`` (the iteration collected again) is replaced. A full or read-only
    disk raises a ``RuntimeError`` saying what is intact and how to resume."""
    temporary = final.with_name(final.name + ".tmp")
    try:
        if temporary.exists():
            shutil.rmtree(temporary)
        temporary.mkdir(parents=True)
        data.save_to_disk(str(temporary / "rows"))
        if teacher is not None:
            _save_teacher(teacher, temporary / TEACHER_FILE)
        (temporary / "metrics.json").write_text(json.dumps(record, indent=2))
        if final.exists():   # collected again (another process had lost its share): the new copy wins
            superseded = final.with_name(final.name + ".superseded")
            shutil.rmtree(superseded, ignore_errors=True)
            os.replace(final, superseded)
            shutil.rmtree(superseded)
        durable_replace(temporary, final, durable)   # whole or absent after a kill (and power loss)
    except Exception as error:  # noqa: BLE001 -- re-raised unless it is a full or read-only disk
        shutil.rmtree(temporary, ignore_errors=True)   # free what the failed save took
        problem = disk_failure(error, final.parent)
        if problem is None:
            raise
        raise RuntimeError(
            f"could not save iteration {iteration}'s trajectories to {final.parent} ({problem}); "
            f"the iterations saved before it and the checkpoints are intact: free space (or fix the folder) "
            "and rerun with resume_from_checkpoint=True") from error


def load_iteration(path: Path) -> tuple[datasets.Dataset, dict, list[torch.Tensor] | None] | None:
    """A saved iteration folder's rows, metrics and teacher (memory-mapped; ``None`` without
    one), or ``None`` when it was not saved (no ``metrics.json``)."""
    if not (path / "metrics.json").exists():
        return None
    teacher = load_teacher(path / TEACHER_FILE) if (path / TEACHER_FILE).exists() else None
    return datasets.load_from_disk(str(path / "rows")), json.loads((path / "metrics.json").read_text()), teacher


def rewrite_metrics(path: Path, record: dict, durable: bool) -> None:
    """Replace a saved ``metrics.json`` (old or new content after a kill; ``durable``: after a
    power loss too)."""
    write_text_durably(path, json.dumps(record, indent=2), durable)


# ------------------------------------------------------------------------------------ checkpoints
def complete_checkpoint(folder: Path, manifest_required: bool = False) -> bool:
    """A checkpoint is complete when its ``trainer_state.json`` (the Trainer writes it last)
    parses and, where it has one, every file of its :data:`CHECKPOINT_MANIFEST` is there with the
    size recorded (a power loss can leave files empty that a kill would have left whole).
    ``manifest_required``: one without a manifest counts as cut short (its run writes them)."""
    try:
        if "global_step" not in json.loads((folder / TRAINER_STATE).read_text()):
            return False
    except (OSError, ValueError):
        return False
    try:
        files = json.loads((folder / CHECKPOINT_MANIFEST).read_text())["files"]
    except FileNotFoundError:
        return not manifest_required
    except (OSError, ValueError, KeyError, TypeError):
        return False
    try:
        return all((folder / name).stat().st_size == size for name, size in files.items())
    except OSError:
        return False


def seal_checkpoint(folder: Path, durable: bool) -> None:
    """Seal the finished checkpoint ``folder``: with ``durable``, sync every file
    (``trainer_state.json`` last) and folder; then write the manifest of every file and its size
    (synced, and the folder holding the checkpoint, with ``durable``)."""
    if durable:
        fsync_tree(folder, last=TRAINER_STATE)
    files = {str(path.relative_to(folder)): path.stat().st_size
             for path in sorted(folder.rglob("*")) if path.is_file() and path.name != CHECKPOINT_MANIFEST}
    write_text_durably(folder / CHECKPOINT_MANIFEST, json.dumps({"files": files}, indent=1), durable)
    if durable:
        fsync_dir(folder.parent)


def last_complete_checkpoint(output_dir: str | os.PathLike) -> Path | None:
    """The ``checkpoint-N`` folder of ``output_dir`` with the largest N whose save finished (one
    cut short by a kill, a full disk or a power loss -- no readable ``trainer_state.json``, or a
    file not matching its manifest -- is passed over). Where any checkpoint of the folder has a
    manifest (RICOLTrainer writes one last), one without it is passed over too."""
    folder = Path(output_dir)
    if not folder.is_dir():
        return None
    found = []
    for path in folder.glob("checkpoint-*"):
        suffix = path.name[len("checkpoint-"):]
        if path.is_dir() and suffix.isdigit():
            found.append((int(suffix), path))
    manifests = any((path / CHECKPOINT_MANIFEST).exists() for _, path in found)
    for _, path in sorted(found, reverse=True):
        if complete_checkpoint(path, manifest_required=manifests):
            return path
        warnings.warn(f"{path.name} is incomplete (its save was interrupted); passed over")
    return None


# ------------------------------------------------------------------------------------------- disk
def check_writable(folder: str) -> None:
    """Fail before any rollout when ``output_dir`` cannot take files (read-only, not a folder)."""
    try:
        os.makedirs(folder, exist_ok=True)
        probe = Path(folder) / f".ricol-write-test-{os.getpid()}"
        probe.write_bytes(b"ok")
        probe.unlink()
    except OSError as error:
        raise PermissionError(f"output_dir {folder!r} is not writable ({error.strerror or error}); "
                              "trajectories and checkpoints could not be saved") from None


def free_disk_bytes(folder: str | os.PathLike) -> int:
    """Free bytes on the disk holding ``folder`` (the free-space check's probe)."""
    return shutil.disk_usage(folder).free


def folder_bytes(folder: Path) -> int:
    """Bytes of every file under ``folder`` (files that vanish meanwhile count 0)."""
    total = 0
    for root, _, files in os.walk(folder):
        for name in files:
            try:
                total += os.path.getsize(os.path.join(root, name))
            except OSError:
                pass
    return total


def free_space_problem(output_dir: str, iteration: int, previous: Path | None, checkpoint: Path | None,
                       min_free_disk_mb: float) -> str | None:
    """Why iteration ``iteration`` should not start on this disk, or ``None``: it needs twice
    what the ``previous`` iteration folder and the last ``checkpoint`` took, and at least
    ``min_free_disk_mb``."""
    estimate = 2 * ((folder_bytes(previous) if previous is not None and previous.exists() else 0)
                    + (folder_bytes(checkpoint) if checkpoint is not None else 0))
    needed = max(estimate, int(min_free_disk_mb * 2**20))
    free = free_disk_bytes(output_dir)
    if free >= needed:
        return None
    return (f"only {free / 2**20:.1f} MiB free under {output_dir}; iteration {iteration} needs about "
            f"{needed / 2**20:.1f} MiB (its trajectories and checkpoints; min_free_disk_mb={min_free_disk_mb})")


def disk_failure(error: BaseException, folder: Path) -> str | None:
    """What went wrong when ``error`` is a failed write to ``folder`` (full disk, read-only
    folder, no permission), or ``None`` for any other error. torch's checkpoint writer reports a
    full disk as a ``RuntimeError`` of its own ("unexpected pos ..."), safetensors as a
    ``SafetensorError`` ("No space left on device (os error 28)"), not as ``OSError``."""
    if isinstance(error, OSError) and error.errno in _DISK_ERRORS:
        return error.strerror or str(error)
    if "No space left on device" in str(error) or "os error 28" in str(error):
        # safetensors (Rust) reports ENOSPC as its own exception type, with the OS message
        return "No space left on device"
    if isinstance(error, RuntimeError) and any(m in str(error) for m in ("inline_container", "PytorchStreamWriter", "unexpected pos")):
        try:
            free = shutil.disk_usage(folder if folder.exists() else folder.parent).free
        except OSError:
            free = None
        if free is not None and free < 2**20:
            return "No space left on device"
        return f"torch could not write the file ({str(error).strip()[:120]})"
    return None


def iteration_records(trajectories_dir: Path) -> list[dict]:
    """The saved ``metrics.json`` of every iteration under ``trajectories_dir``, in order (one
    per iteration: of a multi-process run, rank 0's)."""
    records = []
    if trajectories_dir.exists():
        for path in sorted(trajectories_dir.glob("iteration-*/metrics.json")):
            if "-rank" in path.parent.name and not path.parent.name.endswith("-rank0"):
                continue
            records.append(json.loads(path.read_text()))
    return records
