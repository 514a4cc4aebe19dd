"""What a RICOL run keeps on disk and reads back to resume: iteration folders, checkpoints, space.

* An **iteration folder** ``output_dir/trajectories/iteration-XXXX[-rankR]`` holds the
  iteration's scored rows (``rows/``, a ``datasets`` folder), its ``metrics.json`` and, for
  self-distillation, the vocabulary teacher (:data:`TEACHER_FILE`). :func:`save_iteration`
  writes it under a temporary name and renames it, so a kill leaves the whole iteration or
  nothing; with ``durable=True`` fsynced around the rename (:mod:`ricol_trl.durability`), so a
  power loss does too.
  :func:`finish_metrics` adds what is known once the iteration's update is done.
* The **score memo** of each process, ``output_dir/score_memo-rankR.bin``
  (:func:`score_memo_path`), saved after each iteration and read back by a resumed run, and its
  **reflection cache**, ``output_dir/reflections-rankR.jsonl`` (:func:`reflections_path`).
* A **checkpoint** is the Trainer's ``checkpoint-N`` folder, sealed by RICOL's
  :data:`CHECKPOINT_MANIFEST` (every file and its size, written last);
  :func:`last_complete_checkpoint` is the one a resume takes (:func:`resolve_resume`).
* The **disk checks**: :func:`check_writable` before any work, :func:`check_free_space` before
  each iteration, :func:`disk_failure` to tell a full or read-only disk from other errors
  (:func:`checkpoint_failure`: the error a failed checkpoint save becomes).
"""

from __future__ import annotations

import errno
import json
import os
import shutil
import time
import warnings
from pathlib import Path
from typing import Callable

import datasets
import torch
from accelerate.utils import gather_object

from ..durability import durable_replace, fsync_dir, fsync_file, fsync_tree, write_text_durably
from ..scoring import ScoreMemo

__all__ = [
    "TEACHER_FILE", "TRAINER_STATE", "CHECKPOINT_MANIFEST", "HUB_IGNORE_PATTERNS", "iteration_path", "save_iteration",
    "load_iteration", "saved_rows", "rewrite_metrics", "saved_update_steps", "finish_metrics", "move_aside",
    "score_memo_path",
    "load_score_memo", "reflections_path", "complete_checkpoint", "sync_rng_state", "seal_checkpoint",
    "last_complete_checkpoint", "resolve_resume", "check_writable", "free_disk_bytes", "folder_bytes",
    "free_space_problem", "check_free_space", "disk_failure", "checkpoint_failure", "iteration_records",
]

TEACHER_FILE = "teacher_logprobs.pt"   # an iteration's self-distillation teacher, beside its rows
TRAINER_STATE = "trainer_state.json"   # the Trainer writes it last into a checkpoint
CHECKPOINT_MANIFEST = "checkpoint_manifest.json"   # RICOL's, after the Trainer's files
#: what a push of ``output_dir`` leaves out: checkpoints, trajectories and reflection caches
HUB_IGNORE_PATTERNS = ["_*", "checkpoint-*", "trajectories*", "reflections-*.jsonl"]

_DISK_ERRORS = {errno.ENOSPC, errno.EDQUOT, errno.EROFS, errno.EACCES, errno.EPERM, errno.EFBIG}


# ------------------------------------------------------------------------------- iteration folders
def iteration_path(trajectories_dir: Path, iteration: int, process_index: int, world_size: int) -> Path:
    """The folder of iteration ``iteration`` (of process ``process_index``'s share when there are
    several processes)."""
    rank = f"-rank{process_index}" if world_size > 1 else ""
    return trajectories_dir / f"iteration-{iteration:04d}{rank}"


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
    rows = saved_rows(path)
    if rows is None:
        return None
    teacher = load_teacher(path / TEACHER_FILE) if (path / TEACHER_FILE).exists() else None
    return rows, json.loads((path / "metrics.json").read_text()), teacher


def saved_rows(path: Path) -> datasets.Dataset | None:
    """A saved iteration folder's rows (memory-mapped), or ``None`` when it was not saved."""
    return datasets.load_from_disk(str(path / "rows")) if (path / "metrics.json").exists() else None


def rewrite_metrics(path: Path, record: dict, durable: bool) -> None:
    """Replace a saved ``metrics.json`` (old or new content after a kill; ``durable``: after a
    power loss too)."""
    write_text_durably(path, json.dumps(record, indent=2), durable)


def saved_update_steps(folder: Path, default: int | None) -> int | None:
    """The ``update_steps`` of the iteration saved in ``folder``; ``default`` when it records none
    or was not saved (no ``metrics.json``)."""
    path = folder / "metrics.json"
    steps = json.loads(path.read_text()).get("update_steps") if path.exists() else None
    return steps if steps is not None else default


def finish_metrics(path: Path, elapsed: float, fit_after: Callable[[], dict[str, float]], durable: bool
                   ) -> dict[str, float]:
    """Add what is known once an iteration's update is done to its saved ``metrics.json``
    (rewritten with :func:`rewrite_metrics`): ``time/train`` (``elapsed``) and the metrics of
    ``fit_after()`` (called only when the record has no ``fit/kl_target_after``); a value already
    recorded (by the run before a resume) is kept. Returns the record's ``time/train`` and
    ``fit/kl_target_after``."""
    record = json.loads(path.read_text())
    record.setdefault("time/train", elapsed)
    if "fit/kl_target_after" not in record:
        record.update(fit_after())
    rewrite_metrics(path, record, durable=durable)
    return {k: float(record[k]) for k in ("time/train", "fit/kl_target_after") if k in record}


def move_aside(folder: Path) -> Path:
    """Rename ``folder`` (an earlier run's trajectories) to ``<name>-previous-<time>`` beside it,
    with a warning, and return the new path."""
    aside = folder.with_name(f"{folder.name}-previous-{time.strftime('%Y%m%d-%H%M%S')}")
    warnings.warn(f"{folder} holds an earlier run's iterations; moved to {aside.name}")
    os.replace(folder, aside)
    return aside


# -------------------------------------------------------------------- score memo, reflection cache
def score_memo_path(output_dir: str | os.PathLike, process_index: int) -> Path:
    """The file of process ``process_index``'s score memo."""
    return Path(output_dir) / f"score_memo-rank{process_index}.bin"


def reflections_path(output_dir: str | os.PathLike, process_index: int) -> Path:
    """The file of process ``process_index``'s reflection cache."""
    return Path(output_dir) / f"reflections-rank{process_index}.jsonl"


def load_score_memo(path: Path, size: int) -> ScoreMemo | None:
    """A :class:`ScoreMemo` of ``size`` entries holding what ``path`` saved (when it exists), or
    ``None`` for ``size=0`` (no memo)."""
    if not size:
        return None
    memo = ScoreMemo(size)
    memo.load(path)
    return memo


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


def sync_rng_state(folder: Path, process_index: int) -> None:
    """Sync process ``process_index``'s RNG file of the checkpoint ``folder`` (each process writes
    its own; the main process syncs the rest when it seals the folder), when it is there."""
    own = folder / f"rng_state_{process_index}.pth"
    if own.is_file():
        fsync_file(own)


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


def resolve_resume(resume_from_checkpoint: str | bool | None, output_dir: str | os.PathLike, saved: bool
                   ) -> tuple[bool, str | os.PathLike | None]:
    """``(resuming, checkpoint)`` of ``Trainer.train``'s ``resume_from_checkpoint``: ``True`` (or
    ``"true"``/``"last"``, from the command line or YAML) takes the last complete checkpoint of
    ``output_dir`` (:func:`last_complete_checkpoint`), or ``None`` with a warning when there is none
    yet (the run starts from step 0, keeping the trajectories when ``saved``); a path is kept, and
    must be a complete checkpoint (else ``ValueError``)."""
    if isinstance(resume_from_checkpoint, str) and resume_from_checkpoint.lower() in ("true", "last"):
        resume_from_checkpoint = True
    resuming = bool(resume_from_checkpoint)
    if resume_from_checkpoint is True:
        found = last_complete_checkpoint(output_dir)
        if found is None:
            # a kill before the first checkpoint: start at step 0, reusing any saved iteration
            warnings.warn(f"no complete checkpoint in {output_dir}; starting from step 0"
                          + (" with the saved trajectories" if saved else ""))
        resume_from_checkpoint = str(found) if found is not None else None
    elif resuming and not complete_checkpoint(Path(resume_from_checkpoint)):
        raise ValueError(f"resume_from_checkpoint={str(resume_from_checkpoint)!r} is not a complete checkpoint "
                         "(no readable trainer_state.json); pass True to take the last complete one")
    return resuming, resume_from_checkpoint


# ------------------------------------------------------------------------------------------- disk
def check_writable(folder: str, name: str = "output_dir",
                   lost: str = "trajectories and checkpoints could not be saved") -> None:
    """Fail before any rollout when ``folder`` cannot take files (read-only, not a folder, below a
    file): ``PermissionError`` naming the option ``name``, the reason and what would be ``lost``.
    Creates the folder when it is missing."""
    try:
        os.makedirs(folder, exist_ok=True)
        probe = Path(folder) / f".ricol-write-test-{os.getpid()}"
        probe.write_bytes(b"ok")
        probe.unlink()
    except OSError as error:
        raise PermissionError(f"{name} {folder!r} is not writable ({error.strerror or error}); {lost}") from None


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


def check_free_space(args, iteration: int, previous: Path) -> None:
    """Refuse to start iteration ``iteration`` (before any rollout) when the disk cannot take what
    it will write (:func:`free_space_problem`: its rows and a checkpoint, estimated from the
    ``previous`` iteration folder and the last complete checkpoint, and at least
    ``args.min_free_disk_mb``), with a ``RuntimeError``. Decided together: every process checks
    its own disk (nothing to check when the run saves neither trajectories nor checkpoints), and
    all of them stop when one lacks space (none is left waiting in a collective)."""
    problem = None
    if args.save_trajectories or args.save_strategy != "no":
        checkpoint = last_complete_checkpoint(args.output_dir) if args.save_strategy != "no" else None
        problem = free_space_problem(args.output_dir, iteration, previous, checkpoint, args.min_free_disk_mb)
    problems = [problem]
    if args.world_size > 1:
        problems = gather_object([problem])
    found = [(rank, text) for rank, text in enumerate(problems) if text is not None]
    if found:
        rank, text = found[0]
        where = f" (process {rank})" if args.world_size > 1 else ""
        raise RuntimeError(f"{text}{where}. Nothing of this iteration was started: free space and rerun with "
                           "resume_from_checkpoint=True")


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


def checkpoint_failure(error: BaseException, output_dir: str | os.PathLike, global_step: int,
                       main_process: bool) -> RuntimeError | None:
    """The clear error of a save of ``checkpoint-<global_step>`` that met a full or read-only disk
    (:func:`disk_failure`), naming the last complete checkpoint, once the half-written checkpoint
    is removed (by the ``main_process``); ``None`` for any other error."""
    folder = Path(output_dir) / f"checkpoint-{global_step}"
    problem = disk_failure(error, folder)
    if problem is None:
        return None
    if main_process and folder.exists() and not complete_checkpoint(folder):
        shutil.rmtree(folder, ignore_errors=True)   # half a checkpoint is of no use; free it
    last = last_complete_checkpoint(output_dir)
    return RuntimeError(
        f"could not write {folder.name} ({problem}); "
        f"the last complete checkpoint is {last.name if last else 'none'} and the saved trajectories are intact: "
        "free space (or fix the folder) and rerun with resume_from_checkpoint=True")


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
