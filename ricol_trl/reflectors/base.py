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

The cache of reflections is in :mod:`.cache`, the reflection of a whole dataset in :mod:`.dataset`.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import asdict, dataclass, field
from typing import TYPE_CHECKING, Any, Sequence

if TYPE_CHECKING:
    from .cache import ReflectionCache

__all__ = ["Reflection", "HindsightView", "Reflector", "ScriptedReflector", "hindsight_views", "action_of", "stable_json",
           "make_cache_key"]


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


def action_of(row: dict[str, Any]) -> str:
    """The action a trajectory row played (``action_played``, else the answer ``action``)."""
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
        return action_of(self.row)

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
        return [action_of(r) for r in self.rows[1:]]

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


def stable_json(value: Any) -> str:
    """``value`` as canonical JSON (sorted keys, no spaces): the text fingerprints and keys hash."""
    return json.dumps(value, sort_keys=True, separators=(",", ":"), ensure_ascii=False, default=str)


def make_cache_key(fingerprint: str, step_input: str, sample: int | None = None) -> str:
    """The cache key of one reflection: sha256 of ``(fingerprint, step_input, sample)``."""
    return hashlib.sha256(stable_json([fingerprint, step_input, sample]).encode("utf-8")).hexdigest()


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
        return stable_json({"name": self.name, "class": type(self).__qualname__})

    def step_input(self, view: HindsightView) -> str:
        """The exact inputs the reflector sees for ``view`` (default: the mission and the rows'
        observations, actions, rewards and outcome from step ``t`` on)."""
        return stable_json(
            {
                "mission": view.mission,
                "steps": [
                    [r.get("step"), r.get("observation"), action_of(r), r.get("reward"), r.get("next_observation")]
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
        return make_cache_key(fp, self.step_input(view), None if self.deterministic else int(sample))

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


class ScriptedReflector(Reflector):
    """A reflector written as code that reads the true state (``env_state``): the scripted experts.

    Each step's reflection depends on that step's row alone, so :meth:`reflect_views` is
    :meth:`reflect_row` over the views. Subclasses implement :meth:`reflect_row` and
    :meth:`feedback_for` (the feedback that recommends a given action, right or wrong: how
    :class:`~ricol_trl.reflectors.NoisyReflector` writes wrong feedback that reads like the right
    one) and describe what changes their answers in :meth:`settings`; the fingerprint is the
    name, the wording :attr:`version` and those settings.
    """

    deterministic = True
    #: Bumped whenever the expert or its wording changes (part of the cache key).
    version = 1

    def settings(self) -> dict[str, Any]:
        """What, besides the name and version, changes the answers (default: nothing)."""
        return {}

    def fingerprint(self) -> str:
        """Name, wording version and settings."""
        return json.dumps({"name": self.name, "version": self.version, **self.settings()}, sort_keys=True, default=str)

    def step_input(self, view: HindsightView) -> str:
        """What the expert reads: the state at step t and the action taken there."""
        return json.dumps([view.row.get("env_state", ""), action_of(view.row)])

    @staticmethod
    def state_of(row: dict[str, Any]) -> dict[str, Any] | None:
        """The row's decoded ``env_state`` (``None`` when it has none)."""
        text = row.get("env_state") or ""
        if not text:
            return None
        return json.loads(text) if isinstance(text, str) else dict(text)

    def reflect_row(self, row: dict[str, Any]) -> Reflection:
        """The reflection for one row (its step)."""
        raise NotImplementedError

    def feedback_for(self, row: dict[str, Any], recommended_action: str) -> str:
        """The feedback text for the row's state recommending ``recommended_action``."""
        raise NotImplementedError

    def reflect_views(self, views: list[HindsightView], sample: int = 0) -> list[Reflection]:
        """:meth:`reflect_row` of every view's step (the expert needs only step t)."""
        return [self.reflect_row(view.row) for view in views]
