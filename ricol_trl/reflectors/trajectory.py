"""Hindsight feedback for BabyAI-Text from the episode's text alone: a scripted stand-in for an LLM.

:class:`~ricol_trl.reflectors.BabyAIHindsightReflector` reads each row's hidden ``env_state`` (the
full grid, the agent's true pose, the mission's targets) and plans on it. An LLM reflector gets
much less: the mission, the observation text of every step, the actions, the rewards and the
outcome. :class:`BabyAITrajectoryReflector` is a scripted reflector restricted to exactly that, so
that what a reflector could infer from the text can be measured without a language model:

1. **Dead reckoning.** The agent starts at ``(0, 0)`` facing ``"north"`` of a frame of its own
   (the episode's world frame up to a rotation and a shift, unknown and not needed); ``turn left``
   and ``turn right`` rotate it and ``go forward`` moves it one cell, unless the move was blocked.
   A move is blocked exactly when the cell ahead holds a wall or an object that is not an open door
   -- which the observation before the move says (``a wall 1 step forward``, ``a red ball 1 step
   forward``). The observation after it must agree (a blocked move leaves the view unchanged, a
   real one changes it); where they disagree, or an action is unknown, the pose is lost and a
   new frame starts at the next step (:func:`dead_reckon`).
2. **A map of what was seen.** Every observation places what it names (``N steps forward``, ``M
   steps left/right``) in the agent's frame, then in the episode's: walls, objects by colour and
   type, doors with their state; the cells a scan passed before reaching the thing it reports are
   free. A ``pick up``, ``drop`` or ``toggle`` that can change the cell ahead ends what later
   views say about that cell (objects move only by the agent's hands). A wall seen straight
   ahead, left or right stands for the whole straight wall of the room it belongs to.
3. **The target, in hindsight.** The mission's objects (``go to the X``, ``pick up the X``,
   ``open the X door``, ``put the X next to the Y``, ``pick up the X, then go to the Y``) are
   looked up on the map built from step ``t`` and every later step: a target the agent saw only
   later still locates it at step ``t``.
4. **The label.** A breadth-first search on that map, under minigrid's rules (turns, moves onto
   free cells and open doors, picking up what the mission needs, dropping, unlocking a door with
   its key) gives every action that starts a shortest way to complete the mission; cells never
   seen count as free, within the walls seen. Steps it cannot judge -- the target (or the key of
   its locked door) is not seen from step ``t`` on, the mission is not one it reads, no way is
   found -- get no feedback (``None``: an empty string in the dataset, hence zero advantage),
   never a guess.

It never reads ``env_state``, the reset ``seed``, the planner of :mod:`ricol_trl.experts` or any
other column the agent could not have seen; :meth:`BabyAITrajectoryReflector.step_input` (the
cache key's input) is exactly what it reads.
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass, field
from typing import Any, Iterable, Sequence

from minigrid.core.constants import COLOR_TO_IDX, DIR_TO_VEC, STATE_TO_IDX

from ..envs.babyai import ACTIONS
from .babyai import PREFERENCE, SEARCH_ACTION
from .base import HindsightView, Reflection, Reflector, action_of, stable_json

__all__ = [
    "BabyAITrajectoryReflector",
    "BabyAIView",
    "Thing",
    "Desc",
    "Stage",
    "Mission",
    "READ_COLUMNS",
    "DIRECTIONS",
    "dead_reckon",
    "parse_mission",
    "parse_observation",
]

#: The trajectory columns :class:`BabyAITrajectoryReflector` reads (an LLM reflector's inputs):
#: nothing else of a row, ``env_state`` and ``seed`` least of all.
READ_COLUMNS = ("episode_id", "step", "mission", "observation", "action", "action_played", "valid_action", "reward",
                "next_observation", "terminated", "truncated", "episode_success")

#: Directions of the reconstructed frame, indexed as minigrid's (``y`` grows southward).
DIRECTIONS = ("east", "south", "west", "north")
_DX = tuple(int(v[0]) for v in DIR_TO_VEC)   # minigrid's own direction vectors, as the env uses
_DY = tuple(int(v[1]) for v in DIR_TO_VEC)
_NORTH = 3
#: How far the agent sees: 6 cells ahead, 3 to each side (BabyAI's 7x7 egocentric view).
_SEE_FORWARD, _SEE_SIDE = 6, 3

# the words the environment writes come from minigrid's names (ricol_trl.envs.babyai.describe)
_COLORS = tuple(COLOR_TO_IDX)
_TYPES = ("key", "ball", "box", "door")
_CARRIABLE = ("key", "ball", "box")
_DOOR_STATES = tuple(STATE_TO_IDX)

# "a wall 2 steps forward"; "a red ball 1 step left and 3 steps forward"; "a locked grey door 2 steps right"
_WALL_LINE = re.compile(r"^a wall (\d+) steps? (forward|left|right)$")
_OBJECT_LINE = re.compile(
    rf"^an? (?:({'|'.join(_DOOR_STATES)}) )?({'|'.join(_COLORS)}) ({'|'.join(_TYPES)}) "
    r"(?:(\d+) steps? (left|right))?(?: and )?(?:(\d+) steps? forward)?$"
)
_CARRY_LINE = re.compile(rf"^You carry an? ({'|'.join(_COLORS)}) ({'|'.join(_TYPES)})$")
_DESC = rf"(?:the|a) (?:({'|'.join(_COLORS)}) )?({'|'.join(_TYPES)})"


# ---------------------------------------------------------------------------------------------
# Reading the text
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Thing:
    """What occupies a cell: ``kind`` ``"wall"``, ``"key"``, ``"ball"``, ``"box"`` or ``"door"``;
    ``color`` (``""`` for walls); ``state`` of a door (``open``/``closed``/``locked``, else ``""``)."""

    kind: str
    color: str = ""
    state: str = ""

    @property
    def passable(self) -> bool:
        """Whether the agent can step onto it (an open door; walls and objects block)."""
        return self.kind == "door" and self.state == "open"


_WALL = Thing("wall")


@dataclass(frozen=True)
class BabyAIView:
    """One observation text, parsed.

    Attributes:
        carrying: ``(color, type)`` of the carried object (``"You carry a red ball"``), else ``None``.
        walls: ``(direction, distance)`` of the walls the forward, left and right scans reached.
        objects: ``(forward, right, thing)`` of every other object in view, in the agent's frame
            (``right`` negative to the left).
    """

    carrying: tuple[str, str] | None = None
    walls: tuple[tuple[str, int], ...] = ()
    objects: tuple[tuple[int, int, Thing], ...] = ()

    def scene(self) -> tuple:
        """What is in view, independent of the order of the lines and of the carried object."""
        return tuple(sorted(self.walls)), tuple(sorted(self.objects, key=lambda o: (o[0], o[1], o[2].kind, o[2].color)))

    def things(self) -> Iterable[tuple[int, int, Thing]]:
        """Everything in view as ``(forward, right, thing)``, walls included."""
        for direction, distance in self.walls:
            forward, right = {"forward": (distance, 0), "left": (0, -distance), "right": (0, distance)}[direction]
            yield forward, right, _WALL
        yield from self.objects

    def at(self, forward: int, right: int) -> Thing | None:
        """The thing reported at ``(forward, right)``, if any."""
        return next((thing for f, r, thing in self.things() if (f, r) == (forward, right)), None)

    def front(self) -> Thing | None:
        """The cell ahead (always in view): a wall, an object, or ``None`` when it is free."""
        return self.at(1, 0)

    def free_cells(self) -> Iterable[tuple[int, int]]:
        """Cells the view shows free: those the forward, left and right scans passed before what
        they report (or to the edge of the view when they report nothing)."""
        for df, dr, reach in ((1, 0, _SEE_FORWARD), (0, -1, _SEE_SIDE), (0, 1, _SEE_SIDE)):
            for k in range(1, reach + 1):
                if self.at(df * k, dr * k) is not None:
                    break
                yield df * k, dr * k


def parse_observation(text: str) -> BabyAIView:
    """Parse a BabyAI-Text observation (:func:`ricol_trl.envs.babyai.describe`'s format).

    Lines it does not know (the invalid-action notice, anything else) are ignored.
    """
    carrying, walls, objects = None, [], []
    for line in str(text or "").splitlines():
        line = line.strip()
        if m := _WALL_LINE.match(line):
            walls.append((m.group(2), int(m.group(1))))
        elif m := _CARRY_LINE.match(line):
            carrying = (m.group(1), m.group(2))
        elif (m := _OBJECT_LINE.match(line)) and (m.group(4) or m.group(6)):
            state, color, kind, side, side_dir, forward = m.groups()
            if (kind == "door") != (state is not None):
                continue  # doors always say their state, other objects never do
            right = int(side or 0) * (-1 if side_dir == "left" else 1)
            objects.append((int(forward or 0), right, Thing(kind, color, state or "")))
    return BabyAIView(carrying, tuple(walls), tuple(objects))


@dataclass(frozen=True)
class Desc:
    """An object a mission names: its type and colour (``None``: any colour)."""

    kind: str
    color: str | None = None

    def matches(self, thing: Thing | tuple[str, str] | None) -> bool:
        if thing is None:
            return False
        kind, color = (thing.kind, thing.color) if isinstance(thing, Thing) else (thing[1], thing[0])
        return kind == self.kind and (self.color is None or color == self.color)

    def noun(self) -> str:
        return f"the {self.color} {self.kind}" if self.color else f"the {self.kind}"


@dataclass(frozen=True)
class Stage:
    """One subgoal: ``role`` ``goto``, ``pickup``, ``open`` or ``putnext`` (``desc`` next to ``fixed``)."""

    role: str
    desc: Desc
    fixed: Desc | None = None


@dataclass(frozen=True)
class Mission:
    """A mission text read as subgoals, in the order they must be done."""

    text: str
    stages: tuple[Stage, ...]


def _desc(color: str | None, kind: str) -> Desc:
    return Desc(kind, color or None)


def parse_mission(text: str) -> Mission | None:
    """The subgoals of a BabyAI mission text, or ``None`` for a mission it does not read.

    Read: ``go to the X``, ``pick up the X``, ``open the [colour] door``, ``put the X next to the
    Y``, ``pick up the X, then go to the Y`` and ``go to the Y after you pick up the X`` (``a``
    for ``the`` too), with X and Y ``[colour] key|ball|box|door``.
    """
    text = " ".join(str(text or "").strip().lower().split())
    forms = (
        (rf"pick up {_DESC},? then go to {_DESC}", lambda g: (Stage("pickup", _desc(g[0], g[1])), Stage("goto", _desc(g[2], g[3])))),
        (rf"go to {_DESC} after you pick up {_DESC}", lambda g: (Stage("pickup", _desc(g[2], g[3])), Stage("goto", _desc(g[0], g[1])))),
        (rf"put {_DESC} next to {_DESC}", lambda g: (Stage("putnext", _desc(g[0], g[1]), _desc(g[2], g[3])),)),
        (rf"go to {_DESC}", lambda g: (Stage("goto", _desc(g[0], g[1])),)),
        (rf"pick up {_DESC}", lambda g: (Stage("pickup", _desc(g[0], g[1])),)),
        (rf"open {_DESC}", lambda g: (Stage("open", _desc(g[0], g[1])),)),
    )
    for pattern, stages in forms:
        m = re.fullmatch(pattern, text)
        if m:
            found = stages(m.groups())
            if any(s.role == "open" and s.desc.kind != "door" for s in found):
                return None
            return Mission(text, found)
    return None


# ---------------------------------------------------------------------------------------------
# Dead reckoning
# ---------------------------------------------------------------------------------------------

Pose = tuple[int, int, int]   # (x, y, direction index into DIRECTIONS)


def _cell(pose: Pose, forward: int, right: int) -> tuple[int, int]:
    """The frame cell ``forward`` ahead of and ``right`` to the right of ``pose``."""
    x, y, d = pose
    r = (d + 1) % 4
    return x + forward * _DX[d] + right * _DX[r], y + forward * _DY[d] + right * _DY[r]


@dataclass
class _Track:
    """The views, poses and frames of an episode's steps (see :func:`dead_reckon`)."""

    views: list[BabyAIView]    # the view at step i; views[n] is the final observation
    poses: list[Pose]          # the pose at step i, in frame frames[i]
    frames: list[int]          # a new frame starts wherever the pose was lost


def _track(rows: Sequence[dict[str, Any]]) -> _Track:
    n = len(rows)
    views = [parse_observation(row.get("observation", "")) for row in rows]
    views.append(parse_observation(rows[-1].get("next_observation", "")) if rows else BabyAIView())
    pose, frame = (0, 0, _NORTH), 0
    poses, frames = [], []
    for i in range(n):
        poses.append(pose)
        frames.append(frame)
        action, before, after = action_of(rows[i]), views[i], views[i + 1]
        x, y, d = pose
        if action == "turn left":
            pose = (x, y, (d + 3) % 4)
        elif action == "turn right":
            pose = (x, y, (d + 1) % 4)
        elif action == "go forward":
            front = before.front()
            blocked = front is not None and not front.passable
            # a blocked move changes nothing; a real one shifts everything in view
            if blocked != (after.scene() == before.scene()):
                pose, frame = (0, 0, _NORTH), frame + 1   # the text contradicts itself: pose lost
            elif not blocked:
                pose = (*_cell(pose, 1, 0), d)
        elif action not in ("pick up", "drop", "toggle"):
            pose, frame = (0, 0, _NORTH), frame + 1   # not a BabyAI action: where it led is unknown
    poses.append(pose)
    frames.append(frame)
    return _Track(views, poses, frames)


def dead_reckon(rows: Sequence[dict[str, Any]]) -> list[tuple[int, int, str] | None]:
    """The agent's pose ``(x, y, direction)`` at each step of ``rows`` and after the last one, by
    dead reckoning over the observation texts and actions (``n + 1`` entries for ``n`` rows).

    The frame is step 0's: ``(0, 0)`` facing ``"north"``, ``y`` growing southward. ``go forward``
    moves one cell unless the cell ahead held a wall or an object that is not an open door (the
    observation before the move says so); when the observation after the move contradicts that,
    or an action is not a BabyAI action, the pose is lost: that step's successors are ``None``.
    """
    track = _track(rows)
    return [(p[0], p[1], DIRECTIONS[p[2]]) if f == 0 else None for p, f in zip(track.poses, track.frames)]


# ---------------------------------------------------------------------------------------------
# The map of step t, and the search on it
# ---------------------------------------------------------------------------------------------


@dataclass
class _Map:
    """What the steps from ``t`` on say about the cells as they were at step ``t``."""

    known: dict[tuple[int, int], Thing | None] = field(default_factory=dict)   # None: free
    bounds: list[int | None] = field(default_factory=lambda: [None] * 4)       # wall line per direction
    box: tuple[int, int, int, int] = (0, 0, 0, 0)                               # x0, y0, x1, y1 searched

    def cell(self, pos: tuple[int, int], changes: tuple = ()) -> Thing | None:
        for where, thing in changes:
            if where == pos:
                return thing
        if pos in self.known:
            return self.known[pos]
        x, y = pos
        east, south, west, north = self.bounds
        if ((east is not None and x >= east) or (west is not None and x <= west)
                or (south is not None and y >= south) or (north is not None and y <= north)):
            return _WALL   # beyond a wall line: outside the room
        x0, y0, x1, y1 = self.box
        if not (x0 <= x <= x1 and y0 <= y <= y1):
            return _WALL   # the search stays near what was seen
        return None       # never seen: assumed free


def _changes_cell(view: BabyAIView, action: str) -> bool:
    """Whether ``action`` in ``view`` can change the cell ahead (take, put, open or destroy)."""
    front = view.front()
    if action == "pick up":
        return view.carrying is None and front is not None and front.kind in _CARRIABLE
    if action == "drop":
        return view.carrying is not None and front is None
    if action == "toggle":
        return front is not None and front.kind in ("door", "box")
    return False


def _build_map(track: _Track, rows: Sequence[dict[str, Any]], t: int) -> _Map:
    frame = track.frames[t]
    end = t
    while end + 1 < len(track.frames) and track.frames[end + 1] == frame:
        end += 1
    # the step from which later views no longer tell how a cell was at step t
    changed_at: dict[tuple[int, int], int] = {}
    for s in range(t, min(end, len(rows))):
        if _changes_cell(track.views[s], action_of(rows[s])):
            changed_at.setdefault(_cell(track.poses[s], 1, 0), s)
    walls: list[list[int]] = [[], [], [], []]
    known: dict[tuple[int, int], Thing | None] = {}
    seen: list[tuple[int, int]] = []

    def learn(pos: tuple[int, int], thing: Thing | None, when: int) -> None:
        seen.append(pos)
        if thing == _WALL:
            known[pos] = _WALL   # walls never change
        elif pos not in known and when <= changed_at.get(pos, when):
            known[pos] = thing  # the earliest view after t that still shows the cell as at t

    for when in range(t, end + 1):
        pose, view = track.poses[when], track.views[when]
        learn(pose[:2], None, when)   # where the agent stands is free
        for forward, right, thing in view.things():
            learn(_cell(pose, forward, right), thing, when)
        for forward, right in view.free_cells():
            learn(_cell(pose, forward, right), None, when)
        for direction, distance in view.walls:
            d = (pose[2] + {"forward": 0, "right": 1, "left": 3}[direction]) % 4
            wx, wy = _cell(pose, *({"forward": (distance, 0), "left": (0, -distance), "right": (0, distance)}[direction]))
            walls[d].append(wx if d in (0, 2) else wy)
    x, y = track.poses[t][:2]
    # the nearest wall line on each side (east, south, west, north) of where the agent stood
    bounds = [min((w for w in walls[0] if w > x), default=None), min((w for w in walls[1] if w > y), default=None),
              max((w for w in walls[2] if w < x), default=None), max((w for w in walls[3] if w < y), default=None)]
    xs, ys = [p[0] for p in seen], [p[1] for p in seen]
    box = (min(xs) - 1, min(ys) - 1, max(xs) + 1, max(ys) + 1)
    return _Map(known, bounds, box)


_State = tuple   # (x, y, direction, carried (color, type) or None, cell changes, stage index)


class _Search:
    """Minigrid's rules on a :class:`_Map`, and the actions starting every shortest way."""

    def __init__(self, world: _Map, stages: Sequence[Stage]):
        self.world = world
        self.stages = tuple(stages)
        self.key_colors = {
            thing.color
            for thing in world.known.values()
            if thing is not None and thing.kind == "door" and thing.state == "locked"
            and any(s.role == "open" and s.desc.matches(thing) for s in self.stages)
        }

    def useful(self, obj: tuple[str, str], k: int) -> bool:
        """Whether holding ``obj`` ``(color, type)`` can serve a subgoal from ``k`` on."""
        for stage in self.stages[k:]:
            if stage.role in ("pickup", "putnext") and stage.desc.matches(obj):
                return True
            if stage.role == "open" and obj[1] == "key" and obj[0] in self.key_colors:
                return True
        return False

    def _next_to_fixed(self, stage: Stage, pos: tuple[int, int], changes: tuple) -> bool:
        return stage.fixed is not None and any(
            stage.fixed.matches(self.world.cell((pos[0] + dx, pos[1] + dy), changes))
            for dx, dy in ((1, 0), (-1, 0), (0, 1), (0, -1))
        )

    def _completes(self, stage: Stage, prev: _State, action: str, new: _State) -> bool:
        front_pos = _cell(new[:3], 1, 0)
        front = self.world.cell(front_pos, new[4])
        if stage.role == "goto":
            return stage.desc.matches(front)
        if stage.role == "pickup":
            return action == "pick up" and prev[3] is None and new[3] is not None and stage.desc.matches(new[3])
        if stage.role == "open":
            return action == "toggle" and stage.desc.matches(front) and front.state == "open"
        return (action == "drop" and prev[3] is not None and stage.desc.matches(prev[3])
                and self._next_to_fixed(stage, front_pos, new[4]))

    @staticmethod
    def _set(changes: tuple, pos: tuple[int, int], thing: Thing | None) -> tuple:
        return tuple(sorted([c for c in changes if c[0] != pos] + [(pos, thing)], key=lambda c: c[0]))

    def step(self, s: _State, action: str) -> _State | None:
        """The state after ``action``, or ``None`` when it changes nothing or cannot serve."""
        x, y, d, carry, changes, k = s
        front_pos = _cell((x, y, d), 1, 0)
        front = self.world.cell(front_pos, changes)
        if action == "turn left":
            new = (x, y, (d + 3) % 4, carry, changes, k)
        elif action == "turn right":
            new = (x, y, (d + 1) % 4, carry, changes, k)
        elif action == "go forward":
            if front is not None and not front.passable:
                return None
            new = (*front_pos, d, carry, changes, k)
        elif action == "pick up":
            if carry is not None or front is None or front.kind not in _CARRIABLE:
                return None
            if not self.useful((front.color, front.kind), k):
                return None   # objects in the way are walked around, not moved (keeps the search small)
            new = (x, y, d, (front.color, front.kind), self._set(changes, front_pos, None), k)
        elif action == "drop":
            if carry is None or front is not None:
                return None
            stage = self.stages[k] if k < len(self.stages) else None
            if stage is not None and stage.role == "putnext" and stage.desc.matches(carry):
                if not self._next_to_fixed(stage, front_pos, changes):
                    return None   # the object to move goes down only where it finishes the mission
            elif not (stage is not None and stage.role == "goto" and stage.desc.matches(carry)) and self.useful(carry, k):
                return None       # an object still needed stays in hand
            new = (x, y, d, None, self._set(changes, front_pos, Thing(carry[1], carry[0])), k)
        elif action == "toggle":
            if front is None or front.kind != "door" or front.state == "open":
                return None   # opening is all a shortest way does with doors; boxes stay whole
            if front.state == "locked" and carry != (front.color, "key"):
                return None
            new = (x, y, d, carry, self._set(changes, front_pos, Thing("door", front.color, "open")), k)
        else:
            return None
        done = k
        while done < len(self.stages) and self._completes(self.stages[done], s, action, new):
            done += 1
        return new[:5] + (done,)

    def search(self, start: _State, max_states: int) -> tuple[int, list[str]] | None:
        """Layered BFS: ``(distance, optimal first actions)`` or ``None`` when no way is found."""
        goal = len(self.stages)
        layer: dict[_State, frozenset] = {}
        for action in ACTIONS:
            new = self.step(start, action)
            if new is not None and new != start:
                layer[new] = layer.get(new, frozenset()) | {action}
        seen = {start, *layer}
        depth = 1
        while layer:
            best = frozenset().union(*(first for state, first in layer.items() if state[5] >= goal))
            if best:
                return depth, [a for a in ACTIONS if a in best]
            if len(seen) > max_states:
                return None
            following: dict[_State, frozenset] = {}
            for state, first in layer.items():
                for action in ACTIONS:
                    new = self.step(state, action)
                    if new is None or new in seen:
                        continue
                    following[new] = following.get(new, frozenset()) | first
            seen.update(following)
            layer = following
            depth += 1
        return None


# ---------------------------------------------------------------------------------------------
# The reflector
# ---------------------------------------------------------------------------------------------


def _subgoal_in_view(stage: Stage, view: BabyAIView, key_colors: Iterable[str] = ()) -> bool:
    """Whether ``view`` shows the object the stage needs next: for a door to open that the map shows
    locked (``key_colors``: the colours of such doors), its key until that key is carried; the object
    to put something next to once that something is carried; else the stage's own object."""
    keys = set(key_colors)
    if stage.role == "open" and keys and not (view.carrying is not None and view.carrying[1] == "key"
                                               and view.carrying[0] in keys):
        return any(thing.kind == "key" and thing.color in keys for _, _, thing in view.objects)
    wanted = stage.fixed if stage.fixed is not None and stage.desc.matches(view.carrying) else stage.desc
    return any(wanted.matches(thing) for _, _, thing in view.objects)


class BabyAITrajectoryReflector(Reflector):
    """Scripted BabyAI hindsight feedback from the episode's text alone (no ``env_state``).

    **What it reads**, per step ``t`` (:data:`READ_COLUMNS`, and the same for every later step of
    the episode): the mission text, the observation text, the answer the policy gave
    (``action``), the action the environment played (``action_played``) and whether the answer
    was valid, the reward, the next observation, and how the episode ended (``terminated``,
    ``truncated``, ``episode_success``) -- what an LLM reflector's prompt shows.

    **What it does not read**: ``env_state`` (the true grid, pose and targets), the reset ``seed``,
    the policy's prompt and probabilities, the planner of :mod:`ricol_trl.experts.babyai`, the
    steps before ``t`` (a :class:`~ricol_trl.reflectors.HindsightView` holds only ``t`` to the
    end). Rows stripped to :data:`READ_COLUMNS` get the same feedback as full rows.

    **What it does** (module docstring for the details): dead reckoning of the agent's pose over
    the steps from ``t`` (:func:`dead_reckon`), a map of everything those steps saw, the mission's
    target located on it -- also from steps after ``t``, the hindsight -- and a breadth-first
    search from the pose at ``t`` on that map, cells never seen counting as free. The label is the
    action taken when it starts a shortest way, else the first such action in the order pick up,
    toggle, drop, go forward, turn left, turn right (as :class:`BabyAIHindsightReflector` picks).

    The feedback is :class:`~ricol_trl.reflectors.BabyAIHindsightReflector`'s ``style="action"``
    phrasing, ``"'go forward' is the best action here."``, prefixed ``"Your answer 'xyz' was not a
    valid action, so 'go forward' was played. "`` after an invalid answer.
    ``recommended_action`` is the label, ``optimal_actions`` every action the search found
    optimal, ``raw`` a JSON summary (``distance``, ``optimal_actions``, ``subgoal``). Steps it
    cannot judge (the target, or the key of its locked door, is not seen from ``t`` on; the
    mission is not one :func:`parse_mission` reads; no way is found on the map) get
    ``Reflection(feedback=None)`` with the reason in ``raw``: no feedback, never a guess.

    Args:
        max_states: search budget per step (past it the step gets no feedback).
        unseen: what to say at a step whose own observation shows no object of the current
            subgoal (for a door to open that the map shows locked: no key of it, until that key
            is carried -- the object the expert's ``"search"`` rule looks for too).
            ``"hindsight"`` (default): the search's label toward where later steps saw it (what
            the observation of that step alone does not tell). ``"search"``:
            :data:`~ricol_trl.reflectors.babyai.SEARCH_ACTION` (``"turn left"``), the same for
            every such view -- a label the observation determines, as the privileged expert's
            ``unseen="search"`` -- with ``optimal_actions=["turn left"]``; steps whose view shows
            the object are labelled as with ``"hindsight"``. ``"advance"``: as ``"search"``, but
            ``"go forward"`` where the cell ahead is free (empty, or an open door) and ``"turn
            left"`` only where it is blocked -- so a view seen while spinning in place is not
            labelled with another turn. Still trajectory-only.

    Known gaps: the search walks around objects it does not need in hand, where the planner may
    move them (the object to put another next to, toward it; a goto target, toward the object to
    pick up first); a sequence mission whose first part was done before ``t`` and undone (the
    object picked up, then dropped) is planned from its first part again; walls are known only
    where a scan reached them, so a target against an unseen wall may be approached from the
    wall's side.
    """

    name = "babyai-trajectory"
    #: Bumped whenever the analysis or the wording changes (part of the cache key). 2: the
    #: ``"search"`` rule looks for the key of a locked door to open before the door.
    version = 2

    UNSEEN = ("hindsight", "search", "advance")

    def __init__(self, max_states: int = 50_000, unseen: str = "hindsight"):
        if int(max_states) < 1:
            raise ValueError(f"max_states must be >= 1, got {max_states!r}")
        if unseen not in self.UNSEEN:
            raise ValueError(f"unseen must be one of {self.UNSEEN}, got {unseen!r}")
        self.max_states = int(max_states)
        self.unseen = unseen

    def fingerprint(self) -> str:
        """Name, version, search budget and (when not the default) the out-of-view rule."""
        settings = {"name": self.name, "version": self.version, "max_states": self.max_states}
        if self.unseen != "hindsight":   # the default keeps the fingerprint (and cached reflections) of before
            settings["unseen"] = self.unseen
        return stable_json(settings)

    def step_input(self, view: HindsightView) -> str:
        """Exactly what it reads for ``view``: the mission and, from step ``t`` on, each step's
        observation, answer, played action, validity, reward and next observation, and the outcome."""
        return stable_json(
            {
                "mission": view.mission,
                "steps": [
                    [r.get("step"), r.get("observation"), r.get("action"), action_of(r), r.get("valid_action"),
                     r.get("reward"), r.get("next_observation")]
                    for r in view.rows
                ],
                "success": view.success,
                "terminated": view.terminated,
                "truncated": view.truncated,
            }
        )

    # -- analysis -----------------------------------------------------------------------------

    def label_episode(self, mission: str, rows: Sequence[dict[str, Any]]) -> list[Reflection]:
        """One reflection per row of an episode (rows in step order); the reflection of row ``t``
        depends only on ``rows[t:]``, as a :class:`HindsightView` of step ``t`` holds."""
        rows = list(rows)
        if not rows:
            return []
        parsed = parse_mission(mission)
        if parsed is None:
            raw = json.dumps({"reason": f"a mission it does not read: {str(mission)[:80]!r}"})
            return [Reflection(feedback=None, raw=raw) for _ in rows]
        track = _track(rows)
        return [self._label(parsed, track, rows, t) for t in range(len(rows))]

    def _label(self, mission: Mission, track: _Track, rows: list[dict[str, Any]], t: int) -> Reflection:
        view = track.views[t]
        k = 0
        if mission.stages[0].role == "pickup" and len(mission.stages) > 1 and mission.stages[0].desc.matches(view.carrying):
            k = 1   # already carrying the object to pick up first: that part is done
        world = _build_map(track, rows, t)
        search = _Search(world, mission.stages)
        x, y, d = track.poses[t]
        start = (x, y, d, view.carrying, (), k)
        stage = mission.stages[k]
        verb = {"goto": "go to", "pickup": "pick up", "open": "open", "putnext": "put"}[stage.role]
        subgoal = f"{verb} {stage.desc.noun()}" + (f" next to {stage.fixed.noun()}" if stage.fixed else "")
        front = view.front()
        if stage.role == "goto" and stage.desc.matches(front):
            return Reflection(feedback=None, raw=json.dumps({"reason": "the target is already in front", "subgoal": subgoal}))
        if self.unseen != "hindsight" and not _subgoal_in_view(stage, view, search.key_colors):
            raw = json.dumps({"reason": "the subgoal's object is out of this step's view", "subgoal": subgoal})
            action = SEARCH_ACTION
            if self.unseen == "advance" and (front is None or front.passable):
                action = "go forward"
            return Reflection(feedback=self.feedback_for(rows[t], action), raw=raw,
                              recommended_action=action, optimal_actions=[action])
        found = search.search(start, self.max_states)
        if found is None:
            wanted = [s.desc for s in mission.stages[k:]] + [s.fixed for s in mission.stages[k:] if s.fixed]
            missing = [w.noun() for w in wanted if not any(w.matches(v) for v in world.known.values())]
            reason = f"not seen from this step on: {', '.join(missing)}" if missing else "no way found on the map"
            return Reflection(feedback=None, raw=json.dumps({"reason": reason, "subgoal": subgoal}))
        distance, optimal = found
        taken = action_of(rows[t])
        recommended = taken if taken in optimal else next(a for a in PREFERENCE if a in optimal)
        raw = json.dumps({"distance": distance, "optimal_actions": optimal, "subgoal": subgoal})
        return Reflection(feedback=self.feedback_for(rows[t], recommended), raw=raw,
                          recommended_action=recommended, optimal_actions=optimal)

    def feedback_for(self, row: dict[str, Any], recommended_action: str) -> str:
        """The feedback text recommending ``recommended_action`` at ``row``'s step (the ``"action"``
        phrasing of :class:`~ricol_trl.reflectors.BabyAIHindsightReflector`)."""
        text = f"'{recommended_action}' is the best action here."
        if row.get("valid_action") is False:
            text = f"Your answer {str(row.get('action', ''))[:40]!r} was not a valid action, so '{action_of(row)}' was played. " + text
        return text

    def reflect_views(self, views: list[HindsightView], sample: int = 0) -> list[Reflection]:
        """The reflections of ``views``: each episode is analysed once, from its earliest view
        (the later views' rows are the tail of its rows)."""
        out: list[Reflection | None] = [None] * len(views)
        episodes: dict[int, list[int]] = {}
        for i, view in enumerate(views):
            # views of one episode share their last row (hindsight_views slices one list)
            episodes.setdefault(id(view.rows[-1]) if view.rows else -i - 1, []).append(i)
        for members in episodes.values():
            first = min(members, key=lambda i: -len(views[i].rows))
            rows = views[first].rows
            labels = self.label_episode(views[first].mission, rows) if rows else []
            for i in members:
                offset = len(rows) - len(views[i].rows)
                same = views[i].rows and views[i].rows[0] is rows[offset] and views[i].mission == views[first].mission
                if same:
                    out[i] = labels[offset]
                else:   # not a tail of the same rows after all: analysed on its own
                    own = self.label_episode(views[i].mission, views[i].rows)
                    out[i] = own[0] if own else Reflection(feedback=None, raw=json.dumps({"reason": "no rows"}))
        return out  # type: ignore[return-value]

    def __repr__(self) -> str:
        return f"BabyAITrajectoryReflector(max_states={self.max_states}, unseen={self.unseen!r})"
