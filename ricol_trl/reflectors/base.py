"""The reflector protocol: hindsight views of finished episodes in, feedback per step out.

A **Reflector** reads each finished episode in hindsight and writes verbal feedback for every step
(RICL, step 2). The protocol is small:

* :class:`HindsightView` -- what a reflector sees for step ``t`` of an episode: the mission, the
  policy's instruction, and the episode's rows from ``t`` to the end (the state at ``t`` and
  everything after it: observations, actions, rewards, outcome).
* :class:`Reflection` -- one answer: the feedback text (``None`` when the reflector has nothing to
  say), the raw answer kept for inspection, an error message when it failed, and, for scripted
  reflectors, the action it recommends.
* :class:`Reflector` -- ``reflect(episodes) -> list[list[Reflection]]``, one reflection per step of
  each episode, batched over everything passed. Implementations override
  :meth:`Reflector.reflect_views` (a flat, batched list of views) and describe themselves with
  :meth:`Reflector.fingerprint` and :meth:`Reflector.step_input`, the two parts of the cache key.
* :class:`ReflectionCache` -- same reflector, same inputs, same answer: an in-memory dict with an
  optional JSON-lines file that is appended one entry at a time and reloaded on start.
* :func:`reflect_dataset` -- reflect a whole trajectory dataset and return it with the feedback
  columns added (see :data:`FEEDBACK_COLUMNS`).
"""

from __future__ import annotations

import hashlib
import json
import os
import threading
import warnings
from collections import OrderedDict
from dataclasses import asdict, dataclass, field
from typing import Any, Iterable, Sequence

import datasets

from ..durability import fsync_dir, fsync_file
from ..trajectories import episodes as _episode_rows
from .workers import RemoteReflectorError, make_runner

__all__ = [
    "Reflection",
    "HindsightView",
    "Reflector",
    "ReflectionCache",
    "hindsight_views",
    "reflect_dataset",
    "FEEDBACK_COLUMNS",
    "MAX_RAW_CHARS",
]

#: Columns :func:`reflect_dataset` adds (or replaces), with their ``datasets`` features.
FEEDBACK_COLUMNS = {
    "feedback": datasets.List(datasets.Value("string")),
    "feedback_raw": datasets.List(datasets.Value("string")),
    "feedback_action": datasets.List(datasets.Value("string")),
    "reflector_errors": datasets.Value("int32"),
    "optimal_actions": datasets.List(datasets.Value("string")),
}


@dataclass
class Reflection:
    """One reflector answer for one step.

    Attributes:
        feedback: the feedback text to put in the policy's prompt, or ``None`` when the reflector
            has nothing to say (or failed, or its answer could not be parsed).
        raw: the raw answer (model output, or a JSON summary of a scripted expert's plan), kept for
            inspection even when ``feedback`` is ``None``.
        error: why the reflector failed for this step (e.g. the HTTP error after all retries);
            ``None`` on success. Failed reflections are never cached.
        recommended_action: the action the feedback recommends, when the reflector knows it
            (scripted experts); ``None`` for free-text reflectors.
        optimal_actions: every action that is optimal at this state, when known (scripted experts);
            :class:`~ricol_trl.reflectors.NoisyReflector` draws its wrong recommendations outside it.
        flipped: ``True`` when :class:`~ricol_trl.reflectors.NoisyReflector` replaced this
            step's feedback by a wrong one.
    """

    feedback: str | None
    raw: str | None = None
    error: str | None = None
    recommended_action: str | None = None
    optimal_actions: list[str] | None = None
    flipped: bool = False

    def to_dict(self) -> dict[str, Any]:
        """A JSON-serialisable dict of the fields."""
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> "Reflection":
        """Inverse of :meth:`to_dict` (unknown keys are ignored)."""
        names = {f for f in cls.__dataclass_fields__}
        return cls(**{k: v for k, v in data.items() if k in names})


def _action_of(row: dict[str, Any]) -> str:
    played = row.get("action_played")
    return str(played if played not in (None, "") else row.get("action", ""))


@dataclass
class HindsightView:
    """What a reflector sees for step ``step`` of an episode.

    Attributes:
        episode_id: the episode's id.
        step: the step index ``t``.
        mission: the episode's goal text.
        instruction: the policy's system prompt (the game's instructions), ``""`` if unknown.
        rows: the episode's rows from step ``t`` to the end, each a dict of the trajectory
            dataset's columns (see :mod:`ricol_trl.trajectories`); ``rows[0]`` is step ``t``.
    """

    episode_id: str
    step: int
    mission: str
    instruction: str
    rows: list[dict[str, Any]] = field(repr=False)

    @property
    def row(self) -> dict[str, Any]:
        """The row of step ``t``."""
        return self.rows[0]

    @property
    def env_id(self) -> str:
        """The environment id of the episode (``""`` if unknown)."""
        return str(self.row.get("env_id", ""))

    @property
    def observation(self) -> str:
        """The observation at step ``t`` (the state the action was taken in)."""
        return str(self.row.get("observation", ""))

    @property
    def action(self) -> str:
        """The action executed at step ``t`` (``action_played``, else the policy's text)."""
        return _action_of(self.row)

    @property
    def reward(self) -> float:
        """The reward received after the action of step ``t``."""
        return float(self.row.get("reward", 0.0))

    @property
    def actions(self) -> list[str]:
        """The environment's action set (empty for free-text games)."""
        return list(self.row.get("actions") or [])

    @property
    def observations(self) -> list[str]:
        """Observations from step ``t`` to the last step (each the state an action was taken in)."""
        return [str(r.get("observation", "")) for r in self.rows]

    @property
    def future_observations(self) -> list[str]:
        """Observations after step ``t``: those of steps ``t+1 ..`` and the final observation."""
        return [str(r.get("next_observation", "")) for r in self.rows]

    @property
    def future_actions(self) -> list[str]:
        """Actions executed after step ``t`` (steps ``t+1`` to the end)."""
        return [_action_of(r) for r in self.rows[1:]]

    @property
    def rewards(self) -> list[float]:
        """Rewards from step ``t`` to the end."""
        return [float(r.get("reward", 0.0)) for r in self.rows]

    @property
    def future_rewards(self) -> list[float]:
        """Rewards after step ``t`` (steps ``t+1`` to the end)."""
        return self.rewards[1:]

    @property
    def total_return(self) -> float:
        """Undiscounted sum of the rewards from step ``t`` to the end."""
        return float(sum(self.rewards))

    @property
    def return_to_go(self) -> float:
        """The dataset's (possibly discounted) ``return_to_go`` at step ``t``."""
        return float(self.row.get("return_to_go", self.total_return))

    @property
    def success(self) -> bool:
        """Whether the episode ended in success."""
        return bool(self.row.get("episode_success", False))

    @property
    def final_observation(self) -> str:
        """The observation after the episode's last action (last row's ``next_observation``)."""
        return str(self.rows[-1].get("next_observation", ""))

    @property
    def terminated(self) -> bool:
        """Whether the episode ended by the game's rules (as opposed to the step limit)."""
        return bool(self.rows[-1].get("terminated", False))

    @property
    def truncated(self) -> bool:
        """Whether the episode was cut by the step limit."""
        return bool(self.rows[-1].get("truncated", False))

    @property
    def last_step(self) -> int:
        """The index of the episode's last step."""
        return int(self.rows[-1].get("step", self.step + len(self.rows) - 1))

    @property
    def env_state(self) -> dict[str, Any] | None:
        """The true environment state at step ``t`` (the ``env_state`` JSON), or ``None``."""
        text = self.row.get("env_state") or ""
        if not text:
            return None
        try:
            return json.loads(text)
        except (TypeError, ValueError):
            return None


def _instruction_of(row: dict[str, Any]) -> str:
    prompt = row.get("prompt") or []
    if prompt and isinstance(prompt[0], dict) and prompt[0].get("role") == "system":
        return str(prompt[0].get("content", ""))
    return ""


def hindsight_views(episodes: Sequence[Sequence[dict[str, Any]]]) -> list[list[HindsightView]]:
    """One :class:`HindsightView` per step of each episode (rows must be in step order)."""
    out = []
    for rows in episodes:
        rows = list(rows)
        if not rows:
            out.append([])
            continue
        first = rows[0]
        mission = str(first.get("mission", ""))
        instruction = _instruction_of(first)
        episode_id = str(first.get("episode_id", ""))
        out.append(
            [
                HindsightView(episode_id, int(row.get("step", t)), mission, instruction, rows[t:])
                for t, row in enumerate(rows)
            ]
        )
    return out


def _stable_json(value: Any) -> str:
    return json.dumps(value, sort_keys=True, separators=(",", ":"), ensure_ascii=False, default=str)


class Reflector:
    """Base class of reflectors.

    Subclasses implement :meth:`reflect_views` and usually override :meth:`fingerprint` (what
    identifies the reflector and its configuration, prompt included) and :meth:`step_input` (the
    exact text or inputs the reflector sees for one step). Together they form the cache key: same
    fingerprint and same step input give the same answer.

    Attributes:
        name: a short name (used in fingerprints and logs).
        deterministic: whether the same input always gives the same answer. For non-deterministic
            (sampling) reflectors the sample index is part of the cache key, so ``num_samples``
            draws are cached separately; deterministic ones answer every sample the same.
        runs_in_process: whether a call with a time limit may run in a forked worker process that
            is killed at the limit (:mod:`ricol_trl.reflectors.workers`): true for pure-Python
            reflectors; false for those holding a model or an event loop, which run in a thread.
    """

    name: str = "reflector"
    deterministic: bool = True
    runs_in_process: bool = True

    def fingerprint(self) -> str:
        """A string identifying this reflector and its configuration (no secrets)."""
        return _stable_json({"name": self.name, "class": type(self).__qualname__})

    def step_input(self, view: HindsightView) -> str:
        """The exact inputs the reflector sees for ``view`` (default: the mission and the rows'
        observations, actions, rewards and outcome from step ``t`` on)."""
        return _stable_json(
            {
                "mission": view.mission,
                "steps": [
                    [r.get("step"), r.get("observation"), _action_of(r), r.get("reward"), r.get("next_observation")]
                    for r in view.rows
                ],
                "success": view.success,
                "terminated": view.terminated,
                "truncated": view.truncated,
            }
        )

    def reflect_views(self, views: list[HindsightView], sample: int = 0) -> list[Reflection]:
        """One :class:`Reflection` per view, batched (the method implementations override).

        ``sample`` is the index of the feedback sample being drawn (``0 .. num_samples - 1``):
        sampling reflectors seed on it, so each sample differs and is reproducible.
        """
        raise NotImplementedError

    def cache_key(self, view: HindsightView, sample: int = 0, fingerprint: str | None = None) -> str:
        """The cache key of ``view``: sha256 of the fingerprint, the step input and (for
        non-deterministic reflectors) the sample index."""
        fp = self.fingerprint() if fingerprint is None else fingerprint
        return ReflectionCache.make_key(fp, self.step_input(view), None if self.deterministic else int(sample))

    def reflect(
        self,
        episodes: Sequence[Sequence[dict[str, Any]]],
        sample: int = 0,
        cache: "ReflectionCache | None" = None,
    ) -> list[list[Reflection]]:
        """Reflect on every step of every episode.

        Args:
            episodes: each a list of row dicts of the trajectory dataset, in step order.
            sample: the feedback sample index (see :meth:`reflect_views`).
            cache: a :class:`ReflectionCache`; steps found there are not recomputed, new successful
                answers are added.

        Returns:
            ``out[i][t]`` is the reflection for step ``t`` of ``episodes[i]``.
        """
        grouped = hindsight_views(episodes)
        flat = [view for views in grouped for view in views]
        results: list[Reflection | None] = [None] * len(flat)
        keys: list[str | None] = [None] * len(flat)
        todo = list(range(len(flat)))
        if cache is not None:
            fingerprint = self.fingerprint()
            todo = []
            for i, view in enumerate(flat):
                keys[i] = self.cache_key(view, sample, fingerprint)
                hit = cache.get(keys[i])
                if hit is None:
                    todo.append(i)
                else:
                    results[i] = hit
        if todo:
            answers = self.reflect_views([flat[i] for i in todo], sample=sample)
            if len(answers) != len(todo):
                raise RuntimeError(
                    f"{type(self).__name__}.reflect_views returned {len(answers)} reflections for {len(todo)} views"
                )
            for i, answer in zip(todo, answers):
                results[i] = answer
                if cache is not None and answer.error is None:
                    cache.put(keys[i], answer)
        out, k = [], 0
        for views in grouped:
            out.append(results[k : k + len(views)])
            k += len(views)
        return out

    def __repr__(self) -> str:
        return f"{type(self).__name__}(name={self.name!r})"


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
        """sha256 of ``(fingerprint, step_input, sample)``."""
        payload = _stable_json([fingerprint, step_input, sample])
        return hashlib.sha256(payload.encode("utf-8")).hexdigest()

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
    from .prompting import DEFAULT_MAX_FEEDBACK_CHARS, _cut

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
    groups = _episode_rows(dataset)
    columns = [c for c in dataset.column_names if c not in FEEDBACK_COLUMNS]
    table = dataset.select_columns(columns).to_list() if len(dataset) else []
    order = list(groups.values())
    episodes = [[table[i] for i in rows] for rows in order]
    n = len(dataset)
    feedback = [[""] * num_samples for _ in range(n)]
    raw = [[""] * num_samples for _ in range(n)]
    recommended = [[""] * num_samples for _ in range(n)]
    errors = [0] * n
    optimal = [[] for _ in range(n)]
    first_error = None
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=n * num_samples, desc=f"reflect ({reflector.name})", unit="step")
    runner = make_runner(reflector, cache, worker) if timeout is not None else None
    try:
        for sample in range(num_samples):
            for start, chunk in _chunks(episodes, chunk_steps):
                answers = _reflect_chunk(reflector, chunk, sample, cache, timeout, runner)
                for offset, per_episode in enumerate(answers):
                    indices = order[start + offset]
                    for row_index, reflection in zip(indices, per_episode):
                        text = reflection.feedback or ""
                        feedback[row_index][sample] = _cut(text, max_feedback_chars) if text else ""
                        raw[row_index][sample] = (reflection.raw or "")[:MAX_RAW_CHARS]
                        recommended[row_index][sample] = reflection.recommended_action or ""
                        errors[row_index] += int(reflection.error is not None)
                        if reflection.optimal_actions and not optimal[row_index]:
                            optimal[row_index] = list(reflection.optimal_actions)
                        if reflection.error is not None and first_error is None:
                            first_error = reflection.error
                if bar is not None:
                    bar.update(sum(len(rows) for rows in chunk))
    finally:
        if runner is not None:
            runner.close()
        if bar is not None:
            bar.close()
    if first_error is not None:
        warnings.warn(f"reflector {reflector.name}: {sum(errors)} of {n * num_samples} step samples failed and get no "
                      f"feedback (first error: {first_error})")
    present = [c for c in FEEDBACK_COLUMNS if c in dataset.column_names]
    out = dataset.remove_columns(present) if present else dataset
    values = {"feedback": feedback, "feedback_raw": raw, "feedback_action": recommended, "reflector_errors": errors,
              "optimal_actions": optimal}
    for name, feature in FEEDBACK_COLUMNS.items():
        out = out.add_column(name, values[name], feature=feature)
    return out
