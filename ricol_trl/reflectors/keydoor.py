"""Scripted hindsight feedback for the 1-D key-door corridor (:mod:`ricol_trl.envs.keydoor`)."""

from __future__ import annotations

import json
import re
from typing import Any

from ..envs.base import steps_text
from .base import HindsightView, Reflection, ScriptedReflector, action_of
from .babyai import STYLES

__all__ = ["KeyDoorHindsightReflector"]

_CELLS = re.compile(r"cell \d+ of (\d+)")



class KeyDoorHindsightReflector(ScriptedReflector):
    """The key-door expert: go left until you hold the key, then right to the door.

    It reads each row's ``env_state`` (``{"pos", "has_key", "t"}``) and action set (``"pick up"``
    present means the key must be picked up explicitly in cell 1). The corridor length, needed only
    for the door's distance, is ``length`` or, by default, read from the observation
    (``"You are in cell 4 of 7."``).

    Args:
        length: corridor length (default: read from the observation text).
        style: ``"brief"`` (default): ``"'go left' is the best action here: it brings you one step
            closer to the key (3 steps to your left)."`` -- names only the best action (see
            :class:`~ricol_trl.reflectors.BabyAIHindsightReflector` for why: small models are
            primed by any action named, mistakes included); ``"action"``: the action and nothing
            else (``"'go left' is the best action here."``); ``"recommend"``: judges the action
            taken, as below.

    What it says in ``recommend`` style:

    * without the key: ``"'go left' was right: it brings you one step closer to the key (3 steps
      to your left)."`` / ``"'go right' was a mistake here: the key, which you do not have yet, is
      3 steps to your left; 'go left' brings you closer to it."`` (starting ``"you bump into the
      locked door, and ..."`` when ``go right`` hit the door);
    * stepping onto the key's cell (no ``pick up`` action): ``"... it picks up the key."``;
    * in the key's cell with a ``pick up`` action: ``"'pick up' was right: it picks up the key."``
      or ``"'go left' was a mistake here: you bump into the wall, and the key is here, in your
      cell; 'pick up' takes it."``;
    * with the key: ``"'go right' was right: you carry the key, and it brings you one step closer
      to the door (2 steps to your right)."`` / ``"... it opens the door with the key."`` on the
      last step, or ``"'go left' was a mistake here: the door is 2 steps to your right and you
      carry its key; 'go right' brings you closer to it."`` (``opens it with the key`` next to the
      door).

    ``recommended_action`` is the single optimal action; ``feedback_for`` phrases any action as
    the recommendation (for :class:`~ricol_trl.reflectors.NoisyReflector`).
    """

    name = "keydoor-hindsight"

    def __init__(self, length: int | None = None, style: str = "brief"):
        if style not in STYLES:
            raise ValueError(f"style must be one of {STYLES}, got {style!r}")
        self.length = None if length is None else int(length)
        self.style = style

    def settings(self) -> dict[str, Any]:
        """The corridor length (when fixed) and the phrasing."""
        return {"length": self.length, "style": self.style}

    def step_input(self, view: HindsightView) -> str:
        """What the expert reads: the state at step t and the action taken there."""
        row = view.row
        return json.dumps([row.get("env_state", ""), action_of(row), list(row.get("actions") or []), self._length(row)])

    # -- analysis -----------------------------------------------------------------------------

    def _length(self, row: dict[str, Any]) -> int | None:
        if self.length is not None:
            return self.length
        match = _CELLS.search(str(row.get("observation", "")))
        return int(match.group(1)) if match else None

    @classmethod
    def _state(cls, row: dict[str, Any]) -> dict[str, Any] | None:
        state = cls.state_of(row)
        return state if state is not None and "pos" in state and "has_key" in state else None

    def recommend(self, row: dict[str, Any]) -> str | None:
        """The optimal action at the row's state (``None`` without a state)."""
        state = self._state(row)
        if state is None:
            return None
        pickup = "pick up" in (row.get("actions") or [])
        if state["has_key"]:
            return "go right"
        if pickup and int(state["pos"]) == 0:
            return "pick up"
        return "go left"

    def _effect(self, action: str, state: dict[str, Any], length: int | None, pickup: bool) -> str:
        pos, has_key = int(state["pos"]), bool(state["has_key"])
        door = None if length is None else length - 1 - pos
        if action == "go left":
            if has_key or pos == 0:
                return "brings you closer to the left end"
            if pos == 1 and not pickup:
                return "picks up the key"
            return f"brings you one step closer to the key ({steps_text(pos)} to your left)"
        if action == "go right":
            if door == 1 and has_key:
                return "opens the door with the key"
            where = f" ({steps_text(door)} to your right)" if door is not None else ""
            return f"brings you one step closer to the door{where}"
        if action == "pick up":
            return "picks up the key"
        return "is the best move"

    def _where(self, action: str, state: dict[str, Any], length: int | None) -> str:
        pos, has_key = int(state["pos"]), bool(state["has_key"])
        door = None if length is None else length - 1 - pos
        door_where = f"the door is {steps_text(door)} to your right" if door is not None else "the door is to your right"
        if action == "go right":
            return f"{door_where} and you carry its key" if has_key else door_where
        if action == "pick up":
            return "the key is here, in your cell"
        if has_key:
            return "the left end is to your left"
        return f"the key, which you do not have yet, is {steps_text(pos)} to your left"

    def _reason(self, taken: str, state: dict[str, Any], length: int | None) -> str:
        pos, has_key = int(state["pos"]), bool(state["has_key"])
        if taken == "go left" and pos == 0:
            return "you bump into the wall"
        if taken == "go right" and not has_key and length is not None and pos == length - 2:
            return "you bump into the locked door"
        if taken == "pick up" and (pos != 0 or has_key):
            return "there is no key to pick up here"
        return ""

    def feedback_for(self, row: dict[str, Any], recommended_action: str) -> str:
        """The feedback for the row's state recommending ``recommended_action``."""
        state = self._state(row)
        if state is None:
            raise ValueError("row has no key-door env_state")
        length = self._length(row)
        pickup = "pick up" in (row.get("actions") or [])
        taken = action_of(row)
        if self.style == "action":
            return f"'{recommended_action}' is the best action here."
        effect = self._effect(recommended_action, state, length, pickup)
        if self.style == "brief":
            if recommended_action == "go right" and state["has_key"] and not effect.startswith("opens"):
                return f"'{recommended_action}' is the best action here: you carry the key, and it {effect}."
            return f"'{recommended_action}' is the best action here: it {effect}."
        if taken == recommended_action:
            if recommended_action == "go right" and state["has_key"] and not effect.startswith("opens"):
                return f"'{taken}' was right: you carry the key, and it {effect}."
            return f"'{taken}' was right: it {effect}."
        reason = self._reason(taken, state, length)
        where = self._where(recommended_action, state, length)
        lead = f"{reason}, and {where}" if reason else where
        short = {"go left": "brings you closer to it", "go right": "brings you closer to it", "pick up": "takes it"}
        if recommended_action == "go right" and length is not None and state["has_key"] and length - 1 - int(state["pos"]) == 1:
            tail = "opens it with the key"
        elif recommended_action == "go left" and state["has_key"]:
            tail = "takes you there"
        else:
            tail = short.get(recommended_action, "is better")
        return f"'{taken}' was a mistake here: {lead}; '{recommended_action}' {tail}."

    def reflect_row(self, row: dict[str, Any]) -> Reflection:
        """The reflection for one row."""
        try:
            recommended = self.recommend(row)
        except (TypeError, ValueError) as error:
            return Reflection(feedback=None, error=f"unreadable env_state: {error}")
        if recommended is None:
            return Reflection(feedback=None, raw=json.dumps({"error": "no env_state"}))
        raw = json.dumps({"optimal_actions": [recommended], "state": self._state(row)})
        return Reflection(self.feedback_for(row, recommended), raw=raw, recommended_action=recommended, optimal_actions=[recommended])

    def __repr__(self) -> str:
        return f"KeyDoorHindsightReflector(length={self.length}, style={self.style!r})"
