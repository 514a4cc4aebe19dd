"""BabaIsAI as a ricol-trl text environment (BALROG's observation text and episode rules)."""

from __future__ import annotations

from typing import Any

import numpy as np

from ..base import TextEnv
from .engine import ACTIONS, MAX_STEPS, BabaIsAIGame
from .levels import LEVEL_IDS, generate_level
from .text import ACTION_DESCRIPTIONS, instruction_text, observation_text, reset_observation_text

__all__ = ["BabaIsAIEnv", "DEFAULT_MISSION"]

DEFAULT_MISSION = "win the level"


class BabaIsAIEnv(TextEnv):
    """One BALROG BabaIsAI level as a text environment.

    Args:
        level: one of :data:`~ricol_trl.envs.babaisai.levels.LEVEL_IDS` (e.g. ``"goto_win"``).
        max_steps: the step limit (BALROG: 100); a win on step ``t`` pays ``1 - 0.9 * t / max_steps``.
        max_episode_steps: optional cap on the total steps of an episode. BALROG has none: when a
            step leaves no object YOU, it generates a new level and the step counter restarts, so
            an episode can in principle go on for ever; set this to stop it (``truncated``).

    Actions are ``idle, up, right, down, left``; text that names none of them plays ``idle`` and
    the next observation starts with a notice (``info["valid_action"]`` is then ``False``).

    ``info`` from :meth:`reset` and :meth:`step` carries ``state`` (a JSON snapshot, see
    :meth:`BabaIsAIGame.to_state`), ``action_played``, ``valid_action``, ``success``, ``step``
    (the level's step counter), ``episode_step``, ``won`` (this step won) and ``you_reset`` (the
    step broke every YOU rule and a new level was generated; ``broken_state`` then holds the state
    before that reset).
    """

    actions = list(ACTIONS)
    action_descriptions = list(ACTION_DESCRIPTIONS)
    fallback_action = "idle"

    def __init__(self, level: str = "goto_win", max_steps: int = MAX_STEPS, max_episode_steps: int | None = None):
        if level not in LEVEL_IDS:
            raise ValueError(f"unknown BabaIsAI level {level!r}; known: {LEVEL_IDS}")
        self.level = level
        self.env_id = f"babaisai/{level}"
        self.max_steps = int(max_steps)
        self.max_episode_steps = max_episode_steps
        self.mission = DEFAULT_MISSION
        self.game: BabaIsAIGame | None = None
        self._rng: np.random.RandomState | None = None
        self._success = False
        self._episode_step = 0

    @property
    def instruction(self) -> str:
        """The system prompt: game explanation, actions, tips (generic), then the goal."""
        return instruction_text(self.actions, self.action_descriptions, self.mission)

    # -- episode ---------------------------------------------------------------------------
    def reset(self, seed: int | None = None) -> tuple[str, dict[str, Any]]:
        """Generate the level from ``RandomState(seed)`` (same seed, same level as BALROG's).

        ``seed=None`` continues this env's own random stream (fresh entropy the first time).
        numpy's global RNG is never used.
        """
        if seed is not None or self._rng is None:
            self._rng = np.random.RandomState(seed)
        self.game = self._new_level()
        self._success = False
        self._episode_step = 0
        info = self._info(action_played=None, valid=True, won=False)
        return observation_text(self.game), info

    def _new_level(self) -> BabaIsAIGame:
        # BALROG regenerates while the new level has no YOU object (never happens in these levels).
        while True:
            game = generate_level(self.level, self._rng, max_steps=self.max_steps)
            if game.reference_position() is not None:
                return game

    def play(self, index: int) -> tuple[str, float, bool, bool, dict[str, Any]]:
        """Play ``actions[index]``; return observation, reward, terminated, truncated, info."""
        played = self.actions[index]
        reward, done, won = self.game.step(index)
        self._episode_step += 1
        self._success = self._success or won
        extra: dict[str, Any] = {}
        if self.game.reference_position() is None:
            broken = self.game
            self.game = self._new_level()
            text = reset_observation_text(broken, self.game)
            extra = {"you_reset": True, "broken_state": broken.to_state()}
        else:
            text = observation_text(self.game)
        terminated = bool(won)
        truncated = bool(done and not won)
        if self.max_episode_steps is not None and self._episode_step >= self.max_episode_steps and not terminated:
            truncated = True
        info = self._info(action_played=played, valid=True, won=won)
        info.update(extra)
        return text, float(reward), terminated, truncated, info

    def _info(self, action_played: str | None, valid: bool, won: bool) -> dict[str, Any]:
        return {
            "state": self.game.to_state(),
            "action_played": action_played,
            "valid_action": valid,
            "success": self._success,
            "won": bool(won),
            "step": self.game.step_count,
            "episode_step": self._episode_step,
            "you_reset": False,
        }

    # -- restoring -------------------------------------------------------------------------
    def restore(self, state: dict[str, Any] | str) -> str:
        """Continue from a recorded ``info["state"]``; return that state's observation text.

        The random stream (used only if a later step breaks every YOU rule) is left as it is.
        """
        self.game = BabaIsAIGame.from_state(state)
        if self.game.level is None:
            self.game.level = self.level
        if self._rng is None:
            self._rng = np.random.RandomState()
        self._success = False
        return observation_text(self.game)

    @classmethod
    def from_state(cls, state: dict[str, Any] | str, **kwargs: Any) -> "BabaIsAIEnv":
        """A new env positioned at a recorded ``info["state"]`` (its level id taken from the state)."""
        game = BabaIsAIGame.from_state(state)
        level = kwargs.pop("level", None)
        level = game.level if game.level in LEVEL_IDS else (level or "goto_win")
        kwargs.setdefault("max_steps", game.max_steps)
        env = cls(level=level, **kwargs)
        env.restore(state)
        return env

    def render_png(self, path: str | None = None) -> bytes:
        """A PNG picture of the current state (see :func:`ricol_trl.envs.babaisai.render.render_png`)."""
        from .render import render_png

        return render_png(self.game, path)
