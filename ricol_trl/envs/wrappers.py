"""Behaviour every text environment shares, written once as wrappers (Gymnasium's manner).

* :class:`OrderEnforcing` -- ``step`` before ``reset``, or after the episode ended, raises
  ``RuntimeError`` (a rollout bug, never a silent extra step). :func:`~ricol_trl.envs.make_env`
  puts it around every environment it builds.
* :class:`TimeLimit` -- truncates an episode after ``max_episode_steps`` steps (on top of the
  environment's own limit); the rollout's ``max_episode_steps`` is this wrapper. An environment
  that scores an episode only at its end (:class:`~ricol_trl.envs.trl_environment.TRLEnvironmentAdapter`)
  defines ``on_truncation() -> (reward, info)``: ``TimeLimit`` calls it on the step it cuts, and
  adds the reward and info to that step, so a cut episode is scored too.
* :class:`ExpertStart` -- a reverse curriculum: after each ``reset`` a planner on the true state
  plays the first ``k`` steps of a shortest solution, and the episode starts from there
  (``RICOLConfig.expert_start``; :func:`ricol_trl.experts.expert_start` builds it).

A wrapper passes every attribute it does not define through to the environment it wraps
(``env.actions``, ``env.max_steps``, ``env.state()``); ``env.unwrapped`` is the innermost one.
Attributes are set on the wrapper, not passed through: set state on ``env.unwrapped``.
"""

from __future__ import annotations

import math
import random
from typing import Any, Callable

__all__ = ["TextEnvWrapper", "OrderEnforcing", "TimeLimit", "ExpertStart"]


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


class ExpertStart(TextEnvWrapper):
    """Start each episode part-way along a planner's shortest solution.

    After the wrapped environment's ``reset(seed)``, ``solve(state)`` -- a planner on the true
    state ``info["state"]``, returning ``(distance, actions)``: the length of a shortest solution
    (``None`` when it finds none) and the actions that start one -- gives the solution's length
    ``L`` from the reset state. ``k`` is drawn uniformly from ``0 ... min(floor(fraction * L), L - 1)``
    (so the mission is never complete when the policy takes over), under a generator seeded by
    ``(seed, reset seed)``: the same reset seed starts at the same state. The planner then plays
    ``k`` steps (the first of its actions each time) and ``reset`` returns the observation and info
    of the state they reach, with ``info["expert_start_steps"] = k``. Those ``k`` steps are not the
    policy's and are not returned as steps; a :class:`TimeLimit` outside this wrapper counts only
    the policy's steps. Where the planner finds no solution, ``k`` is 0.

    The planner reads the true state: a run with this wrapper has privileged start states, what
    the policy *learns from* is still whatever its reflector knows.
    """

    def __init__(self, env: Any, solve: Callable[[dict], tuple[int | None, list[str]]], fraction: float, seed: int = 0):
        if not 0.0 <= fraction <= 1.0:   # NaN fails the comparison too
            raise ValueError(f"fraction must lie in [0, 1], got {fraction}")
        super().__init__(env)
        self.solve = solve
        self.fraction = float(fraction)
        self.seed = int(seed)

    def reset(self, seed: int | None = None) -> tuple[str, dict[str, Any]]:
        observation, info = self.env.reset(seed=seed)
        if not isinstance(info.get("state"), dict):
            raise ValueError(f"ExpertStart needs the true state in reset's info['state'] ({self.env_id} gives none)")
        distance, actions = self.solve(info["state"])
        most = 0 if not distance else min(math.floor(self.fraction * distance), distance - 1)
        steps = random.Random(f"expert-start:{self.seed}:{seed}").randint(0, most) if most > 0 else 0
        played = 0
        while played < steps and actions:   # no actions: the planner lost its way, start here
            observation, _, terminated, truncated, info = self.env.step(actions[0])
            played += 1
            if terminated or truncated:   # never for a right planner (k < L): start afresh, unplayed
                observation, info = self.env.reset(seed=seed)
                played = 0
                break
            if played < steps:   # the planner runs once per state, only where another step follows
                _, actions = self.solve(info["state"])
        return observation, {**info, "expert_start_steps": played}
