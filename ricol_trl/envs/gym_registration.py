"""Expose ricol-trl text environments under Gymnasium ids.

``gymnasium.make("ricol_trl/BabyAI-Text-goto-v0")`` returns a :class:`TextGymEnv`: a real
``gymnasium.Env`` whose observations are the environment's text and whose actions are an index
into the action set (``Discrete``) or, for free-text games, a string. Importing
:mod:`ricol_trl.envs.babyai` (or any family module) registers its ids.
"""

from __future__ import annotations

from typing import Any

import gymnasium
from gymnasium import spaces

MAX_TEXT_LENGTH = 8192


class TextGymEnv(gymnasium.Env):
    """A Gymnasium view of a text environment built by :func:`ricol_trl.envs.make_env`.

    Args:
        text_env_id: the ricol-trl id, e.g. ``"babyai/goto"``.
        **kwargs: passed to the environment's constructor.

    ``step`` accepts an action index (``Discrete`` space) or the action text itself.
    ``info["mission"]`` carries the episode's goal and ``info["instruction"]`` the system prompt.
    """

    metadata = {"render_modes": []}

    def __init__(self, text_env_id: str, **kwargs: Any):
        from . import make_env

        self.text_env = make_env(text_env_id, **kwargs)
        self.observation_space = spaces.Text(MAX_TEXT_LENGTH)
        actions = self.text_env.actions
        self.action_space = spaces.Discrete(len(actions)) if actions else spaces.Text(MAX_TEXT_LENGTH)

    def _with_context(self, info: dict[str, Any]) -> dict[str, Any]:
        info = dict(info)
        info.setdefault("mission", self.text_env.mission)
        info.setdefault("instruction", self.text_env.instruction)
        return info

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        observation, info = self.text_env.reset(seed=seed)
        return observation, self._with_context(info)

    def step(self, action: Any):
        actions = self.text_env.actions
        if actions and not isinstance(action, str):
            action = actions[int(action)]
        observation, reward, terminated, truncated, info = self.text_env.step(action)
        return observation, reward, terminated, truncated, self._with_context(info)

    def close(self):
        self.text_env.close()


def register_gymnasium(gym_id: str, text_env_id: str, **kwargs: Any) -> None:
    """Register ``gym_id`` (e.g. ``"ricol_trl/BabyAI-Text-goto-v0"``) for ``gymnasium.make``."""
    if gym_id in gymnasium.registry:
        return
    gymnasium.register(
        id=gym_id,
        entry_point="ricol_trl.envs.gym_registration:TextGymEnv",
        kwargs={"text_env_id": text_env_id, **kwargs},
        disable_env_checker=True,
    )
