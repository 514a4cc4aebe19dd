"""``check_text_env``: does an environment keep the text-environment protocol (like Gymnasium's ``check_env``)?

It plays the environment and checks what the rollout, the reflectors and the trainer rely on,
raising :class:`TextEnvCheckError` that names the first broken rule:

* the protocol's attributes (``reset``, ``step``, ``mission``, ``actions``, ``instruction``), and a
  well-formed action set (:func:`~ricol_trl.envs.validate_action_set`);
* ``step`` before ``reset`` raises ``RuntimeError``;
* ``reset(seed)`` is deterministic (same first observation and true state for the same seed);
  the instruction names the mission; ``info["state"]``, when given, is JSON-serialisable;
* text that names no action is not an error: it plays the fallback action, says so in the
  observation and reports ``info["valid_action"] = False`` and the ``action_played``;
* every step returns ``(str, float, bool, bool, dict)`` with a finite reward, and a random
  episode ends (terminated or truncated) within ``max_steps`` when the environment has one;
* ``step`` after the episode ended raises ``RuntimeError``.
"""

from __future__ import annotations

import json
import math
import random
from typing import Any, Iterable

from .base import is_text_env, validate_action_set

__all__ = ["check_text_env", "TextEnvCheckError"]

NO_ACTION = "jump over the moon"   # text that names no action of any built-in environment


class TextEnvCheckError(AssertionError):
    """An environment broke a rule of the text-environment protocol (the message says which)."""


def _require(condition: bool, message: str) -> None:
    if not condition:
        raise TextEnvCheckError(message)


def _step_result(result: Any, where: str) -> tuple[str, float, bool, bool, dict]:
    _require(isinstance(result, tuple) and len(result) == 5,
             f"{where}: step must return (observation, reward, terminated, truncated, info)")
    observation, reward, terminated, truncated, info = result
    _require(isinstance(observation, str), f"{where}: the observation must be text, got {type(observation).__name__}")
    _require(isinstance(reward, (int, float)) and not isinstance(reward, bool) and math.isfinite(reward),
             f"{where}: the reward must be a finite number, got {reward!r}")
    _require(isinstance(terminated, bool) and isinstance(truncated, bool), f"{where}: terminated and truncated must be bools")
    _require(isinstance(info, dict), f"{where}: info must be a dict")
    if "state" in info:
        try:
            json.dumps(info["state"])
        except (TypeError, ValueError) as error:
            raise TextEnvCheckError(f"{where}: info['state'] must be JSON-serialisable ({error})") from None
    return observation, float(reward), terminated, truncated, info


def _must_refuse_a_step(env: Any, actions: list[str], message: str) -> None:
    """A step outside an episode (before ``reset``, after its end) must raise ``RuntimeError``."""
    try:
        env.step(actions[0] if actions else "look")
    except RuntimeError:
        return
    raise TextEnvCheckError(message)


def check_text_env(env: Any, seeds: Iterable[int] = (0, 1), max_episode_steps: int | None = None) -> None:
    """Check ``env`` against the text-environment protocol; raise :class:`TextEnvCheckError` naming
    the first rule it breaks (see the module docstring). Plays one random episode per seed (its
    actions drawn from ``random.Random(seed)``), capped at ``max_episode_steps`` or the
    environment's ``max_steps``."""
    name = getattr(env, "env_id", type(env).__name__)
    _require(is_text_env(env), f"{name}: needs reset, step, mission, actions and instruction")
    actions = list(env.actions)
    if actions:
        try:
            validate_action_set(actions)
        except ValueError as error:
            raise TextEnvCheckError(f"{name}: {error}") from None
    _must_refuse_a_step(env, actions, f"{name}: step before reset must raise RuntimeError")
    cap = max_episode_steps if max_episode_steps is not None else getattr(env, "max_steps", None)
    for seed in seeds:
        where = f"{name} (seed {seed})"
        first, info = env.reset(seed=seed)
        _require(isinstance(first, str) and isinstance(info, dict), f"{where}: reset must return (observation text, info dict)")
        again, info_again = env.reset(seed=seed)
        _require(again == first and info_again.get("state") == info.get("state"),
                 f"{where}: reset must be deterministic under its seed")
        _require(env.mission and env.mission in env.instruction, f"{where}: the instruction must state the mission")
        if actions:
            observation, _, terminated, truncated, info = _step_result(env.step(NO_ACTION), f"{where}, text naming no action")
            _require(info.get("valid_action") is False, f"{where}: text naming no action must report valid_action=False")
            _require(info.get("action_played") in actions, f"{where}: text naming no action must report the action_played")
            _require("not a valid action" in observation, f"{where}: the observation must say the answer was not a valid action")
            env.reset(seed=seed)
        rng, steps, done = random.Random(seed), 0, False
        while not done:
            action = rng.choice(actions) if actions else "look"
            _, _, terminated, truncated, info = _step_result(env.step(action), f"{where}, step {steps}")
            steps += 1
            done = terminated or truncated
            if actions:
                _require(info.get("valid_action", True) is True, f"{where}: a listed action must be valid")
            if cap is not None:
                _require(done or steps < cap, f"{where}: the episode must end by its step cap ({cap})")
        _must_refuse_a_step(env, actions, f"{where}: step after the episode ended must raise RuntimeError")
