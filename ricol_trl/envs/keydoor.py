"""The 1-D key-door corridor (the toy task of the RICL paper, section 6.2) and its exact solution.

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
time-dependent reward, values depend on ``t``: :func:`exact_values` computes ``V[t, pos, has_key]``,
``Q[t, pos, has_key, a]`` and ``A = Q - V`` for every state by backward induction over the finite
horizon, for any (possibly time-dependent, stochastic) policy.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Callable, Mapping, Sequence

import numpy as np

from .base import TextEnv, invalid_action_notice, resolve_action

__all__ = [
    "ENV_IDS",
    "make",
    "KeyDoorEnv",
    "KeyDoorValues",
    "ACTIONS",
    "PICKUP_ACTIONS",
    "MISSION",
    "keydoor_actions",
    "transition",
    "success_reward_at",
    "exact_values",
    "optimal_policy",
    "uniform_policy",
    "advantage_of",
    "state_distribution",
    "enumerate_states",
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
class _Spec:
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


def _spec(length: Any, max_steps: Any, success_reward: Any, time_penalty: Any, pickup_action: Any) -> _Spec:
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
    return _Spec(length, int(max_steps), success_reward, time_penalty, bool(pickup_action))


def _resolve_start(start: Any, length: int) -> int | str:
    if start == "middle":
        return length // 2
    if start == "random":
        return "random"
    if isinstance(start, bool) or not isinstance(start, (int, np.integer)):
        raise ValueError(f"start must be 'middle', 'random' or a cell index, got {start!r}")
    if not 1 <= start <= length - 2:
        raise ValueError(f"start cell must be in 1..{length - 2} (between the key and the door), got {start}")
    return int(start)


def _steps(n: int) -> str:
    return f"{n} step" if n == 1 else f"{n} steps"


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
        self._spec = _spec(length, max_steps, success_reward, time_penalty, pickup_action)
        self.length = self._spec.length
        self.max_steps = self._spec.max_steps
        self.success_reward = self._spec.success_reward
        self.time_penalty = self._spec.time_penalty
        self.pickup_action = self._spec.pickup_action
        self.start = _resolve_start(start, self.length)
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
                parts.append(f"The key is {_steps(self.pos)} to your left.")
        parts.append(f"The door is {_steps(self.length - 1 - self.pos)} to your right.")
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

    def step(self, action: str) -> tuple[str, float, bool, bool, dict[str, Any]]:
        """Play ``action`` (text); return observation, reward, terminated, truncated, info."""
        index, valid = resolve_action(action, self.actions, self.fallback_action)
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
        if not valid:
            text = invalid_action_notice(action, self.actions[index]) + "\n" + text
        return text, reward, terminated, truncated, self._info(self.actions[index], valid)

    # -- exact solution -------------------------------------------------------------------------

    def dynamics_kwargs(self) -> dict[str, Any]:
        """The keyword arguments that make :func:`exact_values` & co. describe this environment."""
        return {
            "length": self.length,
            "max_steps": self.max_steps,
            "success_reward": self.success_reward,
            "time_penalty": self.time_penalty,
            "pickup_action": self.pickup_action,
        }

    def exact_values(self, policy: Any, gamma: float = 1.0) -> "KeyDoorValues":
        """:func:`exact_values` of ``policy`` in this environment's configuration."""
        return exact_values(policy, gamma=gamma, **self.dynamics_kwargs())


def make(name: str = "", **kwargs: Any) -> KeyDoorEnv:
    """Build the key-door environment (``name`` must be ``""``); ``kwargs`` go to :class:`KeyDoorEnv`."""
    if name not in ENV_IDS:
        raise ValueError(f"unknown keydoor environment {name!r}; the only id is 'keydoor'")
    return KeyDoorEnv(**kwargs)


# ----------------------------------------------------------------------------------------------
# Exact values by backward induction
# ----------------------------------------------------------------------------------------------


@dataclass
class KeyDoorValues:
    """Exact values of a policy in the key-door corridor.

    Arrays are indexed ``[t, pos, has_key(, action)]`` with ``t`` the number of steps already taken
    (``0 .. max_steps - 1`` for decisions), ``pos`` the 0-based cell and ``has_key`` 0 or 1.

    Attributes:
        V: ``[max_steps + 1, length, 2]`` state values; ``V[max_steps] = 0`` (truncation).
        Q: ``[max_steps, length, 2, n_actions]`` action values ``r + gamma * V[t + 1, s']``.
        A: ``[max_steps, length, 2, n_actions]`` advantages ``Q - V[:max_steps, ..., None]``.
        policy: ``[max_steps, length, 2, n_actions]`` the policy table that was evaluated.
        actions: the action names, in index order.

    The door cell (``pos = length - 1``) is terminal: its values are 0 and its policy rows uniform.
    States the dynamics can never reach (e.g. cell 0 without the key when stepping onto it takes
    the key) still get the values of the dynamics applied to them.
    """

    V: np.ndarray
    Q: np.ndarray
    A: np.ndarray
    policy: np.ndarray
    actions: tuple[str, ...]
    length: int
    max_steps: int
    gamma: float
    success_reward: float
    time_penalty: float
    pickup_action: bool

    def _index(self, state: Mapping[str, Any]) -> tuple[int, int, int]:
        return _state_index(state, self.length, self.max_steps)

    def value(self, state: Mapping[str, Any]) -> float:
        """``V(state)`` for a state dict ``{"pos", "has_key", "t"}`` (as in ``info["state"]``)."""
        t, pos, key = _state_index(state, self.length, self.max_steps, allow_final=True)
        return float(self.V[t, pos, key])

    def q_value(self, state: Mapping[str, Any], action: int | str) -> float:
        """``Q(state, action)``; ``action`` is an index or an action name."""
        t, pos, key = self._index(state)
        return float(self.Q[t, pos, key, _action_index(action, self.actions)])

    def advantage(self, state: Mapping[str, Any], action: int | str) -> float:
        """``A(state, action) = Q - V``; ``action`` is an index or an action name."""
        t, pos, key = self._index(state)
        return float(self.A[t, pos, key, _action_index(action, self.actions)])

    def initial_value(self, start: int | str = "middle") -> float:
        """Expected return of an episode from ``start`` (``"random"``: averaged over start cells)."""
        start = _resolve_start(start, self.length)
        if start == "random":
            return float(self.V[0, 1 : self.length - 1, 0].mean())
        return float(self.V[0, start, 0])


def _state_index(state: Mapping[str, Any], length: int, max_steps: int, allow_final: bool = False) -> tuple[int, int, int]:
    if not isinstance(state, Mapping) or not {"pos", "has_key", "t"} <= set(state):
        raise ValueError(f"state must be a dict with keys 'pos', 'has_key', 't' (info['state']), got {state!r}")
    pos, key, t = state["pos"], state["has_key"], state["t"]
    if not 0 <= int(pos) <= length - 1:
        raise ValueError(f"pos {pos} outside 0..{length - 1}")
    last = max_steps if allow_final else max_steps - 1
    if not 0 <= int(t) <= last:
        raise ValueError(f"t {t} outside 0..{last} (no decision is taken at t = max_steps = {max_steps})")
    return int(t), int(pos), int(bool(key))


def _action_index(action: int | str, actions: Sequence[str]) -> int:
    if isinstance(action, str):
        if action not in actions:
            raise ValueError(f"{action!r} is not one of the actions {list(actions)}")
        return list(actions).index(action)
    if isinstance(action, bool) or not isinstance(action, (int, np.integer)) or not 0 <= action < len(actions):
        raise ValueError(f"action index {action!r} outside 0..{len(actions) - 1}")
    return int(action)


def _state_dict(t: int, pos: int, key: int) -> dict[str, Any]:
    return {"pos": int(pos), "has_key": bool(key), "t": int(t)}


def _policy_table(policy: Any, spec: _Spec, atol: float = 1e-6) -> np.ndarray:
    """Validate ``policy`` and return it as a ``[T, L, 2, A]`` table (door rows set uniform)."""
    T, L, A = spec.max_steps, spec.length, spec.n_actions
    live = slice(0, L - 1)
    if callable(policy) and not isinstance(policy, np.ndarray):
        table = np.full((T, L, 2, A), 1.0 / A)
        for t in range(T):
            for pos in range(L - 1):
                for key in (0, 1):
                    state = _state_dict(t, pos, key)
                    probs = policy(dict(state))
                    table[t, pos, key] = _probability_row(probs, spec.actions, state)
    else:
        try:
            table = np.array(policy, dtype=float)
        except (TypeError, ValueError) as error:
            raise TypeError(
                "policy must be a probability table (numpy array) or a callable state_dict -> probabilities"
            ) from error
        expected = f"(max_steps, length, 2, n_actions) = {(T, L, 2, A)} or (length, 2, n_actions) = {(L, 2, A)}"
        if table.shape == (L, 2, A):
            table = np.broadcast_to(table, (T, L, 2, A)).copy()
        elif table.shape != (T, L, 2, A):
            raise ValueError(f"policy table has shape {table.shape}; expected {expected}")
        table[:, L - 1] = 1.0 / A
    rows = table[:, live]
    bad = ~np.isfinite(rows).all(axis=-1)
    if bad.any():
        t, pos, key = np.argwhere(bad)[0]
        raise ValueError(f"policy has non-finite probabilities at {_state_dict(t, pos, key)}: {rows[t, pos, key]}")
    bad = (rows < -atol).any(axis=-1)
    if bad.any():
        t, pos, key = np.argwhere(bad)[0]
        raise ValueError(f"policy has negative probabilities at {_state_dict(t, pos, key)}: {rows[t, pos, key]}")
    sums = rows.sum(axis=-1)
    bad = np.abs(sums - 1.0) > atol
    if bad.any():
        t, pos, key = np.argwhere(bad)[0]
        raise ValueError(
            f"policy probabilities sum to {sums[t, pos, key]:.6g}, not 1, at {_state_dict(t, pos, key)}: "
            f"{rows[t, pos, key]}"
        )
    return np.clip(table, 0.0, None)


def _probability_row(probs: Any, actions: Sequence[str], state: Mapping[str, Any]) -> np.ndarray:
    if isinstance(probs, Mapping):
        unknown = [a for a in probs if a not in actions]
        if unknown:
            raise ValueError(f"policy returned probabilities for unknown actions {unknown} at {dict(state)}")
        return np.array([float(probs.get(a, 0.0)) for a in actions])
    try:
        row = np.asarray(probs, dtype=float)
    except (TypeError, ValueError) as error:
        raise ValueError(f"policy returned {probs!r} at {dict(state)}; expected {len(actions)} probabilities") from error
    if row.shape != (len(actions),):
        raise ValueError(
            f"policy returned shape {row.shape} at {dict(state)}; expected {len(actions)} probabilities "
            f"(one per action {list(actions)})"
        )
    return row


def _transition_arrays(spec: _Spec) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Next pos, next key and success flag for every (pos, key, action), door rows included."""
    L, A = spec.length, spec.n_actions
    next_pos = np.full((L, 2, A), L - 1, dtype=int)
    next_key = np.ones((L, 2, A), dtype=int)
    success = np.zeros((L, 2, A), dtype=bool)
    for pos in range(L - 1):
        for key in (0, 1):
            for a in range(A):
                p, k, s, _ = transition(pos, bool(key), a, length=L, pickup_action=spec.pickup_action)
                next_pos[pos, key, a], next_key[pos, key, a], success[pos, key, a] = p, int(k), s
    return next_pos, next_key, success


def _backward(spec: _Spec, gamma: float, table: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
    """Backward induction. ``table=None`` maximises (optimal values) instead of evaluating."""
    T, L, A = spec.max_steps, spec.length, spec.n_actions
    next_pos, next_key, success = _transition_arrays(spec)
    rewards = np.array(
        [success_reward_at(t + 1, max_steps=T, success_reward=spec.success_reward, time_penalty=spec.time_penalty) for t in range(T)]
    )
    V = np.zeros((T + 1, L, 2))
    Q = np.zeros((T, L, 2, A))
    for t in range(T - 1, -1, -1):
        q = np.where(success, rewards[t], gamma * V[t + 1][next_pos, next_key])
        q[L - 1] = 0.0
        Q[t] = q
        if table is None:
            V[t] = q.max(axis=-1)
        else:
            V[t] = (table[t] * q).sum(axis=-1)
        V[t, L - 1] = 0.0
    return V, Q


def _check_gamma(gamma: Any) -> float:
    gamma = float(gamma)
    if not 0.0 <= gamma <= 1.0:
        raise ValueError(f"gamma must be in [0, 1], got {gamma}")
    return gamma


def exact_values(
    policy: np.ndarray | Callable[[dict[str, Any]], Any],
    length: int = 7,
    max_steps: int | None = None,
    gamma: float = 1.0,
    *,
    success_reward: float = 1.0,
    time_penalty: float = 0.9,
    pickup_action: bool = False,
) -> KeyDoorValues:
    """Exact ``V``, ``Q`` and advantages ``A = Q - V`` of ``policy`` by backward induction.

    Args:
        policy: either a table of action probabilities, shape ``[max_steps, length, 2, n_actions]``
            (time-dependent) or ``[length, 2, n_actions]`` (stationary), indexed by ``(t, pos,
            has_key)``; or a callable ``policy(state_dict) -> probabilities`` taking
            ``{"pos": int, "has_key": bool, "t": int}`` (the format of ``info["state"]``) and
            returning one probability per action (a sequence, or a dict ``{action name: p}``).
            Rows for the door cell are ignored (the callable is not asked about it).
        length: the corridor's length, as in :class:`KeyDoorEnv`.
        max_steps: as in :class:`KeyDoorEnv` (defaults to ``3 * length``).
        success_reward: as in :class:`KeyDoorEnv`.
        time_penalty: as in :class:`KeyDoorEnv`.
        pickup_action: as in :class:`KeyDoorEnv`.
        gamma: discount factor in ``[0, 1]`` (the environment's returns are undiscounted: 1).

    Returns:
        :class:`KeyDoorValues` with ``V [max_steps + 1, length, 2]`` (``V[max_steps] = 0``),
        ``Q`` and ``A`` ``[max_steps, length, 2, n_actions]``.

    Raises:
        ValueError: for a wrongly shaped table, negative or non-finite probabilities, rows that
            do not sum to 1 (within 1e-6), or invalid corridor parameters.
    """
    spec = _spec(length, max_steps, success_reward, time_penalty, pickup_action)
    gamma = _check_gamma(gamma)
    table = _policy_table(policy, spec)
    V, Q = _backward(spec, gamma, table)
    A = Q - V[: spec.max_steps, :, :, None]
    return KeyDoorValues(
        V=V,
        Q=Q,
        A=A,
        policy=table,
        actions=spec.actions,
        length=spec.length,
        max_steps=spec.max_steps,
        gamma=gamma,
        success_reward=spec.success_reward,
        time_penalty=spec.time_penalty,
        pickup_action=spec.pickup_action,
    )


def optimal_policy(
    length: int = 7,
    max_steps: int | None = None,
    gamma: float = 1.0,
    *,
    success_reward: float = 1.0,
    time_penalty: float = 0.9,
    pickup_action: bool = False,
    tie_break: str = "first",
    atol: float = 1e-12,
) -> np.ndarray:
    """An optimal policy table ``[max_steps, length, 2, n_actions]`` by backward induction on ``V*``.

    ``tie_break="first"`` puts probability 1 on the lowest-index optimal action (a deterministic
    policy); ``"uniform"`` spreads it evenly over all actions within ``atol`` of the best. With a
    positive ``time_penalty`` the optimal action is unique wherever success is still possible in
    the remaining steps; ties occur only where it is not (every action is worth 0) or with
    ``time_penalty=0``. Evaluate it with :func:`exact_values`.
    """
    if tie_break not in ("first", "uniform"):
        raise ValueError(f"tie_break must be 'first' or 'uniform', got {tie_break!r}")
    spec = _spec(length, max_steps, success_reward, time_penalty, pickup_action)
    _, Q = _backward(spec, _check_gamma(gamma), None)
    best = Q >= Q.max(axis=-1, keepdims=True) - atol
    if tie_break == "first":
        table = np.zeros_like(Q)
        first = best.argmax(axis=-1)
        np.put_along_axis(table, first[..., None], 1.0, axis=-1)
    else:
        table = best / best.sum(axis=-1, keepdims=True)
    table[:, spec.length - 1] = 1.0 / spec.n_actions
    return table


def uniform_policy(length: int = 7, max_steps: int | None = None, *, pickup_action: bool = False) -> np.ndarray:
    """The uniformly random policy as a table ``[max_steps, length, 2, n_actions]``."""
    spec = _spec(length, max_steps, 1.0, 0.0, pickup_action)
    return np.full((spec.max_steps, spec.length, 2, spec.n_actions), 1.0 / spec.n_actions)


def advantage_of(values: KeyDoorValues, state: Mapping[str, Any], action: int | str) -> float:
    """The exact advantage ``A(state, action)`` from :func:`exact_values`' result.

    ``state`` is the state the action was taken in, i.e. the ``info["state"]`` returned together
    with the observation that preceded the action (``{"pos", "has_key", "t"}``); ``action`` is an
    index into ``values.actions`` or the action's name (``info["action_played"]``).
    """
    return values.advantage(state, action)


def state_distribution(
    policy: np.ndarray | Callable[[dict[str, Any]], Any],
    length: int = 7,
    max_steps: int | None = None,
    start: int | str = "middle",
    *,
    pickup_action: bool = False,
) -> np.ndarray:
    """Probability ``d[t, pos, has_key]`` that an episode is still running in that state at step ``t``.

    Shape ``[max_steps, length, 2]``. ``start`` as in :class:`KeyDoorEnv` (``"random"``: uniform
    start cell). ``d[t].sum()`` is the probability the episode lasts more than ``t`` steps, so
    ``d.sum()`` is the expected episode length; use ``d`` to weight per-state advantage errors by
    how often the policy visits each state. The reward parameters do not affect it.
    """
    spec = _spec(length, max_steps, 1.0, 0.0, pickup_action)
    table = _policy_table(policy, spec)
    start = _resolve_start(start, spec.length)
    T, L = spec.max_steps, spec.length
    next_pos, next_key, success = _transition_arrays(spec)
    d = np.zeros((T, L, 2))
    if start == "random":
        d[0, 1 : L - 1, 0] = 1.0 / (L - 2)
    else:
        d[0, start, 0] = 1.0
    for t in range(T - 1):
        flow = d[t][..., None] * table[t] * ~success  # probability mass that moves on, per action
        flow[L - 1] = 0.0
        np.add.at(d[t + 1], (next_pos, next_key), flow)
    return d


def enumerate_states(
    length: int = 7,
    max_steps: int | None = None,
    start: int | str | None = None,
    *,
    pickup_action: bool = False,
) -> list[dict[str, Any]]:
    """Every decision state ``{"pos", "has_key", "t"}`` (door cell excluded).

    With ``start`` given, only the states some episode from ``start`` can reach (under a policy
    that tries every action) are listed. Order: by ``t``, then ``pos``, then ``has_key``.
    """
    spec = _spec(length, max_steps, 1.0, 0.0, pickup_action)
    reachable = None
    if start is not None:
        uniform = uniform_policy(spec.length, spec.max_steps, pickup_action=spec.pickup_action)
        reachable = state_distribution(uniform, spec.length, spec.max_steps, start, pickup_action=spec.pickup_action) > 0
    return [
        _state_dict(t, pos, key)
        for t in range(spec.max_steps)
        for pos in range(spec.length - 1)
        for key in (0, 1)
        if reachable is None or reachable[t, pos, key]
    ]


# Register a Gymnasium id, as the other families do (see ``gym_registration``).
try:  # pragma: no cover - gymnasium is a dependency, but keep the env usable without it
    from .gym_registration import register_gymnasium

    register_gymnasium(GYM_ID, "keydoor")
except ImportError:  # pragma: no cover
    pass
