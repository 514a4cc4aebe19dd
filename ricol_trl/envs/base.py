"""The text-environment protocol every ricol-trl environment implements.

It is Gymnasium's ``reset`` / ``step`` contract with text in place of arrays:

* ``reset(seed=None) -> (observation: str, info: dict)``
* ``step(action: str) -> (observation: str, reward: float, terminated: bool, truncated: bool, info: dict)``

plus three attributes a language agent needs to be prompted:

* ``mission`` -- the goal of the current episode in words (``""`` when the game has none),
* ``actions`` -- the finite action set as a list of strings, or ``None`` for free-text games,
* ``instruction`` -- the game's instructions for the agent (rules, actions with one-line
  descriptions, tips, and the mission), used as the system prompt.

``info`` returned by ``reset`` and ``step`` may carry, by convention:

* ``"state"``: a JSON-serialisable snapshot of the true environment state after the call (what a
  scripted hindsight reflector needs: agent pose, grid, ...). The rollout engine stores it.
* ``"action_played"``: the action actually executed (differs from the input for invalid text).
* ``"valid_action"``: whether the input text was a valid action.
* ``"success"``: whether the episode has been won.

Anything with these methods and attributes is an environment; subclassing :class:`TextEnv` is a
convenience, not a requirement (the protocol is checked structurally by :func:`is_text_env`).
"""

from __future__ import annotations

from typing import Any, Callable

__all__ = ["TextEnv", "GymnasiumTextEnv", "is_text_env", "parse_action", "resolve_action", "validate_action_set", "invalid_action_notice",
           "steps_text"]


class TextEnv:
    """Base class for text environments (see the module docstring for the protocol).

    Subclasses implement :meth:`reset` and :meth:`play` (one action of the finite set, by index)
    and set :attr:`mission`, :attr:`actions` and :attr:`instruction`; :meth:`step` turns the
    agent's text into that index, the same way for every environment. A free-text game
    (``actions = None``) implements :meth:`step` itself. ``env_id`` names the environment in
    datasets and logs.
    """

    env_id: str = "text-env"
    mission: str = ""
    actions: list[str] | None = None
    #: One-line description per action, in the order of :attr:`actions` (used in prompts).
    action_descriptions: list[str] | None = None
    #: The default action played when the input text matches no action (``None``: raise).
    fallback_action: str | None = None

    @property
    def instruction(self) -> str:
        """The system prompt: game rules, actions with descriptions, tips and the mission."""
        lines = []
        if self.mission:
            lines.append(f"Your goal: {self.mission}.")
        if self.actions:
            lines.append("Actions:")
            descriptions = self.action_descriptions or [""] * len(self.actions)
            for action, description in zip(self.actions, descriptions):
                lines.append(f"- {action}: {description}" if description else f"- {action}")
        return "\n".join(lines)

    def reset(self, seed: int | None = None) -> tuple[str, dict[str, Any]]:
        """Start a new episode; return the first observation text and an info dict."""
        raise NotImplementedError

    def step(self, action: str) -> tuple[str, float, bool, bool, dict[str, Any]]:
        """Play ``action`` (text); return observation, reward, terminated, truncated, info.

        The text plays the action it names (:func:`parse_action`). Text naming none plays
        :attr:`fallback_action`, the next observation starts with a notice naming the action
        played instead, and ``info["valid_action"]`` is ``False``; without a fallback it raises
        ``ValueError``. ``info["action_played"]`` is the action played.
        """
        if self.actions is None:
            raise NotImplementedError(f"{type(self).__name__} has no finite action set: it implements step itself")
        index, valid = resolve_action(action, self.actions, self.fallback_action)
        text, reward, terminated, truncated, info = self.play(index)
        if not valid:
            text = invalid_action_notice(action if isinstance(action, str) else repr(action), self.actions[index]) + "\n" + text
        info = dict(info)
        info.update(action_played=self.actions[index], valid_action=valid)
        return text, reward, terminated, truncated, info

    def play(self, index: int) -> tuple[str, float, bool, bool, dict[str, Any]]:
        """Play ``actions[index]``; return observation, reward, terminated, truncated, info."""
        raise NotImplementedError

    def close(self) -> None:
        """Release resources (no-op by default)."""

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def is_text_env(obj: Any) -> bool:
    """Whether ``obj`` implements the text-environment protocol (structurally)."""
    return all(hasattr(obj, name) for name in ("reset", "step", "mission", "actions", "instruction"))


class GymnasiumTextEnv(TextEnv):
    """Wrap a Gymnasium environment with a discrete action space as a text environment.

    Args:
        env: a ``gymnasium.Env`` whose ``action_space`` is ``Discrete(n)``.
        actions: the text name of each discrete action, ``len(actions) == n``.
        observation_to_text: turns a Gymnasium observation (and the env) into text:
            ``observation_to_text(observation, env) -> str``.
        mission: the goal, a string or ``mission(observation, env) -> str`` evaluated at each reset.
        action_descriptions: optional one-line description per action.
        fallback_action: action played for text that names no action; ``None`` raises ``ValueError``.
        env_id: name used in datasets and logs.

    Invalid action text plays ``fallback_action`` and the next observation starts with a notice
    naming the action played instead; ``info["valid_action"]`` is ``False`` for that step.
    """

    def __init__(
        self,
        env: Any,
        actions: list[str],
        observation_to_text: Callable[[Any, Any], str],
        mission: str | Callable[[Any, Any], str] = "",
        action_descriptions: list[str] | None = None,
        fallback_action: str | None = None,
        env_id: str | None = None,
    ):
        n = getattr(env.action_space, "n", None)
        if n is None:
            raise TypeError("GymnasiumTextEnv needs a Discrete action space")
        if len(actions) != int(n):
            raise ValueError(f"{len(actions)} action names given for a Discrete({n}) action space")
        validate_action_set(actions)
        if fallback_action is not None and fallback_action not in actions:
            raise ValueError(f"fallback_action {fallback_action!r} is not one of {actions}")
        self.env = env
        self.actions = list(actions)
        self.action_descriptions = action_descriptions
        self.fallback_action = fallback_action
        self._observation_to_text = observation_to_text
        self._mission = mission
        self.mission = mission if isinstance(mission, str) else ""
        self.env_id = env_id or getattr(getattr(env, "spec", None), "id", None) or type(env).__name__

    def reset(self, seed: int | None = None) -> tuple[str, dict[str, Any]]:
        observation, info = self.env.reset(seed=seed)
        if callable(self._mission):
            self.mission = self._mission(observation, self.env)
        return self._observation_to_text(observation, self.env), dict(info)

    def play(self, index: int) -> tuple[str, float, bool, bool, dict[str, Any]]:
        observation, reward, terminated, truncated, info = self.env.step(index)
        return self._observation_to_text(observation, self.env), float(reward), bool(terminated), bool(truncated), dict(info)

    def close(self) -> None:
        self.env.close()


def steps_text(n: int) -> str:
    """``"1 step"``, ``"3 steps"``: a count of steps in the observation and feedback texts."""
    return f"{n} step" if n == 1 else f"{n} steps"


def invalid_action_notice(action: str, played: str) -> str:
    """The notice prefixed to the next observation after an invalid action."""
    shown = action if len(action) <= 60 else action[:57] + "..."
    return f"Your previous output {shown!r} is not a valid action, so '{played}' was played instead."


def validate_action_set(actions: list[str]) -> None:
    """Raise ``ValueError`` for an empty action set, empty strings or duplicates."""
    if not actions:
        raise ValueError("the action set is empty")
    for action in actions:
        if not isinstance(action, str) or not action.strip():
            raise ValueError(f"actions must be non-empty strings, got {action!r}")
    normalised = [_normalise(a) for a in actions]
    duplicates = sorted({a for a in normalised if normalised.count(a) > 1})
    if duplicates:
        raise ValueError(f"duplicate actions in the action set: {duplicates}")


def _normalise(text: str) -> str:
    return " ".join(text.strip().lower().strip(".,;:!?\"'`").split())


def resolve_action(text: str, actions: list[str], fallback: str | None) -> tuple[int, bool]:
    """``(index to play, whether text was valid)``: the action ``text`` names, else ``fallback``.

    Raises ``ValueError`` for invalid text when ``fallback`` is ``None``.
    """
    index = parse_action(text, actions)
    if index is not None:
        return index, True
    if fallback is None:
        raise ValueError(f"{text!r} is not one of the actions {actions}")
    return actions.index(fallback), False


def parse_action(text: str, actions: list[str]) -> int | None:
    """Index of the action that ``text`` names, or ``None``.

    Matching, in order: the whole text equals an action (case, surrounding whitespace and
    punctuation ignored); else the text contains action names, and the one that appears first
    wins (the longest at the same position). This follows BALROG's validity check (an output
    is valid when it is one of the actions) and is lenient with chatty models that wrap the action
    in a sentence.
    """
    if not isinstance(text, str):
        return None
    normalised = _normalise(text)
    names = [_normalise(a) for a in actions]
    if normalised in names:
        return names.index(normalised)
    best: tuple[int, int, int] | None = None  # (position, -length, index)
    for index, name in enumerate(names):
        position = normalised.find(name)
        if position >= 0:
            candidate = (position, -len(name), index)
            best = candidate if best is None or candidate < best else best
    return None if best is None else best[2]
