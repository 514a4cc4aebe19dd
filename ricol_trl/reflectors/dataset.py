"""Reflect on a whole trajectory dataset: chunks of episodes to the reflector, feedback columns back.

:func:`reflect_dataset` groups the rows by episode, sends them to ``reflector.reflect`` in
chunks (through a stoppable worker when there is a time limit, :mod:`.workers`), checks the
answers' shape, caps the feedback that will go into prompts, and adds the columns of
:data:`FEEDBACK_COLUMNS`. A failing chunk costs only its steps' feedback.
"""

from __future__ import annotations

import os
import warnings
from typing import Any, Iterable

import datasets

from ..trajectories import episodes as episode_rows
from .base import Reflection, Reflector
from .cache import ReflectionCache
from .prompting import DEFAULT_MAX_FEEDBACK_CHARS, cut_feedback
from .workers import RemoteReflectorError, make_runner

__all__ = ["reflect_dataset", "FEEDBACK_COLUMNS", "MAX_RAW_CHARS"]

#: Columns :func:`reflect_dataset` adds (or replaces), with their ``datasets`` features.
FEEDBACK_COLUMNS = {
    "feedback": datasets.List(datasets.Value("string")),
    "feedback_raw": datasets.List(datasets.Value("string")),
    "feedback_action": datasets.List(datasets.Value("string")),
    "reflector_errors": datasets.Value("int32"),
    "optimal_actions": datasets.List(datasets.Value("string")),
}


def _chunks(episodes: list[list[dict]], max_steps: int) -> Iterable[tuple[int, list[list[dict]]]]:
    start, size = 0, 0
    for i, rows in enumerate(episodes):
        if size and size + len(rows) > max_steps:
            yield start, episodes[start:i]
            start, size = i, 0
        size += len(rows)
    if start < len(episodes):
        yield start, episodes[start:]


#: Raw reflector answers longer than this are cut when stored (they are kept for inspection only).
MAX_RAW_CHARS = 4000


def _failed(chunk: list[list[dict]], reason: str) -> list[list[Reflection]]:
    return [[Reflection(feedback=None, error=reason) for _ in rows] for rows in chunk]


def _shape_error(answers: Any, chunk: list[list[dict]]) -> str | None:
    """Why ``answers`` is not one :class:`Reflection` (with text or ``None`` feedback) per step."""
    if not isinstance(answers, (list, tuple)) or len(answers) != len(chunk):
        return f"answered {type(answers).__name__} of length {len(answers) if hasattr(answers, '__len__') else '?'} for {len(chunk)} episodes"
    for per_episode, rows in zip(answers, chunk):
        if not isinstance(per_episode, (list, tuple)) or len(per_episode) != len(rows):
            return f"answered {len(per_episode) if hasattr(per_episode, '__len__') else '?'} reflections for an episode of {len(rows)} steps"
        for reflection in per_episode:
            if not isinstance(reflection, Reflection):
                return f"answered a {type(reflection).__name__} instead of a Reflection"
            if not isinstance(reflection.feedback, (str, type(None))) or not isinstance(reflection.raw, (str, type(None))):
                return "answered feedback that is not text"
    return None


def _reflect_chunk(reflector, chunk: list[list[dict]], sample: int, cache, timeout: float | None,
                   runner=None) -> list[list[Reflection]]:
    """``reflector.reflect`` on one chunk (through ``runner`` when there is a time limit); a raise,
    a timeout or a malformed answer gives every step of the chunk an error reflection (no
    feedback), never an exception."""
    try:
        if runner is None:
            answers = reflector.reflect(chunk, sample=sample, cache=cache)
        else:
            answers = runner(chunk, sample, timeout)
    except RemoteReflectorError as error:   # already "Type: message" from the worker
        return _failed(chunk, str(error))
    except Exception as error:  # a failing reflector costs feedback, never the run
        return _failed(chunk, f"{type(error).__name__}: {error}")
    problem = _shape_error(answers, chunk)
    if problem is not None:
        return _failed(chunk, f"malformed answer: {problem}")
    return answers


def reflect_dataset(
    dataset: datasets.Dataset,
    reflector: Reflector,
    num_samples: int = 1,
    cache: ReflectionCache | str | os.PathLike | None = None,
    progress: bool = True,
    chunk_steps: int = 256,
    max_feedback_chars: int | None = None,
    timeout: float | None = None,
    worker: str = "auto",
) -> datasets.Dataset:
    """Reflect on every step of a trajectory dataset; return it with the feedback columns.

    Rows are grouped by episode (:func:`ricol_trl.trajectories.episodes`) and passed to
    ``reflector.reflect`` in chunks of about ``chunk_steps`` steps (whole episodes), once per
    sample. Columns added (replaced if present), one entry per sample in each list:

    * ``feedback`` (list[string], length ``num_samples``): the feedback text, ``""`` where the
      reflector had nothing to say or failed;
    * ``feedback_raw`` (list[string]): the raw answers (``""`` when none);
    * ``feedback_action`` (list[string]): the recommended action (``""`` for free-text reflectors);
    * ``reflector_errors`` (int32): how many of the samples failed (``error`` set);
    * ``optimal_actions`` (list[string]): every optimal action at the state, from the first
      sample that reports them (scripted experts; ``[]`` for free-text reflectors). The
      ``"expert"`` estimator of the trainer reads it.

    Args:
        dataset: a trajectory dataset (schema of :mod:`ricol_trl.trajectories`).
        reflector: any :class:`Reflector`.
        num_samples: feedback samples per step (sampling reflectors give different ones; scripted
            ones repeat).
        cache: a :class:`ReflectionCache`, or a path for one (JSON lines); ``None``: no cache.
        progress: show a tqdm bar over steps.
        chunk_steps: about how many steps go to the reflector per call.
        max_feedback_chars: the longest feedback that goes into a prompt (default
            :data:`~ricol_trl.reflectors.prompting.DEFAULT_MAX_FEEDBACK_CHARS`, 300): longer text
            is cut at its last sentence end (or word boundary, then ``"..."``), whatever the
            reflector; raw answers are kept up to :data:`MAX_RAW_CHARS`.
        timeout: seconds one call of ``reflector.reflect`` (one chunk) may take; past it the
            chunk's steps get no feedback (counted in ``reflector_errors``) and the call is
            stopped (``worker``). ``None``: wait for ever, in this thread (HTTP reflectors have
            their own per-request timeout).
        worker: where calls with a ``timeout`` run (:mod:`ricol_trl.reflectors.workers`):
            ``"process"`` (a forked worker, killed at the time limit), ``"thread"`` (abandoned
            at the limit; at most :data:`~ricol_trl.reflectors.workers.MAX_ABANDONED_THREADS`
            alive, then calls fail at once), or ``"auto"`` (the process on Linux unless the
            reflector's ``runs_in_process`` is false).

    A reflector that raises, times out or answers in the wrong shape (not one
    :class:`Reflection` per step) costs only the feedback of that chunk's steps: they get ``""``,
    ``reflector_errors`` counts them and a warning says why. Feedback is data: it is only ever
    inserted into prompts as text.
    """
    if num_samples < 1:
        raise ValueError(f"num_samples must be >= 1, got {num_samples}")
    max_feedback_chars = DEFAULT_MAX_FEEDBACK_CHARS if max_feedback_chars is None else int(max_feedback_chars)
    if max_feedback_chars < 1:
        raise ValueError(f"max_feedback_chars must be >= 1, got {max_feedback_chars}")
    if timeout is not None and not timeout > 0:
        raise ValueError(f"timeout must be > 0 seconds or None, got {timeout}")
    if not isinstance(reflector, Reflector) and not hasattr(reflector, "reflect"):
        raise TypeError(f"expected a Reflector, got {type(reflector).__name__}")
    if cache is not None and not isinstance(cache, ReflectionCache):
        cache = ReflectionCache(cache)
    groups = episode_rows(dataset)
    columns = [c for c in dataset.column_names if c not in FEEDBACK_COLUMNS]
    table = dataset.select_columns(columns).to_list() if len(dataset) else []
    order = list(groups.values())
    episodes = [[table[i] for i in rows] for rows in order]
    collected = _FeedbackColumns(len(dataset), num_samples, max_feedback_chars)
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=len(dataset) * num_samples, desc=f"reflect ({reflector.name})", unit="step")
    runner = make_runner(reflector, cache, worker) if timeout is not None else None
    try:
        for sample in range(num_samples):
            for start, chunk in _chunks(episodes, chunk_steps):
                answers = _reflect_chunk(reflector, chunk, sample, cache, timeout, runner)
                for offset, per_episode in enumerate(answers):
                    for row_index, reflection in zip(order[start + offset], per_episode):
                        collected.record(row_index, sample, reflection)
                if bar is not None:
                    bar.update(sum(len(rows) for rows in chunk))
    finally:
        if runner is not None:
            runner.close()
        if bar is not None:
            bar.close()
    if collected.first_error is not None:
        warnings.warn(f"reflector {reflector.name}: {sum(collected.values['reflector_errors'])} of "
                      f"{len(dataset) * num_samples} step samples failed and get no feedback (first error: "
                      f"{collected.first_error})")
    return collected.replace_in(dataset)


class _FeedbackColumns:
    """The :data:`FEEDBACK_COLUMNS` of ``rows`` rows being filled in, one reflection at a time."""

    def __init__(self, rows: int, num_samples: int, max_feedback_chars: int):
        self.max_feedback_chars = max_feedback_chars
        self.values = {"feedback": [[""] * num_samples for _ in range(rows)],
                       "feedback_raw": [[""] * num_samples for _ in range(rows)],
                       "feedback_action": [[""] * num_samples for _ in range(rows)],
                       "reflector_errors": [0] * rows, "optimal_actions": [[] for _ in range(rows)]}
        self.first_error: str | None = None

    def record(self, row: int, sample: int, reflection: Reflection) -> None:
        text = reflection.feedback or ""
        self.values["feedback"][row][sample] = cut_feedback(text, self.max_feedback_chars) if text else ""
        self.values["feedback_raw"][row][sample] = (reflection.raw or "")[:MAX_RAW_CHARS]
        self.values["feedback_action"][row][sample] = reflection.recommended_action or ""
        self.values["reflector_errors"][row] += int(reflection.error is not None)
        if reflection.optimal_actions and not self.values["optimal_actions"][row]:
            self.values["optimal_actions"][row] = list(reflection.optimal_actions)
        if reflection.error is not None and self.first_error is None:
            self.first_error = reflection.error

    def replace_in(self, dataset: datasets.Dataset) -> datasets.Dataset:
        """``dataset`` with these columns (replacing any it has)."""
        present = [c for c in FEEDBACK_COLUMNS if c in dataset.column_names]
        out = dataset.remove_columns(present) if present else dataset
        for name, feature in FEEDBACK_COLUMNS.items():
            out = out.add_column(name, self.values[name], feature=feature)
        return out
