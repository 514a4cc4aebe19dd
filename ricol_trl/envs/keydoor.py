"""The 1-D key-door corridor (the toy task of the RICL paper, section 6.2).

A corridor of ``length`` cells, numbered ``0 .. length - 1`` from left to right. The key lies in
cell ``0`` (the left end), a locked door fills cell ``length - 1`` (the right end), and the agent
starts in between (the middle by default). The agent must walk left to the key, then right to the
door. The task is small enough to solve exactly, so the advantages ``A^pi(s, a)`` of any policy are
known; the paper uses it to show that RICL's in-context advantages match the exact ones with about
10 trajectories where Monte-Carlo estimates need about 1000.

Rules (all configurable in :class:`KeyDoorEnv`):

* Actions: ``"go left"`` and ``"go right"``; with ``pickup_action=True`` also ``"pick up"``.
* Walking left from cell 0 bumps into the wall: the agent stays.
* Key: by default, stepping onto cell 0 picks the key up. With ``pickup_action=True`` the agent must
  play ``"pick up"`` while standing on cell 0 (``"pick up"`` anywhere else does nothing).
* Door: stepping onto the door cell while holding the key opens it: the episode terminates with the
  success reward ``success_reward * (1 - time_penalty * steps / max_steps)`` (BabyAI's rule with the
  defaults 1 and 0.9; ``time_penalty=0`` gives a constant reward). Without the key the door is
  locked: the agent bumps into it and stays where it is, with no reward.
* After ``max_steps`` steps without success the episode is truncated, reward 0.

The state is ``(t, pos, has_key)`` with ``t`` the number of steps already taken; ``info["state"]``
reports it as ``{"pos": int, "has_key": bool, "t": int}``. Because of the truncation and the
time-dependent reward, values depend on ``t``. The exact values and advantages of any policy are in
:mod:`ricol_trl.experts.keydoor`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from .base import TextEnv, steps_text

__all__ = [
    "ENV_IDS",
    "make",
    "KeyDoorEnv",
    "ACTIONS",
    "PICKUP_ACTIONS",
    "MISSION",
    "keydoor_actions",
    "transition",
    "success_reward_at",
    "KeyDoorDynamics",
    "keydoor_dynamics",
    "resolve_start",
]

#: The ids this family serves (``make_env("keydoor")``).
ENV_IDS = [""]

#: The default action set.
ACTIONS: tuple[str, ...] = ("go left", "go right")
#: The action set with an explicit pickup (``pickup_action=True``).
PICKUP_ACTIONS: tuple[str, ...] = ("go left", "go right", "pick up")
_DESCRIPTIONS = {
    "go left": "move one cell to the left",
    "go right": "move one cell to the right",
    "pick up": "pick up the key if it lies in your cell",
}
LEFT, RIGHT, PICKUP = 0, 1, 2

MISSION = "fetch the key on the left, then open the door on the right"

GYM_ID = "ricol_trl/KeyDoor-Text-v0"


def keydoor_actions(pickup_action: bool = False) -> list[str]:
    """The action set: ``["go left", "go right"]``, plus ``"pick up"`` when ``pickup_action``."""
    return list(PICKUP_ACTIONS if pickup_action else ACTIONS)


# ----------------------------------------------------------------------------------------------
# Dynamics shared by the environment and the dynamic programming (one source of truth).
# ----------------------------------------------------------------------------------------------


def transition(
    pos: int, has_key: bool, action: int, *, length: int, pickup_action: bool = False
) -> tuple[int, bool, bool, str]:
    """One deterministic move of the corridor, ignoring time.

    Args:
        pos: the agent's cell, ``0 .. length - 2`` (the door cell ends the episode).
        has_key: whether the agent carries the key.
        action: index into :func:`keydoor_actions` (0 go left, 1 go right, 2 pick up).
        length: number of cells.
        pickup_action: whether the key needs an explicit ``"pick up"`` (otherwise stepping onto
            cell 0 picks it up).

    Returns:
        ``(new_pos, new_has_key, success, event)`` where ``success`` means the door was opened and
        ``event`` is one of ``"moved"``, ``"picked_key"``, ``"bumped_wall"``, ``"door_locked"``,
        ``"opened_door"``, ``"nothing_to_pick"``.
    """
    door = length - 1
    if action == LEFT:
        if pos == 0:
            new_pos, event = 0, "bumped_wall"
        else:
            new_pos, event = pos - 1, "moved"
        if not pickup_action and new_pos == 0 and not has_key:
            return 0, True, False, "picked_key"
        return new_pos, has_key, False, event
    if action == RIGHT:
        if pos + 1 == door:
            if has_key:
                return door, True, True, "opened_door"
            return pos, has_key, False, "door_locked"
        return pos + 1, has_key, False, "moved"
    if action == PICKUP and pickup_action:
        if pos == 0 and not has_key:
            return 0, True, False, "picked_key"
        return pos, has_key, False, "nothing_to_pick"
    raise ValueError(f"action index {action!r} is not valid for this action set")


def success_reward_at(steps: int, *, max_steps: int, success_reward: float = 1.0, time_penalty: float = 0.9) -> float:
    """The reward for opening the door on step ``steps`` (1-based count of steps taken).

    ``success_reward * (1 - time_penalty * steps / max_steps)``: BabyAI's ``1 - 0.9 * steps /
    max_steps`` with the defaults; ``time_penalty=0`` gives the constant ``success_reward``.
    """
    return float(success_reward) * (1.0 - float(time_penalty) * steps / max_steps)


@dataclass(frozen=True)
class KeyDoorDynamics:
    """The corridor's configuration that its dynamics and rewards depend on (checked by
    :func:`keydoor_dynamics`)."""

    length: int
    max_steps: int
    success_reward: float
    time_penalty: float
    pickup_action: bool

    @property
    def n_actions(self) -> int:
        return 3 if self.pickup_action else 2

    @property
    def actions(self) -> tuple[str, ...]:
        return PICKUP_ACTIONS if self.pickup_action else ACTIONS


def keydoor_dynamics(length: Any, max_steps: Any, success_reward: Any, time_penalty: Any, pickup_action: Any) -> KeyDoorDynamics:
    """Check a configuration (clear ``ValueError`` for a bad value) and return it; ``max_steps=None``
    is ``3 * length``."""
    if isinstance(length, bool) or not isinstance(length, (int, np.integer)) or length < 3:
        raise ValueError(f"length must be an integer >= 3 (key cell, at least one free cell, door), got {length!r}")
    length = int(length)
    if max_steps is None:
        max_steps = 3 * length
    if isinstance(max_steps, bool) or not isinstance(max_steps, (int, np.integer)) or max_steps < 1:
        raise ValueError(f"max_steps must be a positive integer, got {max_steps!r}")
    try:
        success_reward = float(success_reward)
        time_penalty = float(time_penalty)
    except (TypeError, ValueError) as error:
        raise ValueError("success_reward and time_penalty must be numbers") from error
    if not math.isfinite(success_reward):
        raise ValueError(f"success_reward must be finite, got {success_reward!r}")
    if not 0.0 <= time_penalty <= 1.0:
        raise ValueError(f"time_penalty must be in [0, 1], got {time_penalty!r}")
    return KeyDoorDynamics(length, int(max_steps), success_reward, time_penalty, bool(pickup_action))


def resolve_start(start: Any, length: int) -> int | str:
    """``start`` as a cell index, or ``"random"`` (``"middle"`` is ``length // 2``); ``ValueError``
    for a cell outside ``1 .. length - 2``."""
    if start == "middle":
        return length // 2
    if start == "random":
        return "random"
    if isinstance(start, bool) or not isinstance(start, (int, np.integer)):
        raise ValueError(f"start must be 'middle', 'random' or a cell index, got {start!r}")
    if not 1 <= start <= length - 2:
        raise ValueError(f"start cell must be in 1..{length - 2} (between the key and the door), got {start}")
    return int(start)



# ----------------------------------------------------------------------------------------------
# The text environment
# ----------------------------------------------------------------------------------------------


class KeyDoorEnv(TextEnv):
    """The 1-D key-door corridor as a text environment.

    Args:
        length: number of cells (>= 3); the key is in cell 0, the door in cell ``length - 1``.
        start: the agent's first cell: ``"middle"`` (``length // 2``, the default), a cell index in
            ``1 .. length - 2``, or ``"random"`` (uniform over ``1 .. length - 2``, drawn from the
            generator seeded by :meth:`reset`).
        max_steps: steps before truncation (default ``3 * length``).
        success_reward: reward scale for opening the door.
        time_penalty: the reward on success is ``success_reward * (1 - time_penalty * steps /
            max_steps)`` (BabyAI's rule by default); ``0`` makes it constant.
        pickup_action: add a third action ``"pick up"`` that is needed to take the key (by default
            the key is taken by stepping onto its cell).
        fallback_action: the action played when the input text names no action (``None`` raises
            ``ValueError``). Default ``"go left"``.

    Observations are short sentences, with cells numbered from 1 for the reader (``info["state"]``
    is 0-based), e.g. ``"You are in cell 4 of 7. The key is 3 steps to your left. The door is 3
    steps to your right."``. After an action, a sentence saying what happened comes first ("You
    pick up the key.", "The door is locked: you need the key.", ...).
    """

    env_id = "keydoor"

    def __init__(
        self,
        length: int = 7,
        start: int | str = "middle",
        max_steps: int | None = None,
        success_reward: float = 1.0,
        time_penalty: float = 0.9,
        pickup_action: bool = False,
        fallback_action: str | None = "go left",
    ):
        self._spec = keydoor_dynamics(length, max_steps, success_reward, time_penalty, pickup_action)
        self.length = self._spec.length
        self.max_steps = self._spec.max_steps
        self.success_reward = self._spec.success_reward
        self.time_penalty = self._spec.time_penalty
        self.pickup_action = self._spec.pickup_action
        self.start = resolve_start(start, self.length)
        self.actions = keydoor_actions(self.pickup_action)
        self.action_descriptions = [_DESCRIPTIONS[a] for a in self.actions]
        if fallback_action is not None and fallback_action not in self.actions:
            raise ValueError(f"fallback_action {fallback_action!r} is not one of {self.actions}")
        self.fallback_action = fallback_action
        self.mission = MISSION
        self.np_random: np.random.Generator | None = None
        self.pos = 0
        self.has_key = False
        self.t = 0
        self.success = False

    # -- prompts --------------------------------------------------------------------------------

    @property
    def instruction(self) -> str:
        """System prompt: the game, the actions with descriptions, tips, then the goal (last)."""
        n = self.length
        if self.pickup_action:
            key_rule = "Stand in cell 1 and pick the key up to carry it."
        else:
            key_rule = "Walk into cell 1 to pick the key up; you then carry it."
        lines = [
            f"You are in a corridor of {n} cells, numbered 1 to {n} from left to right. "
            f"A key lies in cell 1, at the left end. A locked door fills cell {n}, at the right end. "
            f"{key_rule} Walking into the door while carrying the key opens it and wins the game. "
            "Without the key the door stays locked and you stay where you are. "
            f"You have at most {self.max_steps} steps"
            + ("; the sooner you open the door, the higher your reward." if self.time_penalty > 0 else "."),
            "",
            "Actions:",
        ]
        for action, description in zip(self.actions, self.action_descriptions):
            lines.append(f"- {action}: {description}")
        lines += [
            "",
            "Tips:",
            "- The door opens only while you carry the key.",
            "- Bumping into the wall or into the locked door wastes a step.",
            f"- Answer with exactly one action, e.g. \"{self.actions[0]}\".",
            "",
            f"Your goal: {self.mission}.",
        ]
        return "\n".join(lines)

    def describe(self) -> str:
        """The state sentences for the current position (no event sentence)."""
        parts = []
        if self.has_key:
            parts.append("You carry the key.")
        parts.append(f"You are in cell {self.pos + 1} of {self.length}.")
        if not self.has_key:
            if self.pos == 0:
                parts.append("The key is here.")
            else:
                parts.append(f"The key is {steps_text(self.pos)} to your left.")
        parts.append(f"The door is {steps_text(self.length - 1 - self.pos)} to your right.")
        return " ".join(parts)

    # -- protocol -------------------------------------------------------------------------------

    @property
    def state(self) -> dict[str, Any]:
        """The true state ``{"pos": int, "has_key": bool, "t": int}`` (0-based cell, steps taken)."""
        return {"pos": int(self.pos), "has_key": bool(self.has_key), "t": int(self.t)}

    def _info(self, action_played: str | None, valid: bool) -> dict[str, Any]:
        return {
            "state": self.state,
            "action_played": action_played,
            "valid_action": valid,
            "success": self.success,
            "step": int(self.t),
        }

    def reset(self, seed: int | None = None) -> tuple[str, dict[str, Any]]:
        """Start an episode. ``seed`` reseeds the generator (used only by ``start="random"``)."""
        if seed is not None or self.np_random is None:
            self.np_random = np.random.default_rng(seed)
        if self.start == "random":
            self.pos = int(self.np_random.integers(1, self.length - 1))
        else:
            self.pos = int(self.start)
        self.has_key = False
        self.t = 0
        self.success = False
        return self.describe(), self._info(None, True)

    def play(self, index: int) -> tuple[str, float, bool, bool, dict[str, Any]]:
        """Play ``actions[index]``; return observation, reward, terminated, truncated, info."""
        self.pos, self.has_key, success, event = transition(
            self.pos, self.has_key, index, length=self.length, pickup_action=self.pickup_action
        )
        self.t += 1
        reward = 0.0
        terminated = truncated = False
        if success:
            self.success = terminated = True
            reward = success_reward_at(
                self.t, max_steps=self.max_steps, success_reward=self.success_reward, time_penalty=self.time_penalty
            )
            text = "You open the door with the key and walk through. You made it!"
        else:
            text = self.describe()
            event_text = {
                "picked_key": "You pick up the key.",
                "bumped_wall": "You bump into the wall at the left end.",
                "door_locked": "The door is locked: you need the key.",
                "nothing_to_pick": "There is nothing to pick up here.",
            }.get(event)
            if event_text:
                text = f"{event_text} {text}"
            if self.t >= self.max_steps:
                truncated = True
                text += " You are out of steps."
        return text, reward, terminated, truncated, self._info(self.actions[index], True)

    def dynamics_kwargs(self) -> dict[str, Any]:
        """The keyword arguments that make :func:`ricol_trl.experts.keydoor.exact_values` & co.
        describe this environment."""
        return {
            "length": self.length,
            "max_steps": self.max_steps,
            "success_reward": self.success_reward,
            "time_penalty": self.time_penalty,
            "pickup_action": self.pickup_action,
        }



def make(name: str = "", **kwargs: Any) -> KeyDoorEnv:
    """Build the key-door environment (``name`` must be ``""``); ``kwargs`` go to :class:`KeyDoorEnv`."""
    if name not in ENV_IDS:
        raise ValueError(f"unknown keydoor environment {name!r}; the only id is 'keydoor'")
    return KeyDoorEnv(**kwargs)


# Register a Gymnasium id, as the other families do (see ``gym_registration``).
try:  # pragma: no cover - gymnasium is a dependency, but keep the env usable without it
    from .gym_registration import register_gymnasium

    register_gymnasium(GYM_ID, "keydoor")
except ImportError:  # pragma: no cover
    pass
