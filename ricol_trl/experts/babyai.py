"""A shortest-path planner for BabyAI-Text on the true state: the optimal actions of any state.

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

:class:`~ricol_trl.reflectors.BabyAIHindsightReflector` puts its plans into words; the ``expert``
estimator trains toward its optimal actions.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from typing import Any, Sequence

from minigrid.core.constants import COLOR_TO_IDX, DIR_TO_VEC, OBJECT_TO_IDX, STATE_TO_IDX

from ..envs.babyai import ACTIONS

__all__ = ["BabyAIPlan", "plan_babyai", "in_view", "BabyAIWorld", "ObjectDesc", "cell_noun", "BABYAI_ACTIONS", "VIEW_SIZE"]

#: BabyAI-Text's action set, in minigrid's index order (:data:`ricol_trl.envs.babyai.ACTIONS`).
BABYAI_ACTIONS = tuple(ACTIONS)
#: The actions' indices in :data:`BABYAI_ACTIONS`.
LEFT, RIGHT, FORWARD, PICKUP, DROP, TOGGLE = range(6)

# minigrid's own index tables: the planner reads states in minigrid's encoding (the object, colour
# and door-state codes below are minigrid's; DX/DY are its direction vectors)
OBJECT_NAMES = list(OBJECT_TO_IDX)
COLOR_NAMES = list(COLOR_TO_IDX)
_OBJ = dict(OBJECT_TO_IDX)
_COL = dict(COLOR_TO_IDX)
EMPTY, _WALL, _FLOOR, DOOR, KEY, _BALL, BOX, _GOAL = (_OBJ[n] for n in ("empty", "wall", "floor", "door", "key", "ball", "box", "goal"))
OPEN, _CLOSED, LOCKED = (STATE_TO_IDX[n] for n in ("open", "closed", "locked"))
_EMPTY_CELL = (EMPTY, 0, 0)
CARRIABLE = (KEY, _BALL, BOX)
DX = tuple(int(v[0]) for v in DIR_TO_VEC)  # directions: 0 east, 1 south, 2 west, 3 north
DY = tuple(int(v[1]) for v in DIR_TO_VEC)
#: BabyAI's egocentric view (minigrid's ``agent_view_size`` of every BabyAI level).
VIEW_SIZE = 7


@dataclass(frozen=True)
class ObjectDesc:
    """An object a subgoal names: its minigrid type code and colour code (``None``: any colour)."""

    type: int
    color: int | None

    def matches(self, cell: Sequence[int] | None) -> bool:
        return cell is not None and cell[0] == self.type and (self.color is None or cell[1] == self.color)

    def noun(self) -> str:
        kind = OBJECT_NAMES[self.type]
        return f"the {COLOR_NAMES[self.color]} {kind}" if self.color is not None else f"the {kind}"


@dataclass
class _Stage:
    role: str  # goto, pickup, open, putnext
    desc: ObjectDesc
    fixed: ObjectDesc | None = None  # putnext: the object to put the carried one next to
    key_colors: frozenset = frozenset()  # open: colours of locked matching doors


def cell_noun(cell: Sequence[int]) -> str:
    """The noun phrase for an encoded grid cell, e.g. ``"the locked red door"``."""
    kind = OBJECT_NAMES[cell[0]]
    if kind == "wall":
        return "the wall"
    color = COLOR_NAMES[cell[1]] if 0 <= cell[1] < len(COLOR_NAMES) else ""
    if kind == "door":
        state = {OPEN: "open", _CLOSED: "closed", LOCKED: "locked"}.get(cell[2], "")
        return f"the {state} {color} door".replace("  ", " ")
    return f"the {color} {kind}"


class BabyAIWorld:
    """The decoded grid and the mission's remaining subgoals of one recorded state, with
    minigrid's rules as a step function over planner states ``(x, y, direction, carried, grid
    changes, subgoal index)`` (:attr:`start` is the recorded one)."""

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
                    if desc.matches(cell) and cell[2] == LOCKED
                )
            self.stages.append(stage)
            i += 1
        carrying = state.get("carrying")
        carry = None if not carrying else (_OBJ[carrying[0]], _COL[carrying[1]])
        x, y = (int(v) for v in state["agent_pos"])
        self.start = (x, y, int(state["agent_dir"]), carry, (), 0)

    @staticmethod
    def _desc(target: dict[str, Any]) -> ObjectDesc:
        color = target.get("color")
        return ObjectDesc(_OBJ[target["type"]], None if color is None else _COL[color])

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
        return kind in (EMPTY, _FLOOR, _GOAL) or (kind == DOOR and cell[2] == OPEN)

    # -- what serves the mission ------------------------------------------------------------

    def useful(self, obj: Sequence[int], k: int) -> bool:
        """Whether holding ``obj`` (type, color) can serve a subgoal from ``k`` on."""
        for stage in self.stages[k:]:
            if stage.role in ("pickup", "putnext") and stage.desc.matches(obj):
                return True
            if stage.role == "open" and obj[0] == KEY and obj[1] in stage.key_colors:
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
        fx, fy = x + DX[d], y + DY[d]
        if stage.role == "goto":
            return stage.desc.matches(self.cell(fx, fy, overlay))
        if stage.role == "pickup":
            return action == PICKUP and prev[3] is None and carry is not None and stage.desc.matches(carry)
        if stage.role == "open":
            front = self.cell(fx, fy, overlay)
            return action == TOGGLE and stage.desc.matches(front) and front[2] == OPEN
        if stage.role == "putnext":
            return (
                action == DROP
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
        fx, fy = x + DX[d], y + DY[d]
        if a == LEFT:
            new = (x, y, (d + 3) % 4, carry, overlay, k)
        elif a == RIGHT:
            new = (x, y, (d + 1) % 4, carry, overlay, k)
        else:
            front = self.cell(fx, fy, overlay)
            if a == FORWARD:
                if not self.passable(front):
                    return None
                new = (fx, fy, d, carry, overlay, k)
            elif a == PICKUP:
                if carry is not None or front[0] not in CARRIABLE:
                    return None
                if not relaxed and not self.useful(front, k):
                    return None
                new = (x, y, d, (front[0], front[1]), self._set(overlay, fx, fy, _EMPTY_CELL), k)
            elif a == DROP:
                if carry is None or front[0] != EMPTY:
                    return None
                if not relaxed and not self._drop_ok(carry, k, fx, fy, overlay):
                    return None
                new = (x, y, d, None, self._set(overlay, fx, fy, (carry[0], carry[1], 0)), k)
            elif a == TOGGLE:
                if front[0] == BOX and relaxed and not self.useful(front, k):
                    new = (x, y, d, carry, self._set(overlay, fx, fy, _EMPTY_CELL), k)  # destroys the box
                elif front[0] != DOOR:
                    return None
                elif front[2] == LOCKED:
                    if carry != (KEY, front[1]):
                        return None
                    new = (x, y, d, carry, self._set(overlay, fx, fy, (DOOR, front[1], OPEN)), k)
                elif front[2] == _CLOSED:
                    new = (x, y, d, carry, self._set(overlay, fx, fy, (DOOR, front[1], OPEN)), k)
                else:
                    if not relaxed:
                        return None
                    new = (x, y, d, carry, self._set(overlay, fx, fy, (DOOR, front[1], _CLOSED)), k)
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
            wx, wy = x + forward * DX[d] - right * DY[d], y + forward * DY[d] + right * DX[d]
            if 0 <= wx < grid.width and 0 <= wy < grid.height:
                cells.append((wx, wy))
    return cells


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


def _subgoal_text(world: BabyAIWorld, k: int) -> str:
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
    world = BabyAIWorld(state)
    result = world.search(world.start, relaxed=True, max_states=max_states)
    if result is None:  # over budget: the pruned search (objects handled only for the mission)
        result = world.search(world.start, relaxed=False, max_states=max_states)
    if result is None:
        return BabyAIPlan(None, [], _subgoal_text(world, 0))
    distance, mask = result
    return BabyAIPlan(distance, [a for i, a in enumerate(BABYAI_ACTIONS) if mask >> i & 1], _subgoal_text(world, 0))
