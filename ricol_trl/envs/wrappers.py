"""Behaviour every text environment shares, written once as wrappers (Gymnasium's manner).

* :class:`OrderEnforcing` -- ``step`` before ``reset``, or after the episode ended, raises
  ``RuntimeError`` (a rollout bug, never a silent extra step). :func:`~ricol_trl.envs.make_env`
  puts it around every environment it builds.
* :class:`TimeLimit` -- truncates an episode after ``max_episode_steps`` steps (on top of the
  environment's own limit); the rollout's ``max_episode_steps`` is this wrapper. An environment
  that scores an episode only at its end (:class:`~ricol_trl.envs.trl_environment.TRLEnvironmentAdapter`)
  defines ``on_truncation() -> (reward, info)``: ``TimeLimit`` calls it on the step it cuts, and
  adds the reward and info to that step, so a cut episode is scored too.

A wrapper passes every attribute it does not define through to the environment it wraps
(``env.actions``, ``env.max_steps``, ``env.state()``); ``env.unwrapped`` is the innermost one.
Attributes are set on the wrapper, not passed through: set state on ``env.unwrapped``.
"""

from __future__ import annotations

from typing import Any

__all__ = ["TextEnvWrapper", "OrderEnforcing", "TimeLimit"]


class TextEnvWrapper:
    """Wraps a text environment; what it does not define is the wrapped environment's."""

    def __init__(self, env: Any):
        self.env = env

    def __getattr__(self, name: str) -> Any:   # only for names not found on the wrapper itself
        if name.startswith("__") or name == "env":
            raise AttributeError(name)
        return getattr(self.env, name)

    @property
    def env_id(self) -> str:
        """The wrapped environment's id (its class name when it has none)."""
        return getattr(self.env, "env_id", type(self.unwrapped).__name__)

    @property
    def unwrapped(self) -> Any:
        """The innermost environment."""
        return getattr(self.env, "unwrapped", self.env)

    def reset(self, seed: int | None = None) -> tuple[str, dict[str, Any]]:
        return self.env.reset(seed=seed)

    def step(self, action: str) -> tuple[str, float, bool, bool, dict[str, Any]]:
        return self.env.step(action)

    def close(self) -> None:
        close = getattr(self.env, "close", None)
        if close is not None:
            close()

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.env!r})"


class OrderEnforcing(TextEnvWrapper):
    """``step`` only inside an episode: before the first ``reset`` and after the episode ended
    (terminated or truncated) it raises ``RuntimeError``."""

    def __init__(self, env: Any):
        super().__init__(env)
        self._phase = "new"   # "new" (never reset), "running", "over"

    def reset(self, seed: int | None = None) -> tuple[str, dict[str, Any]]:
        out = self.env.reset(seed=seed)
        self._phase = "running"
        return out

    def restore(self, *args: Any, **kwargs: Any) -> Any:
        """The environment's ``restore`` (continue from a recorded state): an episode is running."""
        out = self.env.restore(*args, **kwargs)
        self._phase = "running"
        return out

    def step(self, action: str) -> tuple[str, float, bool, bool, dict[str, Any]]:
        if self._phase == "new":
            raise RuntimeError("call reset() before step()")
        if self._phase == "over":
            raise RuntimeError("the episode is over; call reset()")
        observation, reward, terminated, truncated, info = self.env.step(action)
        if terminated or truncated:
            self._phase = "over"
        return observation, reward, terminated, truncated, info


class TimeLimit(TextEnvWrapper):
    """Truncate the episode after ``max_episode_steps`` steps unless it terminated at that step.

    When it cuts an episode the environment did not end itself, and the environment has an
    ``on_truncation()`` method, its ``(reward, info)`` is added to that last step: the environment
    learns that its episode ended here and scores it (see the module docstring)."""

    def __init__(self, env: Any, max_episode_steps: int):
        if max_episode_steps < 1:
            raise ValueError(f"max_episode_steps must be >= 1, got {max_episode_steps}")
        super().__init__(env)
        self.max_episode_steps = int(max_episode_steps)
        self._steps = 0

    def reset(self, seed: int | None = None) -> tuple[str, dict[str, Any]]:
        self._steps = 0
        return self.env.reset(seed=seed)

    def step(self, action: str) -> tuple[str, float, bool, bool, dict[str, Any]]:
        observation, reward, terminated, truncated, info = self.env.step(action)
        self._steps += 1
        if self._steps >= self.max_episode_steps and not terminated:
            if not truncated:
                # the environment cannot know that this step is its last one: tell it, so one that
                # reads its reward at the episode's end (a TRL environment's get_reward) still does
                settle = getattr(self.env, "on_truncation", None)
                if callable(settle):
                    extra_reward, extra_info = settle()
                    reward, info = reward + extra_reward, {**info, **extra_info}
            truncated = True
        return observation, reward, terminated, truncated, info
