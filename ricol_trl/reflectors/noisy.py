"""Deliberately wrong feedback at a chosen rate (the paper's section 6.6 robustness test)."""

from __future__ import annotations

import hashlib
import json
import random
from typing import Any, Sequence

from .base import Reflection, Reflector, hindsight_views
from .cache import ReflectionCache

__all__ = ["NoisyReflector"]


class NoisyReflector(Reflector):
    """Wrap a reflector and replace a step's feedback by a wrong one with probability
    ``1 - accuracy``.

    Args:
        base: the reflector whose feedback is corrupted.
        accuracy: probability that a step keeps its feedback (the paper: RICOL still learns with
            0.7).
        seed: the noise seed. Whether step ``t`` of episode ``e`` is flipped in sample ``k``, and
            how, depends only on ``(seed, e, t, k)``: the same under any batching, reproducible
            across runs.
        wrong: how a wrong action is drawn when the base recommends one: ``"non_optimal"``
            (default) draws uniformly among the actions outside the base's ``optimal_actions``
            (falling back to any other action when every action is optimal or the set is unknown),
            so that a flipped step is really wrong; ``"different"`` draws uniformly among all
            actions but the recommended one (which may draw another optimal action when there are
            ties).

    Flipping, by kind of base:

    * the base phrases a named action (it has ``feedback_for(row, action)``: the scripted
      experts, :class:`~ricol_trl.reflectors.BabyAITrajectoryReflector`), the reflection sets
      ``recommended_action`` and the row has an action set:
      the step recommends a wrong action, written with the base's own phrasing
      (``base.feedback_for(row, wrong_action)``), so wrong feedback reads like right feedback;
    * otherwise (free-text reflectors): the step gets the feedback of another step of the same
      call (drawn uniformly among those with a different, non-empty feedback).

    Steps without feedback are never flipped. A flipped :class:`Reflection` has ``flipped=True``,
    the wrong ``recommended_action``, and ``raw`` = JSON of the original feedback and raw answer.
    The base's reflections are cached (when a cache is given) under the base's own key; the noise
    is recomputed, cheaply and identically, on every call.
    """

    deterministic = False  # the flips depend on the sample index

    def __init__(self, base: Reflector, accuracy: float, seed: int = 0, wrong: str = "non_optimal"):
        if not 0.0 <= float(accuracy) <= 1.0:
            raise ValueError(f"accuracy must be in [0, 1], got {accuracy!r}")
        if wrong not in ("non_optimal", "different"):
            raise ValueError(f"wrong must be 'non_optimal' or 'different', got {wrong!r}")
        self.base = base
        self.accuracy = float(accuracy)
        self.seed = int(seed)
        self.wrong = wrong
        self.name = f"noisy({base.name},{self.accuracy:g})"

    def fingerprint(self) -> str:
        """The base's fingerprint plus accuracy, seed and wrong-action rule."""
        return json.dumps(
            {"name": "noisy", "base": self.base.fingerprint(), "accuracy": self.accuracy, "seed": self.seed, "wrong": self.wrong},
            sort_keys=True,
        )

    def step_input(self, view) -> str:
        """The base's step input."""
        return self.base.step_input(view)

    def _rng(self, episode_id: str, step: int, sample: int) -> random.Random:
        material = json.dumps([self.seed, str(episode_id), int(step), int(sample)]).encode()
        return random.Random(int.from_bytes(hashlib.sha256(material).digest()[:8], "little"))

    def _wrong_action(self, rng: random.Random, actions: Sequence[str], reflection: Reflection) -> str | None:
        recommended = reflection.recommended_action
        others = [a for a in actions if a != recommended]
        if self.wrong == "non_optimal" and reflection.optimal_actions:
            wrong = [a for a in others if a not in reflection.optimal_actions]
            if wrong:
                others = wrong
        return rng.choice(others) if others else None

    def corrupt(self, views: Sequence[Any], reflections: Sequence[Reflection], sample: int = 0) -> list[Reflection]:
        """Apply the noise to ``reflections``, the base's answers for the hindsight ``views``
        (flat lists of the same length)."""
        pool = [(i, r.feedback) for i, r in enumerate(reflections) if r.feedback]
        out = []
        for i, (view, reflection) in enumerate(zip(views, reflections)):
            rng = self._rng(view.episode_id, view.step, sample)
            flip = rng.random() >= self.accuracy
            if not flip or not reflection.feedback:
                out.append(reflection)
                continue
            original = json.dumps({"original_feedback": reflection.feedback, "original_raw": reflection.raw})
            actions = view.actions
            # any reflector that phrases a named action (the scripted experts, the trajectory
            # reflector) gets its wrong label in its own words
            feedback_for = getattr(self.base, "feedback_for", None)
            if reflection.recommended_action is not None and actions and feedback_for is not None:
                wrong = self._wrong_action(rng, actions, reflection)
                if wrong is not None:
                    out.append(
                        Reflection(
                            feedback=feedback_for(view.row, wrong),
                            raw=original,
                            error=reflection.error,
                            recommended_action=wrong,
                            optimal_actions=reflection.optimal_actions,
                            flipped=True,
                        )
                    )
                    continue
            candidates = [f for (j, f) in pool if j != i and f != reflection.feedback]
            if not candidates:
                out.append(reflection)
                continue
            out.append(
                Reflection(
                    feedback=rng.choice(candidates),
                    raw=original,
                    error=reflection.error,
                    recommended_action=None,
                    optimal_actions=reflection.optimal_actions,
                    flipped=True,
                )
            )
        return out

    def reflect(self, episodes, sample: int = 0, cache: ReflectionCache | None = None) -> list[list[Reflection]]:
        """The base's reflections (cached under the base's key), then the noise."""
        grouped = hindsight_views(episodes)
        base = self.base.reflect(episodes, sample=sample, cache=cache)
        flat_views = [v for per in grouped for v in per]
        noisy = self.corrupt(flat_views, [r for per in base for r in per], sample=sample)
        out, k = [], 0
        for per in grouped:
            out.append(noisy[k : k + len(per)])
            k += len(per)
        return out

    def reflect_views(self, views, sample: int = 0) -> list[Reflection]:
        """The base's reflections of ``views`` (uncached), then the noise."""
        return self.corrupt(views, self.base.reflect_views(list(views), sample=sample), sample=sample)

    def __repr__(self) -> str:
        return f"NoisyReflector({self.base!r}, accuracy={self.accuracy}, seed={self.seed})"
