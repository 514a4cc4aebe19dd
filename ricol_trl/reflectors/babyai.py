"""Scripted hindsight feedback for BabyAI-Text: a shortest-path expert on the true state.

This is the hand-crafted feedback of the paper's section 6.6 (and the reflector of the offline
demo). For every step, :class:`BabyAIHindsightReflector` reads the true state recorded in the
row's ``env_state`` (agent pose, carried object, the full grid and the mission's targets, see
:meth:`ricol_trl.envs.babyai.BabyAITextEnv.state`), plans with :func:`plan_babyai` and says in
plain words whether the action taken was on a shortest path to success and, if not, which action
is and why.

The planner
-----------
:func:`plan_babyai` is a breadth-first search over ``(x, y, direction, carried object, grid
changes, subgoal index)``, stepping minigrid's own rules on the decoded grid: turns, moving onto
free cells and open doors, picking up keys/balls/boxes, dropping on a free cell, opening and
unlocking doors (with the key of the door's colour). The subgoals are the mission's targets not yet
completed, in order, and each completes exactly as minigrid's verifier decides:

* ``goto``: the agent faces an object matching the description;
* ``pickup``: ``pick up`` with empty hands takes a matching object;
* ``open``: ``toggle`` opens a matching door (a locked one needs its key: fetch it first);
* ``putnext`` (targets ``move`` + ``next_to``): ``drop`` the carried ``move`` object on a cell
  next to (not diagonally) a ``next_to`` object;
* ``pick_up_seq_go_to``: the ``pickup`` target, then the ``goto`` one (a step can finish both).

The search follows every rule (any object may be picked up, e.g. to clear a way, dropped on any
free cell, a box destroyed by ``toggle``; only destroying an object the mission needs is left
out); past ``max_states`` states it falls back to a pruned search that handles objects only when
that serves the mission (a target, the key of a locked target door; dropping to free the hands,
to finish a put-next or to go to a carried target). It tracks, for every state, the set of first
actions that reach it in the fewest steps, so it returns the exact set of **optimal actions**
(every action that starts some shortest path) and the distance; both were checked against a
brute-force search over copies of the real minigrid environment. Known gap: minigrid's ``goto`` verifier
remembers a target's old position while it is carried (until the next ``drop``); the planner
does not exploit that.
"""

from __future__ import annotations

import json
from collections import OrderedDict
from dataclasses import dataclass, field
from typing import Any, Sequence

from minigrid.core.constants import COLOR_TO_IDX, DIR_TO_VEC, OBJECT_TO_IDX, STATE_TO_IDX

from ..envs.babyai import ACTIONS
from .base import HindsightView, Reflection, ScriptedReflector, action_of

__all__ = ["BabyAIPlan", "plan_babyai", "in_view", "BabyAIHindsightReflector", "BABYAI_ACTIONS"]

#: BabyAI-Text's action set, in minigrid's index order (:data:`ricol_trl.envs.babyai.ACTIONS`).
BABYAI_ACTIONS = tuple(ACTIONS)
_LEFT, _RIGHT, _FORWARD, _PICKUP, _DROP, _TOGGLE = range(6)

# minigrid's own index tables: the planner reads states in minigrid's encoding
_OBJECTS = list(OBJECT_TO_IDX)
_COLORS = list(COLOR_TO_IDX)
_OBJ = dict(OBJECT_TO_IDX)
_COL = dict(COLOR_TO_IDX)
_EMPTY, _WALL, _FLOOR, _DOOR, _KEY, _BALL, _BOX, _GOAL = (_OBJ[n] for n in ("empty", "wall", "floor", "door", "key", "ball", "box", "goal"))
_OPEN, _CLOSED, _LOCKED = (STATE_TO_IDX[n] for n in ("open", "closed", "locked"))
_EMPTY_CELL = (_EMPTY, 0, 0)
_CARRIABLE = (_KEY, _BALL, _BOX)
_DX = tuple(int(v[0]) for v in DIR_TO_VEC)  # directions: 0 east, 1 south, 2 west, 3 north
_DY = tuple(int(v[1]) for v in DIR_TO_VEC)

#: The phrasings of :class:`BabyAIHindsightReflector` (see its ``style`` argument).
STYLES = ("brief", "action", "recommend")
#: What :class:`BabyAIHindsightReflector` recommends while no object of the current subgoal is in
#: the agent's view (see its ``unseen`` argument).
UNSEEN_RULES = ("plan", "search")
#: The action of the ``"search"`` rule: turning one way only scans a room in at most three turns.
SEARCH_ACTION = "turn left"
#: BabyAI's egocentric view (minigrid's ``agent_view_size`` of every BabyAI level).
VIEW_SIZE = 7

#: Which optimal action is recommended when several are (and the one taken is not among them).
PREFERENCE = ("pick up", "toggle", "drop", "go forward", "turn left", "turn right")


@dataclass(frozen=True)
class _Desc:
    type: int
    color: int | None

    def matches(self, cell: Sequence[int] | None) -> bool:
        return cell is not None and cell[0] == self.type and (self.color is None or cell[1] == self.color)

    def noun(self) -> str:
        kind = _OBJECTS[self.type]
        return f"the {_COLORS[self.color]} {kind}" if self.color is not None else f"the {kind}"


@dataclass
class _Stage:
    role: str  # goto, pickup, open, putnext
    desc: _Desc
    fixed: _Desc | None = None  # putnext: the object to put the carried one next to
    key_colors: frozenset = frozenset()  # open: colours of locked matching doors


def _noun(cell: Sequence[int]) -> str:
    kind = _OBJECTS[cell[0]]
    if kind == "wall":
        return "the wall"
    color = _COLORS[cell[1]] if 0 <= cell[1] < len(_COLORS) else ""
    if kind == "door":
        state = {_OPEN: "open", _CLOSED: "closed", _LOCKED: "locked"}.get(cell[2], "")
        return f"the {state} {color} door".replace("  ", " ")
    return f"the {color} {kind}"


def _steps(n: int) -> str:
    return f"{n} step" if n == 1 else f"{n} steps"


class _World:
    """The decoded grid and the mission's remaining subgoals of one recorded state."""

    def __init__(self, state: dict[str, Any]):
        grid = state["grid"]
        self.width = len(grid)
        self.height = len(grid[0]) if grid else 0
        self.base = [[tuple(int(v) for v in cell) for cell in column] for column in grid]
        self.stages: list[_Stage] = []
        targets = [t for t in state.get("targets") or [] if not t.get("completed")]
        i = 0
        while i < len(targets):
            target = targets[i]
            desc = self._desc(target)
            if target["role"] == "move":
                fixed = self._desc(targets[i + 1]) if i + 1 < len(targets) else None
                self.stages.append(_Stage("putnext", desc, fixed))
                i += 2
                continue
            if target["role"] == "next_to":  # a lone next_to (should not happen): skip it
                i += 1
                continue
            stage = _Stage(target["role"], desc)
            if stage.role == "open":
                stage.key_colors = frozenset(
                    cell[1]
                    for column in self.base
                    for cell in column
                    if desc.matches(cell) and cell[2] == _LOCKED
                )
            self.stages.append(stage)
            i += 1
        carrying = state.get("carrying")
        carry = None if not carrying else (_OBJ[carrying[0]], _COL[carrying[1]])
        x, y = (int(v) for v in state["agent_pos"])
        self.start = (x, y, int(state["agent_dir"]), carry, (), 0)

    @staticmethod
    def _desc(target: dict[str, Any]) -> _Desc:
        color = target.get("color")
        return _Desc(_OBJ[target["type"]], None if color is None else _COL[color])

    # -- grid -------------------------------------------------------------------------------

    def cell(self, x: int, y: int, overlay: tuple) -> tuple[int, int, int]:
        for pos, value in overlay:
            if pos[0] == x and pos[1] == y:
                return value
        if 0 <= x < self.width and 0 <= y < self.height:
            return self.base[x][y]
        return (_WALL, 0, 0)

    def _set(self, overlay: tuple, x: int, y: int, value: tuple) -> tuple:
        rest = [entry for entry in overlay if entry[0] != (x, y)]
        if self.base[x][y] != value:
            rest.append(((x, y), value))
        return tuple(sorted(rest))

    @staticmethod
    def passable(cell: Sequence[int]) -> bool:
        kind = cell[0]
        return kind in (_EMPTY, _FLOOR, _GOAL) or (kind == _DOOR and cell[2] == _OPEN)

    # -- what serves the mission ------------------------------------------------------------

    def useful(self, obj: Sequence[int], k: int) -> bool:
        """Whether holding ``obj`` (type, color) can serve a subgoal from ``k`` on."""
        for stage in self.stages[k:]:
            if stage.role in ("pickup", "putnext") and stage.desc.matches(obj):
                return True
            if stage.role == "open" and obj[0] == _KEY and obj[1] in stage.key_colors:
                return True
        return False

    def _next_to_fixed(self, stage: _Stage, x: int, y: int, overlay: tuple) -> bool:
        if stage.fixed is None:
            return False
        return any(stage.fixed.matches(self.cell(x + dx, y + dy, overlay)) for dx, dy in ((1, 0), (-1, 0), (0, 1), (0, -1)))

    def _drop_ok(self, carry: tuple, k: int, fx: int, fy: int, overlay: tuple) -> bool:
        stage = self.stages[k] if k < len(self.stages) else None
        if stage is not None and stage.role == "putnext" and stage.desc.matches(carry):
            return self._next_to_fixed(stage, fx, fy, overlay)
        if stage is not None and stage.role == "goto" and stage.desc.matches(carry):
            return True
        return not self.useful(carry, k)

    def _completes(self, stage: _Stage, prev: tuple, action: int, new: tuple) -> bool:
        x, y, d, carry, overlay, _ = new
        fx, fy = x + _DX[d], y + _DY[d]
        if stage.role == "goto":
            return stage.desc.matches(self.cell(fx, fy, overlay))
        if stage.role == "pickup":
            return action == _PICKUP and prev[3] is None and carry is not None and stage.desc.matches(carry)
        if stage.role == "open":
            front = self.cell(fx, fy, overlay)
            return action == _TOGGLE and stage.desc.matches(front) and front[2] == _OPEN
        if stage.role == "putnext":
            return (
                action == _DROP
                and prev[3] is not None
                and stage.desc.matches(prev[3])
                and self._next_to_fixed(stage, fx, fy, overlay)
            )
        return False

    # -- dynamics ---------------------------------------------------------------------------

    def step(self, s: tuple, a: int, relaxed: bool = False) -> tuple | None:
        """The state after action ``a`` (``None``: the action changes nothing or, unless
        ``relaxed``, cannot serve the mission)."""
        x, y, d, carry, overlay, k = s
        fx, fy = x + _DX[d], y + _DY[d]
        if a == _LEFT:
            new = (x, y, (d + 3) % 4, carry, overlay, k)
        elif a == _RIGHT:
            new = (x, y, (d + 1) % 4, carry, overlay, k)
        else:
            front = self.cell(fx, fy, overlay)
            if a == _FORWARD:
                if not self.passable(front):
                    return None
                new = (fx, fy, d, carry, overlay, k)
            elif a == _PICKUP:
                if carry is not None or front[0] not in _CARRIABLE:
                    return None
                if not relaxed and not self.useful(front, k):
                    return None
                new = (x, y, d, (front[0], front[1]), self._set(overlay, fx, fy, _EMPTY_CELL), k)
            elif a == _DROP:
                if carry is None or front[0] != _EMPTY:
                    return None
                if not relaxed and not self._drop_ok(carry, k, fx, fy, overlay):
                    return None
                new = (x, y, d, None, self._set(overlay, fx, fy, (carry[0], carry[1], 0)), k)
            elif a == _TOGGLE:
                if front[0] == _BOX and relaxed and not self.useful(front, k):
                    new = (x, y, d, carry, self._set(overlay, fx, fy, _EMPTY_CELL), k)  # destroys the box
                elif front[0] != _DOOR:
                    return None
                elif front[2] == _LOCKED:
                    if carry != (_KEY, front[1]):
                        return None
                    new = (x, y, d, carry, self._set(overlay, fx, fy, (_DOOR, front[1], _OPEN)), k)
                elif front[2] == _CLOSED:
                    new = (x, y, d, carry, self._set(overlay, fx, fy, (_DOOR, front[1], _OPEN)), k)
                else:
                    if not relaxed:
                        return None
                    new = (x, y, d, carry, self._set(overlay, fx, fy, (_DOOR, front[1], _CLOSED)), k)
            else:
                return None
        done = k
        while done < len(self.stages) and self._completes(self.stages[done], s, a, new):
            done += 1
        if done != k:
            new = new[:5] + (done,)
        return new

    def search(self, start: tuple, relaxed: bool, max_states: int) -> tuple[int, int] | None:
        """Layered BFS; ``(distance, mask of optimal first actions)`` or ``None``."""
        goal = len(self.stages)
        if start[5] >= goal:
            return 0, 0
        layer: dict[tuple, int] = {}
        for a in range(6):
            new = self.step(start, a, relaxed)
            if new is not None and new != start:
                layer[new] = layer.get(new, 0) | (1 << a)
        seen = {start, *layer}
        depth = 1
        while layer:
            mask = 0
            for state, m in layer.items():
                if state[5] >= goal:
                    mask |= m
            if mask:
                return depth, mask
            if len(seen) > max_states:
                return None
            following: dict[tuple, int] = {}
            for state, m in layer.items():
                for a in range(6):
                    new = self.step(state, a, relaxed)
                    if new is None or new in seen:
                        continue
                    following[new] = following.get(new, 0) | m
            seen.update(following)
            layer = following
            depth += 1
        return None


def in_view(state: dict[str, Any], view_size: int = VIEW_SIZE) -> list[tuple[int, int]]:
    """The grid cells the agent sees in ``state`` (an ``env_state`` dict), as minigrid computes
    its observation: the ``view_size`` square ahead of the agent, rotated to the agent's frame,
    with cells hidden behind walls and closed doors removed (``Grid.process_vis``)."""
    import numpy as np
    from minigrid.core.grid import Grid

    grid, _ = Grid.decode(np.asarray(state["grid"], dtype=np.uint8))
    x, y = (int(v) for v in state["agent_pos"])
    d = int(state["agent_dir"])
    half = view_size // 2
    top_x, top_y = {0: (x, y - half), 1: (x - half, y), 2: (x - view_size + 1, y - half), 3: (x - half, y - view_size + 1)}[d]
    view = grid.slice(top_x, top_y, view_size, view_size)
    for _ in range(d + 1):
        view = view.rotate_left()
    visible = view.process_vis(agent_pos=(half, view_size - 1))
    cells = []
    for i in range(view_size):
        for j in range(view_size):
            if not visible[i, j]:
                continue
            # undo the rotation: view cell (i, j) lies ``forward`` cells ahead and ``right`` to the right
            forward, right = view_size - 1 - j, i - half
            wx, wy = x + forward * _DX[d] - right * _DY[d], y + forward * _DY[d] + right * _DX[d]
            if 0 <= wx < grid.width and 0 <= wy < grid.height:
                cells.append((wx, wy))
    return cells


def _focus_in_view(world: "_World", state: dict[str, Any]) -> bool:
    """Whether the agent sees what it must deal with now (an object of the current subgoal, or
    its own hands: carrying is always seen)."""
    focus = _focus(world, world.start)
    if focus is None or focus.kind != "object" or focus.pos is None or focus.desc is None:
        return True
    return any(focus.desc.matches(world.base[cx][cy]) for cx, cy in in_view(state))


@dataclass
class BabyAIPlan:
    """What :func:`plan_babyai` found for one state.

    Attributes:
        distance: the fewest actions to complete the mission (``None``: no way found; ``0``: the
            mission is already complete).
        optimal_actions: every action that starts some shortest path, in :data:`BABYAI_ACTIONS`
            order.
        subgoal: the current subgoal in words (e.g. ``"go to the green key"``).
    """

    distance: int | None
    optimal_actions: list[str] = field(default_factory=list)
    subgoal: str = ""


def _subgoal_text(world: _World, k: int) -> str:
    if k >= len(world.stages):
        return "done"
    stage = world.stages[k]
    noun = stage.desc.noun()
    if stage.role == "goto":
        return f"go to {noun}"
    if stage.role == "pickup":
        return f"pick up {noun}"
    if stage.role == "open":
        return f"open {noun}"
    return f"put {noun} next to {stage.fixed.noun() if stage.fixed else 'the object'}"


def plan_babyai(state: dict[str, Any] | str, max_states: int = 200_000) -> BabyAIPlan:
    """Shortest-path analysis of a BabyAI state (an ``env_state`` dict or its JSON).

    Returns the distance to success and every optimal action (see the module docstring).
    """
    if isinstance(state, str):
        state = json.loads(state)
    world = _World(state)
    result = world.search(world.start, relaxed=True, max_states=max_states)
    if result is None:  # over budget: the pruned search (objects handled only for the mission)
        result = world.search(world.start, relaxed=False, max_states=max_states)
    if result is None:
        return BabyAIPlan(None, [], _subgoal_text(world, 0))
    distance, mask = result
    return BabyAIPlan(distance, [a for i, a in enumerate(BABYAI_ACTIONS) if mask >> i & 1], _subgoal_text(world, 0))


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
    desc: _Desc | None = None  # what the object is (any object it matches will do)


def _relative(x: int, y: int, d: int, pos: tuple[int, int]) -> tuple[int, int]:
    vx, vy = pos[0] - x, pos[1] - y
    fx, fy = _DX[d], _DY[d]
    rx, ry = -fy, fx  # minigrid's right vector
    return vx * fx + vy * fy, vx * rx + vy * ry  # (forward, right)


def _where(forward: int, right: int) -> str:
    if forward == 1 and right == 0:
        return "right in front of you"
    parts = []
    if right:
        parts.append(f"{_steps(abs(right))} {'right' if right > 0 else 'left'}")
    if forward > 0:
        parts.append(f"{_steps(forward)} forward")
    elif forward < 0:
        parts.append(f"{_steps(-forward)} behind you")
    return " and ".join(parts) if parts else "where you stand"


def _nearest(world: _World, s: tuple, desc: _Desc) -> tuple[int, int] | None:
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
    return f"the {_COLORS[carry[1]]} {_OBJECTS[carry[0]]}"


def _focus(world: _World, s: tuple) -> _Focus | None:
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
        if door is not None and door[2] == _LOCKED and carry != (_KEY, door[1]):
            key = _Desc(_KEY, door[1])
            purpose = f"to unlock the {_COLORS[door[1]]} door"
            if carry is not None:
                return _Focus("free_hands", key.noun(), None, purpose=f"to pick up {key.noun()}", carried=carried)
            return _Focus("object", key.noun(), _nearest(world, s, key), purpose=purpose, desc=key)
        noun = f"the {_COLORS[door[1]]} door" if door is not None else stage.desc.noun()
        return _Focus("object", noun, door_pos, carried=carried, desc=stage.desc)
    # putnext
    if carry is not None and stage.desc.matches(carry):
        fixed = stage.fixed or stage.desc
        return _Focus("object", fixed.noun(), _nearest(world, s, fixed), purpose=f"to put {carried} next to it", carried=carried, desc=fixed)
    if carry is not None:
        return _Focus("free_hands", stage.desc.noun(), None, purpose=f"to pick up {stage.desc.noun()}", carried=carried)
    return _Focus("object", stage.desc.noun(), _nearest(world, s, stage.desc), purpose="to move it", desc=stage.desc)


def _where_text(world: _World, s: tuple, focus: _Focus) -> str:
    if focus.kind == "free_hands":
        return f"your hands are full with {focus.carried} and you need them free {focus.purpose}"
    if focus.pos is None:
        if focus.purpose == "you must go to":
            return f"you carry {focus.noun}, which you must go to"
        return f"{focus.noun} is out of reach"
    forward, right = _relative(s[0], s[1], s[2], focus.pos)
    purpose = f" ({focus.purpose})" if focus.purpose and focus.purpose != "to move it" else ""
    return f"{focus.noun}{purpose} is {_where(forward, right)}"


def _effect(world: _World, s: tuple, a: int, focus: _Focus, noun: str) -> str:
    new = world.step(s, a, relaxed=True)
    x, y, d, carry, overlay, k = s
    front = world.cell(x + _DX[d], y + _DY[d], overlay)
    finishes = new is not None and new[5] >= len(world.stages) > k
    text = None
    if a in (_LEFT, _RIGHT):
        if focus.kind == "free_hands":
            nd = (d + (3 if a == _LEFT else 1)) % 4
            free = world.cell(x + _DX[nd], y + _DY[nd], overlay)[0] == _EMPTY
            text = "turns you to face a free cell" if free else "turns you toward a free spot"
        elif focus.pos is not None:
            nd = (d + (3 if a == _LEFT else 1)) % 4
            forward, right = _relative(x, y, nd, focus.pos)
            if forward == 1 and right == 0:
                text = f"faces {noun}"
            elif right == 0 and forward > 0:
                text = f"turns you toward {noun}"
            else:
                text = f"turns you onto a shortest way to {noun}"
        else:
            text = "turns you toward a free cell"
    elif a == _FORWARD:
        if focus.pos is not None:
            before = abs(focus.pos[0] - x) + abs(focus.pos[1] - y)
            nx, ny = (new[0], new[1]) if new is not None else (x + _DX[d], y + _DY[d])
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
    elif a == _PICKUP:
        text = f"picks up {_noun(front)}" if front[0] in _CARRIABLE else f"picks up {noun}"
    elif a == _DROP:
        if focus.kind == "free_hands":
            text = f"puts down {focus.carried} and frees your hands"
        elif focus.purpose.startswith("to put"):
            text = f"puts {focus.carried} down next to {focus.noun}"
        elif focus.purpose == "you must go to":
            text = f"puts {noun} down right in front of you"
        else:
            text = f"puts down {_carried_noun(carry)}" if carry is not None else f"drops {noun}"
    elif a == _TOGGLE:
        if front[0] == _DOOR and front[2] == _LOCKED:
            text = f"unlocks and opens the {_COLORS[front[1]]} door"
        elif front[0] == _DOOR:
            text = f"opens the {_COLORS[front[1]]} door"
        else:
            text = f"opens {noun}"
    if finishes:
        text += ", which completes the mission"
    return text


def _mistake_reason(world: _World, s: tuple, a: int) -> str:
    x, y, d, carry, overlay, k = s
    front = world.cell(x + _DX[d], y + _DY[d], overlay)
    if a == _FORWARD:
        return "" if world.passable(front) else f"you bump into {_noun(front)}"
    if a == _PICKUP:
        if carry is not None:
            return "your hands are already full"
        if front[0] not in _CARRIABLE:
            return "there is nothing to pick up in front of you"
        return "" if world.useful(front, k) else f"you do not need {_noun(front)}"
    if a == _DROP:
        if carry is None:
            return "you carry nothing to drop"
        if front[0] != _EMPTY:
            return "the cell in front of you is not free"
        return f"you still need {_carried_noun(carry)}" if world.useful(carry, k) else ""
    if a == _TOGGLE:
        if front[0] == _DOOR and front[2] == _LOCKED and carry != (_KEY, front[1]):
            return f"{_noun(front)} does not open without the {_COLORS[front[1]]} key"
        if front[0] == _DOOR and front[2] == _OPEN:
            return f"it closes the {_COLORS[front[1]]} door"
        if front[0] == _BOX:
            return f"it destroys {_noun(front)}"
        if front[0] != _DOOR:
            return "there is nothing to open in front of you"
    return ""


class BabyAIHindsightReflector(ScriptedReflector):
    """Scripted hindsight expert for BabyAI-Text (the paper's hand-crafted feedback, section 6.6).

    Args:
        style: ``"brief"`` (default) only names the best action and what it does, never the
            action taken; ``"action"`` names the best action and nothing else (``"'go forward'
            is the best action here."``), the phrasing that moves SmolLM2-135M furthest toward
            the expert (docs/ricl_evidence.md, benchmarks/icl_signal.py); ``"recommend"`` judges the action taken and names the best one with the
            reason. ``brief`` is the default because of the priming control of
            docs/ricl_evidence.md: SmolLM2-135M raises the probability of any action the feedback
            names, also when it calls it a mistake ("'Y' was a mistake here" moved log pi(Y) by
            +3.4 nats), so feedback that names the mistake teaches a small model the mistake.
            ``recommend`` suits models that pass that control.
        unseen: what to recommend while no object of the current subgoal is in the agent's view
            (:func:`in_view`, minigrid's own visibility). ``"plan"`` (default): the planner's
            optimal actions, which then depend on what the agent cannot see (whether the target
            lies behind it to the left or to the right). ``"search"``: :data:`SEARCH_ACTION`
            (``"turn left"``), the same action for every such view, so that a policy that acts on
            its observation alone can follow the feedback without turning back and forth; in a
            single room, turning one way brings the object into view within three turns.
            ``optimal_actions`` is then ``["turn left"]`` too (the ``expert`` estimator's
            target). Suited to single-room levels (goto, pickup, putnext): turning never leaves
            a room. Measured on goto in docs/trainer.md.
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
        entry = [_World(state), plan_babyai(state, max_states=self.max_states), None]
        self._cache[key] = entry
        if len(self._cache) > self.cache_size:
            self._cache.popitem(last=False)
        return entry

    def analyse(self, env_state: str | dict[str, Any]) -> tuple[_World, BabyAIPlan]:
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
