"""Scripted hindsight feedback for BabyAI-Text: a shortest-path expert on the true state.

This is the hand-crafted feedback of the paper's section 6.6 (and the reflector of the offline
demo). For every step, :class:`BabyAIHindsightReflector` reads the true state recorded in the
row's ``env_state`` (agent pose, carried object, the full grid and the mission's targets, see
:meth:`ricol_trl.envs.babyai.BabyAITextEnv.state`), plans with
:func:`ricol_trl.experts.babyai.plan_babyai` and says in
plain words whether the action taken was on a shortest path to success and, if not, which action
is and why.
"""

from __future__ import annotations

import json
from collections import OrderedDict
from dataclasses import dataclass
from typing import Any

from ..envs.base import steps_text
from ..experts.babyai import (
    BABYAI_ACTIONS, BOX, CARRIABLE, COLOR_NAMES, DOOR, DROP, DX, DY, EMPTY, FORWARD, KEY, LEFT, LOCKED, OBJECT_NAMES,
    OPEN, PICKUP, RIGHT, TOGGLE, BabyAIPlan, BabyAIWorld, ObjectDesc, cell_noun, in_view, plan_babyai,
)
from .base import HindsightView, Reflection, ScriptedReflector, action_of

__all__ = ["BabyAIHindsightReflector", "STYLES", "UNSEEN_RULES"]

#: The phrasings of :class:`BabyAIHindsightReflector` (see its ``style`` argument).
STYLES = ("brief", "action", "recommend")
#: What :class:`BabyAIHindsightReflector` recommends while no object of the current subgoal is in
#: the agent's view (see its ``unseen`` argument).
UNSEEN_RULES = ("plan", "search")
#: The action of the ``"search"`` rule: turning one way only scans a room in at most three turns.
SEARCH_ACTION = "turn left"

#: Which optimal action is recommended when several are (and the one taken is not among them).
PREFERENCE = ("pick up", "toggle", "drop", "go forward", "turn left", "turn right")



def _focus_in_view(world: "BabyAIWorld", state: dict[str, Any]) -> bool:
    """Whether the agent sees what it must deal with now (an object of the current subgoal, or
    its own hands: carrying is always seen)."""
    focus = _focus(world, world.start)
    if focus is None or focus.kind != "object" or focus.pos is None or focus.desc is None:
        return True
    return any(focus.desc.matches(world.base[cx][cy]) for cx, cy in in_view(state))


# ---------------------------------------------------------------------------------------------
# Feedback text
# ---------------------------------------------------------------------------------------------


@dataclass
class _Focus:
    """What the agent should deal with now: an object at ``pos``, or freeing its hands."""

    kind: str  # "object" or "free_hands"
    noun: str
    pos: tuple[int, int] | None = None
    purpose: str = ""
    carried: str = ""
    desc: ObjectDesc | None = None  # what the object is (any object it matches will do)


def _relative(x: int, y: int, d: int, pos: tuple[int, int]) -> tuple[int, int]:
    vx, vy = pos[0] - x, pos[1] - y
    fx, fy = DX[d], DY[d]
    rx, ry = -fy, fx  # minigrid's right vector
    return vx * fx + vy * fy, vx * rx + vy * ry  # (forward, right)


def _where(forward: int, right: int) -> str:
    if forward == 1 and right == 0:
        return "right in front of you"
    parts = []
    if right:
        parts.append(f"{steps_text(abs(right))} {'right' if right > 0 else 'left'}")
    if forward > 0:
        parts.append(f"{steps_text(forward)} forward")
    elif forward < 0:
        parts.append(f"{steps_text(-forward)} behind you")
    return " and ".join(parts) if parts else "where you stand"


def _nearest(world: BabyAIWorld, s: tuple, desc: ObjectDesc) -> tuple[int, int] | None:
    x, y, _, _, overlay, _ = s
    best = None
    for cx in range(world.width):
        for cy in range(world.height):
            if desc.matches(world.cell(cx, cy, overlay)):
                dist = abs(cx - x) + abs(cy - y)
                if best is None or dist < best[0]:
                    best = (dist, (cx, cy))
    return None if best is None else best[1]


def _carried_noun(carry: tuple[int, int]) -> str:
    return f"the {COLOR_NAMES[carry[1]]} {OBJECT_NAMES[carry[0]]}"


def _focus(world: BabyAIWorld, s: tuple) -> _Focus | None:
    k = s[5]
    if k >= len(world.stages):
        return None
    stage = world.stages[k]
    carry = s[3]
    carried = _carried_noun(carry) if carry is not None else ""
    if stage.role == "goto":
        if carry is not None and stage.desc.matches(carry):
            return _Focus("object", carried, None, purpose="you must go to", carried=carried)
        return _Focus("object", stage.desc.noun(), _nearest(world, s, stage.desc), carried=carried, desc=stage.desc)
    if stage.role == "pickup":
        if carry is not None:
            return _Focus("free_hands", stage.desc.noun(), None, purpose=f"to pick up {stage.desc.noun()}", carried=carried)
        return _Focus("object", stage.desc.noun(), _nearest(world, s, stage.desc), desc=stage.desc)
    if stage.role == "open":
        door_pos = _nearest(world, s, stage.desc)
        door = world.cell(*door_pos, s[4]) if door_pos is not None else None
        if door is not None and door[2] == LOCKED and carry != (KEY, door[1]):
            key = ObjectDesc(KEY, door[1])
            purpose = f"to unlock the {COLOR_NAMES[door[1]]} door"
            if carry is not None:
                return _Focus("free_hands", key.noun(), None, purpose=f"to pick up {key.noun()}", carried=carried)
            return _Focus("object", key.noun(), _nearest(world, s, key), purpose=purpose, desc=key)
        noun = f"the {COLOR_NAMES[door[1]]} door" if door is not None else stage.desc.noun()
        return _Focus("object", noun, door_pos, carried=carried, desc=stage.desc)
    # putnext
    if carry is not None and stage.desc.matches(carry):
        fixed = stage.fixed or stage.desc
        return _Focus("object", fixed.noun(), _nearest(world, s, fixed), purpose=f"to put {carried} next to it", carried=carried, desc=fixed)
    if carry is not None:
        return _Focus("free_hands", stage.desc.noun(), None, purpose=f"to pick up {stage.desc.noun()}", carried=carried)
    return _Focus("object", stage.desc.noun(), _nearest(world, s, stage.desc), purpose="to move it", desc=stage.desc)


def _where_text(world: BabyAIWorld, s: tuple, focus: _Focus) -> str:
    if focus.kind == "free_hands":
        return f"your hands are full with {focus.carried} and you need them free {focus.purpose}"
    if focus.pos is None:
        if focus.purpose == "you must go to":
            return f"you carry {focus.noun}, which you must go to"
        return f"{focus.noun} is out of reach"
    forward, right = _relative(s[0], s[1], s[2], focus.pos)
    purpose = f" ({focus.purpose})" if focus.purpose and focus.purpose != "to move it" else ""
    return f"{focus.noun}{purpose} is {_where(forward, right)}"


def _effect(world: BabyAIWorld, s: tuple, a: int, focus: _Focus, noun: str) -> str:
    new = world.step(s, a, relaxed=True)
    x, y, d, carry, overlay, k = s
    front = world.cell(x + DX[d], y + DY[d], overlay)
    finishes = new is not None and new[5] >= len(world.stages) > k
    text = None
    if a in (LEFT, RIGHT):
        if focus.kind == "free_hands":
            nd = (d + (3 if a == LEFT else 1)) % 4
            free = world.cell(x + DX[nd], y + DY[nd], overlay)[0] == EMPTY
            text = "turns you to face a free cell" if free else "turns you toward a free spot"
        elif focus.pos is not None:
            nd = (d + (3 if a == LEFT else 1)) % 4
            forward, right = _relative(x, y, nd, focus.pos)
            if forward == 1 and right == 0:
                text = f"faces {noun}"
            elif right == 0 and forward > 0:
                text = f"turns you toward {noun}"
            else:
                text = f"turns you onto a shortest way to {noun}"
        else:
            text = "turns you toward a free cell"
    elif a == FORWARD:
        if focus.pos is not None:
            before = abs(focus.pos[0] - x) + abs(focus.pos[1] - y)
            nx, ny = (new[0], new[1]) if new is not None else (x + DX[d], y + DY[d])
            after = abs(focus.pos[0] - nx) + abs(focus.pos[1] - ny)
            ahead = _relative(nx, ny, d, focus.pos)
            if ahead == (1, 0):
                text = f"brings you right in front of {noun}"
            elif after < before:
                text = f"brings you one step closer to {noun}"
            else:
                text = f"keeps you on a shortest way to {noun}"
        elif focus.kind == "free_hands":
            text = "moves you toward a free spot"
        else:
            text = "moves you ahead"
    elif a == PICKUP:
        text = f"picks up {cell_noun(front)}" if front[0] in CARRIABLE else f"picks up {noun}"
    elif a == DROP:
        if focus.kind == "free_hands":
            text = f"puts down {focus.carried} and frees your hands"
        elif focus.purpose.startswith("to put"):
            text = f"puts {focus.carried} down next to {focus.noun}"
        elif focus.purpose == "you must go to":
            text = f"puts {noun} down right in front of you"
        else:
            text = f"puts down {_carried_noun(carry)}" if carry is not None else f"drops {noun}"
    elif a == TOGGLE:
        if front[0] == DOOR and front[2] == LOCKED:
            text = f"unlocks and opens the {COLOR_NAMES[front[1]]} door"
        elif front[0] == DOOR:
            text = f"opens the {COLOR_NAMES[front[1]]} door"
        else:
            text = f"opens {noun}"
    if finishes:
        text += ", which completes the mission"
    return text


def _mistake_reason(world: BabyAIWorld, s: tuple, a: int) -> str:
    x, y, d, carry, overlay, k = s
    front = world.cell(x + DX[d], y + DY[d], overlay)
    if a == FORWARD:
        return "" if world.passable(front) else f"you bump into {cell_noun(front)}"
    if a == PICKUP:
        if carry is not None:
            return "your hands are already full"
        if front[0] not in CARRIABLE:
            return "there is nothing to pick up in front of you"
        return "" if world.useful(front, k) else f"you do not need {cell_noun(front)}"
    if a == DROP:
        if carry is None:
            return "you carry nothing to drop"
        if front[0] != EMPTY:
            return "the cell in front of you is not free"
        return f"you still need {_carried_noun(carry)}" if world.useful(carry, k) else ""
    if a == TOGGLE:
        if front[0] == DOOR and front[2] == LOCKED and carry != (KEY, front[1]):
            return f"{cell_noun(front)} does not open without the {COLOR_NAMES[front[1]]} key"
        if front[0] == DOOR and front[2] == OPEN:
            return f"it closes the {COLOR_NAMES[front[1]]} door"
        if front[0] == BOX:
            return f"it destroys {cell_noun(front)}"
        if front[0] != DOOR:
            return "there is nothing to open in front of you"
    return ""


class BabyAIHindsightReflector(ScriptedReflector):
    """Scripted hindsight expert for BabyAI-Text (the paper's hand-crafted feedback, section 6.6).

    Args:
        style: ``"brief"`` (default) only names the best action and what it does, never the
            action taken; ``"action"`` names the best action and nothing else (``"'go forward'
            is the best action here."``); ``"recommend"`` judges the action taken and names the
            best one with the reason.
        unseen: what to recommend while no object of the current subgoal is in the agent's view
            (:func:`in_view`, minigrid's own visibility). ``"plan"`` (default): the planner's
            optimal actions, which then depend on what the agent cannot see (whether the target
            lies behind it to the left or to the right). ``"search"``: :data:`SEARCH_ACTION`
            (``"turn left"``), the same action for every such view, so that a policy that acts on
            its observation alone can follow the feedback without turning back and forth; in a
            single room, turning one way brings the object into view within three turns.
            ``optimal_actions`` is then ``["turn left"]`` too (the ``expert`` estimator's
            target). Suited to single-room levels (goto, pickup, putnext): turning never leaves
            a room.
        max_states: search budget per state.
        cache_size: how many analysed states to remember (episodes revisit states).

    What it says in ``recommend`` style, with ``X`` the current subgoal object and its position
    relative to the agent as in the observations (``2 steps right and 3 steps forward``):

    * the action taken is optimal: ``"'go forward' was right: it brings you one step closer to the
      green key."``; turns say ``faces X`` / ``turns you toward X``; ``pick up`` ``picks up X``;
      ``toggle`` ``opens`` / ``unlocks and opens the yellow door``; ``drop`` ``puts the red ball
      down next to the grey box`` or ``frees your hands``; ``", which completes the mission"`` is
      added when the action wins.
    * otherwise: ``"'turn left' was a mistake here: the green key is 2 steps right and 3 steps
      forward; 'turn right' faces it."``, with the reason first when the action fails outright
      (``you bump into the wall``, ``there is nothing to pick up in front of you``, ``your hands
      are already full``, ``you do not need the blue ball``, ``the locked yellow door does not
      open without the yellow key``, ``it destroys the green box``, ...). When the hands must be
      freed first: ``"your hands are full with the red ball and you need them free to pick up the
      blue key; 'drop' puts down the red ball and frees your hands."``. For a locked target door
      without its key, X is the key: ``"the yellow key (to unlock the yellow door) is ..."``.
    * an invalid answer is prefixed ``"Your answer 'xyz' was not a valid action, so 'go forward'
      was played. "``.

    ``brief`` style: ``"'turn right' is the best action here: it faces the green key."``. No
    feedback (``None``) when the row has no ``env_state`` or no way to succeed is found.

    ``recommended_action`` is the action taken when it is optimal, else the first optimal action
    in :data:`PREFERENCE` order; ``optimal_actions`` lists them all; ``raw`` is a JSON summary of
    the plan (distance, optimal actions, subgoal).
    """

    name = "babyai-hindsight"

    def __init__(self, style: str = "brief", unseen: str = "plan", max_states: int = 200_000, cache_size: int = 4096):
        if style not in STYLES:
            raise ValueError(f"style must be one of {STYLES}, got {style!r}")
        if unseen not in UNSEEN_RULES:
            raise ValueError(f"unseen must be one of {UNSEEN_RULES}, got {unseen!r}")
        self.style = style
        self.unseen = unseen
        self.max_states = int(max_states)
        self.cache_size = int(cache_size)
        self._cache: OrderedDict[str, list] = OrderedDict()   # state -> [world, plan, searching]

    def settings(self) -> dict[str, Any]:
        """The phrasing and the rule for unseen targets."""
        return {"style": self.style, "unseen": self.unseen}

    def step_input(self, view: HindsightView) -> str:
        """What the expert reads: the state at step t and the action taken there."""
        row = view.row
        return json.dumps([row.get("env_state", ""), action_of(row), bool(row.get("valid_action", True)), row.get("action", "")])

    # -- analysis -----------------------------------------------------------------------------

    def _entry(self, env_state: str | dict[str, Any]) -> list:
        """The cache entry of a state: ``[world, plan, searching or None until asked]``."""
        key = env_state if isinstance(env_state, str) else json.dumps(env_state, sort_keys=True)
        hit = self._cache.get(key)
        if hit is not None:
            self._cache.move_to_end(key)
            return hit
        state = json.loads(key)
        entry = [BabyAIWorld(state), plan_babyai(state, max_states=self.max_states), None]
        self._cache[key] = entry
        if len(self._cache) > self.cache_size:
            self._cache.popitem(last=False)
        return entry

    def analyse(self, env_state: str | dict[str, Any]) -> tuple[BabyAIWorld, BabyAIPlan]:
        """The (cached) decoded world and plan of a state."""
        world, result, _ = self._entry(env_state)
        return world, result

    def plan(self, env_state: str | dict[str, Any]) -> BabyAIPlan:
        """:func:`plan_babyai` of a state, cached."""
        return self.analyse(env_state)[1]

    def searching(self, env_state: str | dict[str, Any]) -> bool:
        """Whether the ``"search"`` rule applies to a state (see ``unseen``); cached with its plan."""
        if self.unseen != "search":
            return False
        entry = self._entry(env_state)
        if entry[2] is None:
            world, result, _ = entry
            state = json.loads(env_state) if isinstance(env_state, str) else env_state
            # no plan, or the mission is complete: nothing to search for
            entry[2] = bool(result.distance) and not _focus_in_view(world, state)
        return entry[2]

    def optimal_actions(self, env_state: str | dict[str, Any]) -> list[str]:
        """The actions the feedback counts as best at a state: the planner's optimal actions, or
        ``[SEARCH_ACTION]`` where the ``"search"`` rule applies."""
        if self.searching(env_state):
            return [SEARCH_ACTION]
        return list(self.plan(env_state).optimal_actions)

    def recommend(self, row: dict[str, Any]) -> str | None:
        """The recommended action at the row's state (``None`` when there is no plan)."""
        if not row.get("env_state"):
            return None
        best = self.optimal_actions(row["env_state"])
        if not best:
            return None
        taken = action_of(row)
        if taken in best:
            return taken
        return next(a for a in PREFERENCE if a in best)

    def feedback_for(self, row: dict[str, Any], recommended_action: str) -> str:
        """The feedback text for the row's state, recommending ``recommended_action`` (whether or
        not it is actually optimal: :class:`~ricol_trl.reflectors.NoisyReflector` uses this to
        write wrong feedback that reads like the right one)."""
        world, _ = self.analyse(row["env_state"])
        s = world.start
        focus = _focus(world, s)
        if focus is None:
            return "The mission is already complete."
        rec = BABYAI_ACTIONS.index(recommended_action)
        taken = action_of(row)
        if self.style != "action" and recommended_action == SEARCH_ACTION and self.searching(row["env_state"]):
            # the planner's reasons say where the object is, which the agent cannot see
            if self.style == "brief":
                text = f"'{recommended_action}' is the best action here: it looks around for {focus.noun}, which is not in view."
            elif taken == recommended_action:
                text = f"'{taken}' was right: it looks around for {focus.noun}, which is not in view."
            else:
                text = f"'{taken}' was a mistake here: {focus.noun} is not in view; '{recommended_action}' looks around for it."
        elif self.style == "action":
            text = f"'{recommended_action}' is the best action here."
        elif self.style == "brief":
            text = f"'{recommended_action}' is the best action here: it {_effect(world, s, rec, focus, focus.noun)}."
        elif taken == recommended_action:
            text = f"'{taken}' was right: it {_effect(world, s, rec, focus, focus.noun)}."
        else:
            reason = _mistake_reason(world, s, BABYAI_ACTIONS.index(taken)) if taken in BABYAI_ACTIONS else ""
            if focus.kind == "free_hands" and reason == "your hands are already full":
                reason = ""  # the location sentence says it
            where = _where_text(world, s, focus)
            lead = f"{reason}, and {where}" if reason else where
            text = f"'{taken}' was a mistake here: {lead}; '{recommended_action}' {_effect(world, s, rec, focus, 'it')}."
        if row.get("valid_action") is False and self.style != "brief":
            text = f"Your answer {str(row.get('action', ''))[:40]!r} was not a valid action, so '{taken}' was played. " + text
        return text

    def reflect_row(self, row: dict[str, Any]) -> Reflection:
        """The reflection for one row (its step)."""
        if not row.get("env_state"):
            return Reflection(feedback=None, raw=json.dumps({"error": "no env_state"}))
        try:
            _, result = self.analyse(row["env_state"])
        except (KeyError, TypeError, ValueError) as error:
            return Reflection(feedback=None, error=f"unreadable env_state: {error}")
        summary = {"distance": result.distance, "optimal_actions": result.optimal_actions, "subgoal": result.subgoal}
        if self.searching(row["env_state"]):
            summary["searching"] = True
        raw = json.dumps(summary)
        recommended = self.recommend(row)
        if recommended is None:
            return Reflection(feedback=None, raw=raw, optimal_actions=result.optimal_actions)
        return Reflection(
            feedback=self.feedback_for(row, recommended),
            raw=raw,
            recommended_action=recommended,
            optimal_actions=self.optimal_actions(row["env_state"]),
        )

    def __repr__(self) -> str:
        return f"BabyAIHindsightReflector(style={self.style!r}, unseen={self.unseen!r})"
