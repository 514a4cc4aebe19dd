"""BabyAI-Text: minigrid's BabyAI levels as text environments, in BALROG's format.

The tasks are BALROG's ``BabyAI-MixedTrainLocal-v0/<goal>`` goals, built on upstream
``minigrid`` (no ``babyai_text`` package needed):

* ``goto`` -- "go to the red ball": one 8x8 room, success when the target is the cell in front
  of the agent (64 steps);
* ``pickup`` -- "pick up the blue key": one room, success when the agent newly carries the target
  (64 steps);
* ``open`` -- "open the door" / "open the green door": two 8x8 rooms joined by a locked door whose
  key lies in the agent's room; success when the door becomes open (128 steps);
* ``putnext`` -- "put the red ball next to the grey box": one room, success when the named object
  is dropped next to the other (128 steps);
* ``pick_up_seq_go_to`` -- "pick up the red ball, then go to the blue key" or "go to the blue key
  after you pick up the red ball": one room, pick up first, then go to (128 steps).

Success is judged by minigrid's own instruction verifiers (``instrs.verify``); the reward is
``1 - 0.9 * steps / max_steps`` on success and ``0`` otherwise. Observations are produced by
:func:`describe`, which reproduces BALROG's observation text exactly.

``make_env("babyai/goto")`` (see :mod:`ricol_trl.envs`) or
``gymnasium.make("ricol_trl/BabyAI-Text-goto-v0")`` build the environments.
"""

from __future__ import annotations

import contextlib
import io
from typing import Any, Sequence

import numpy as np
from minigrid.core.constants import IDX_TO_COLOR, IDX_TO_OBJECT, STATE_TO_IDX
from minigrid.core.roomgrid import RoomGrid
from minigrid.envs.babyai.core.roomgrid_level import RejectSampling, RoomGridLevel
from minigrid.envs.babyai.core.verifier import (
    ActionInstr,
    AfterInstr,
    BeforeInstr,
    GoToInstr,
    ObjDesc,
    OpenInstr,
    PickupInstr,
    PutNextInstr,
    SeqInstr,
)

from .base import TextEnv, steps_text
from .gym_registration import register_gymnasium

__all__ = [
    "ENV_IDS",
    "ACTIONS",
    "ACTION_DESCRIPTIONS",
    "HELD_OUT_SUBSTRINGS",
    "MAX_STEPS",
    "BabyAITextEnv",
    "BabyAITextLevel",
    "describe",
    "is_held_out",
    "make",
]

#: The task names served by this family (``make_env("babyai/<name>")``).
ENV_IDS = ["goto", "pickup", "open", "pick_up_seq_go_to", "putnext"]

#: BALROG's BabyAI action set, in minigrid's index order (0-5; minigrid's ``done`` is not offered).
ACTIONS = ["turn left", "turn right", "go forward", "pick up", "drop", "toggle"]

#: One-line description per action, in the order of :data:`ACTIONS`.
ACTION_DESCRIPTIONS = [
    "rotate a quarter turn to your left, staying on the same cell",
    "rotate a quarter turn to your right, staying on the same cell",
    "move one cell ahead, unless a wall, an object or a closed door is in the way",
    "take the object on the cell directly ahead of you (your hands must be empty)",
    "put the object you hold on the cell directly ahead of you (it must be free)",
    "use the door directly ahead of you: open or close it, or unlock it while holding its key",
]

#: Step limit per task (BALROG's episode lengths).
MAX_STEPS = {"goto": 64, "pickup": 64, "open": 128, "putnext": 128, "pick_up_seq_go_to": 128}

#: Missions containing one of these are held out of training (BALROG / BabyAI-Text test split).
HELD_OUT_SUBSTRINGS = ("yellow box", "red key", "red door", "green ball", "grey door")

_HELD_OUT_MODES = ("exclude", "only", "allow")

# Door colours offered per held-out mode for the ``open`` task: red and grey doors are held out.
_OPEN_DOOR_COLORS = {
    "exclude": ("yellow", "green", "blue", "purple"),
    "only": ("red", "grey"),
    "allow": ("red", "green", "blue", "purple", "yellow", "grey"),
}

_IDX_TO_STATE = {index: name for name, index in STATE_TO_IDX.items()}
_UNSEEN, _EMPTY, _WALL, _DOOR = 0, 1, 2, 4
_CARRIABLE = ("key", "ball", "box")

_SILENT = io.StringIO  # a sink for minigrid's print() calls during level sampling


# ---------------------------------------------------------------------------------------------
# Observation text
# ---------------------------------------------------------------------------------------------



def _carried_name(carrying: Any) -> tuple[str, str] | None:
    if carrying is None:
        return None
    if hasattr(carrying, "type") and hasattr(carrying, "color"):  # a minigrid WorldObj
        return str(carrying.type), str(carrying.color)
    kind, color = carrying
    return str(kind), str(color)


def describe(image: Any, carrying: Sequence[str] | Any | None = None) -> str:
    """Turn minigrid's egocentric view into BALROG's BabyAI observation text.

    Args:
        image: ``obs["image"]``, shape ``(n, n, 3)`` (``n = 7`` in BabyAI), indexed
            ``image[x][y] = (object, color, state)`` with ``x`` the column from left to right,
            ``y`` the row with ``0`` the farthest; the agent sits at ``(n // 2, n - 1)`` facing
            toward ``y = 0``. Index tables are minigrid's.
        carrying: the carried object as ``(type_name, color_name)`` (or a minigrid object). When
            ``None``, it is read from the agent's own cell, where minigrid draws the carried
            object (a key, ball or box), exactly as BALROG does.

    Returns:
        The lines, joined with ``"\\n"`` (no trailing newline): ``You carry a {color} {type}``
        when carrying; then a wall line for each of the forward, left and right scans that ends
        at a wall (``a wall 2 steps forward``); then every other visible object, by column then
        row (far to near), e.g. ``a red ball 1 step left and 3 steps forward`` or
        ``a locked yellow door 2 steps right``. The agent's cell is never described.
    """
    view = np.asarray(image)
    if view.ndim != 3 or view.shape[0] != view.shape[1] or view.shape[2] != 3:
        raise ValueError(f"expected an (n, n, 3) egocentric image, got shape {view.shape}")
    size = view.shape[0]
    ax, ay = size // 2, size - 1
    objects = view[:, :, 0].astype(int)

    lines: list[str] = []

    carried = _carried_name(carrying)
    if carried is None and IDX_TO_OBJECT.get(int(objects[ax, ay])) in _CARRIABLE:
        carried = IDX_TO_OBJECT[int(objects[ax, ay])], IDX_TO_COLOR[int(view[ax, ay, 1])]
    if carried is not None:
        lines.append(f"You carry a {carried[1]} {carried[0]}")

    # Wall scans: skip unseen and empty cells, stop at the first other cell, report it if a wall.
    scans = (
        ("forward", [(ax, y) for y in range(ay - 1, -1, -1)]),
        ("left", [(x, ay) for x in range(ax - 1, -1, -1)]),
        ("right", [(x, ay) for x in range(ax + 1, size)]),
    )
    for direction, cells in scans:
        for x, y in cells:
            kind = objects[x, y]
            if kind in (_UNSEEN, _EMPTY):
                continue
            if kind == _WALL:
                lines.append(f"a wall {steps_text(abs(x - ax) + (ay - y))} {direction}")
            break

    # Every other visible object, x ascending then y ascending.
    for x in range(size):
        for y in range(size):
            kind = int(objects[x, y])
            if kind in (_UNSEEN, _EMPTY, _WALL) or (x, y) == (ax, ay):
                continue
            color = IDX_TO_COLOR[int(view[x, y, 1])]
            if kind == _DOOR:
                name = f"{_IDX_TO_STATE[int(view[x, y, 2])]} {color} door"
            else:
                name = f"{color} {IDX_TO_OBJECT[kind]}"
            dx, dy = x - ax, ay - y
            side = "left" if dx < 0 else "right"
            if dx == 0:
                where = f"{steps_text(dy)} forward"
            elif dy == 0:
                where = f"{steps_text(abs(dx))} {side}"
            else:
                where = f"{steps_text(abs(dx))} {side} and {steps_text(dy)} forward"
            lines.append(f"a {name} {where}")

    return "\n".join(lines)


# ---------------------------------------------------------------------------------------------
# Levels
# ---------------------------------------------------------------------------------------------


def is_held_out(mission: str) -> bool:
    """Whether ``mission`` names a held-out object (see :data:`HELD_OUT_SUBSTRINGS`)."""
    return any(sub in mission for sub in HELD_OUT_SUBSTRINGS)


class BabyAITextLevel(RoomGridLevel):
    """A minigrid BabyAI level generating one of BALROG's MixedTrainLocal goals.

    It follows BabyAI-Text's ``MixedTrainLocal`` recipe for a single goal: one ``room_size`` room
    (two side by side for ``open``, the second one behind a locked door whose key is in the
    agent's room), ``num_dists`` extra objects (keys, balls, boxes of random colours, duplicates
    allowed) and a mission drawn among the placed objects. Levels whose objects are not all
    reachable, or whose mission breaks the ``held_out`` policy, are resampled.

    Args:
        task: one of :data:`ENV_IDS`.
        num_dists: number of distractor objects besides the mission's own.
        held_out: ``"exclude"`` (default) resamples missions naming a held-out object,
            ``"only"`` keeps only those, ``"allow"`` keeps everything.
        room_size: side of each room, walls included.
        max_steps: step limit (default: :data:`MAX_STEPS` for the task).
    """

    def __init__(
        self,
        task: str = "goto",
        num_dists: int = 0,
        held_out: str = "exclude",
        room_size: int = 8,
        max_steps: int | None = None,
        **kwargs: Any,
    ):
        if task not in ENV_IDS:
            raise ValueError(f"unknown BabyAI task {task!r}; expected one of {ENV_IDS}")
        if held_out not in _HELD_OUT_MODES:
            raise ValueError(f"held_out must be one of {_HELD_OUT_MODES}, got {held_out!r}")
        if num_dists < 0:
            raise ValueError("num_dists must be >= 0")
        self.task = task
        self.num_dists = int(num_dists)
        self.held_out = held_out
        self.locked_room = None
        super().__init__(
            room_size=room_size,
            num_rows=1,
            num_cols=2 if task == "open" else 1,
            max_steps=MAX_STEPS[task] if max_steps is None else int(max_steps),
            **kwargs,
        )

    # -- sampling -------------------------------------------------------------------------

    #: Give up after this many rejected samples in one reset (a sign of an impossible setting).
    max_sampling_tries = 10_000

    def _gen_grid(self, width: int, height: int) -> None:
        # RoomGridLevel._gen_grid with the same rejection loop, minus its print() calls.
        for _ in range(self.max_sampling_tries):
            try:
                RoomGrid._gen_grid(self, width, height)
                self.gen_mission()
                self.validate_instrs(self.instrs)
            except (RecursionError, RejectSampling):
                continue
            break
        else:
            raise RuntimeError(f"no valid {self.task!r} level after {self.max_sampling_tries} tries")
        self.surface = self.instrs.surface(self)
        self.mission = self.surface

    def gen_mission(self) -> None:
        """Build the room(s) and objects and set ``self.instrs`` (raise to resample)."""
        self.locked_room = None
        if self.task == "open":
            self._gen_open()
        else:
            self.place_agent(0, 0)
            extra = {"goto": 1, "pickup": 1}.get(self.task, 2)
            objs = self.add_distractors(num_distractors=self.num_dists + extra, all_unique=False)
            self.check_objs_reachable()  # raises RejectSampling
            if self.task == "goto":
                self.instrs = GoToInstr(self._desc(self._rand_elem(objs)))
            elif self.task == "pickup":
                self.instrs = PickupInstr(self._desc(self._rand_elem(objs)))
            else:
                first = self._rand_elem(objs)
                second = self._other_obj(first, objs)
                if self.task == "putnext":
                    self.instrs = PutNextInstr(self._desc(first), self._desc(second))
                else:  # pick_up_seq_go_to
                    pickup = PickupInstr(self._desc(first))
                    goto = GoToInstr(self._desc(second))
                    if self._rand_elem(["before", "after"]) == "before":
                        self.instrs = BeforeInstr(pickup, goto)
                    else:
                        self.instrs = AfterInstr(goto, pickup)
        self._check_held_out()

    def _gen_open(self) -> None:
        locked = self._rand_int(0, 2)  # which of the two rooms is behind the locked door
        free = 1 - locked
        color = self._rand_elem(list(_OPEN_DOOR_COLORS[self.held_out]))
        self.add_door(locked, 0, 0 if locked == 0 else 2, color=color, locked=True)
        self.locked_room = self.get_room(locked, 0)
        self.add_object(free, 0, "key", color)
        self.connect_all()
        self.add_distractors(free, 0, num_distractors=self.num_dists, all_unique=False)
        self.place_agent(free, 0)
        self.check_objs_reachable()
        named = color if self.held_out == "only" else self._rand_elem([None, color])
        self.instrs = OpenInstr(ObjDesc("door", named))

    @staticmethod
    def _desc(obj) -> ObjDesc:
        return ObjDesc(obj.type, obj.color)

    def _other_obj(self, first, objs):
        """The second object of a two-object mission (a different one when ``first`` is unique)."""
        second = self._rand_elem(objs)
        same = lambda o: (o.type, o.color) == (first.type, first.color)  # noqa: E731
        if same(second):
            if sum(same(o) for o in objs) < 2:
                while same(second):
                    second = self._rand_elem(objs)
            elif self.task == "putnext":
                # two objects share the description: "put a red ball next to a red ball" is
                # rejected by minigrid's validation anyway; resample the level now.
                raise RejectSampling("both putnext objects share a description")
        return second

    def _check_held_out(self) -> None:
        mission = self.instrs.surface(self)
        held = is_held_out(mission)
        if self.held_out == "exclude" and held:
            raise RejectSampling(f"held-out mission {mission!r}")
        if self.held_out == "only" and not held:
            raise RejectSampling(f"mission {mission!r} is not held out")

    # -- state ----------------------------------------------------------------------------

    def state_dict(self, success: bool = False) -> dict[str, Any]:
        """A JSON-serialisable snapshot of the level (see :meth:`BabyAITextEnv.state`).

        ``success`` marks every target completed (the episode has been won).
        """
        carrying = self.carrying
        objects = []
        for x in range(self.grid.width):
            for y in range(self.grid.height):
                cell = self.grid.get(x, y)
                if cell is None or cell.type == "wall":
                    continue
                entry = {"type": cell.type, "color": cell.color, "pos": [x, y]}
                if cell.type == "door":
                    entry["state"] = "open" if cell.is_open else ("locked" if cell.is_locked else "closed")
                objects.append(entry)
        return {
            "task": self.task,
            "mission": self.mission,
            "width": int(self.grid.width),
            "height": int(self.grid.height),
            "agent_pos": [int(v) for v in self.agent_pos],
            "agent_dir": int(self.agent_dir),
            "front_pos": [int(v) for v in self.front_pos],
            "carrying": None if carrying is None else [carrying.type, carrying.color],
            "grid": self.grid.encode().tolist(),
            "objects": objects,
            "targets": self._targets(success),
            "step": int(self.step_count),
            "max_steps": int(self.max_steps),
        }

    def _matching(self, desc: ObjDesc) -> tuple[list[list[int]], bool]:
        positions = []
        for x in range(self.grid.width):
            for y in range(self.grid.height):
                cell = self.grid.get(x, y)
                if cell is None or cell.type != desc.type:
                    continue
                if desc.color is not None and cell.color != desc.color:
                    continue
                positions.append([x, y])
        carried = self.carrying is not None and self.carrying.type == desc.type and (
            desc.color is None or self.carrying.color == desc.color
        )
        return positions, carried

    def _targets(self, done: bool) -> list[dict[str, Any]]:
        """The mission's objects in the order they must be dealt with."""
        instrs = getattr(self, "instrs", None)
        if instrs is None:
            return []

        def entries(instr: ActionInstr, completed: bool) -> list[dict[str, Any]]:
            if isinstance(instr, PutNextInstr):
                pairs = [("move", instr.desc_move), ("next_to", instr.desc_fixed)]
            else:
                role = {GoToInstr: "goto", PickupInstr: "pickup", OpenInstr: "open"}[type(instr)]
                pairs = [(role, instr.desc)]
            out = []
            for role, desc in pairs:
                positions, carried = self._matching(desc)
                out.append(
                    {
                        "role": role,
                        "type": desc.type,
                        "color": desc.color,
                        "positions": positions,
                        "carried": carried,
                        "completed": completed,
                    }
                )
            return out

        if isinstance(instrs, SeqInstr):
            if isinstance(instrs, BeforeInstr):  # a, then b
                first, second, first_done = instrs.instr_a, instrs.instr_b, instrs.a_done
            else:  # AfterInstr: "a after you b" -> b first
                first, second, first_done = instrs.instr_b, instrs.instr_a, instrs.b_done
            return entries(first, done or first_done == "success") + entries(second, done)
        return entries(instrs, done)


# ---------------------------------------------------------------------------------------------
# Text environment
# ---------------------------------------------------------------------------------------------

_GAME_TEXT = """\
You are playing BabyAI, a grid world seen from above. You stand on one cell of a room closed by \
walls and face one of four directions. You only see the cells ahead of you: 3 to each side and \
6 forward; walls and closed doors hide what lies behind them. Each turn you are told what you \
see, with positions relative to you (for example "a red ball 2 steps left and 1 step forward", \
"a wall 3 steps forward"), and you answer with one action."""

_TIPS = """\
- Objects, walls and closed doors block your way; walk around objects.
- Picking up, dropping and using doors act on the cell directly ahead of you ("1 step forward").
- Going to an object means standing next to it and facing it.
- You can hold a single object; drop it on a free cell before taking another.
- A locked door opens only while you hold the key of the same colour.
- Using a box opens it and destroys it; do not do that to an object you need.
- When your target is out of sight, turn or walk to look around the room.
- Fewer steps give a higher score."""


class BabyAITextEnv(TextEnv):
    """A BabyAI task as a text environment with BALROG's observations, actions and rewards.

    Args:
        task: one of :data:`ENV_IDS` (``"goto"``, ``"pickup"``, ``"open"``,
            ``"pick_up_seq_go_to"``, ``"putnext"``).
        num_dists: distractor objects added to the room (BALROG: 0).
        held_out: ``"exclude"`` (default), ``"only"`` or ``"allow"`` missions naming a yellow box,
            red key, red door, green ball or grey door.
        max_steps: step limit (default :data:`MAX_STEPS`: 64 for goto and pickup, 128 otherwise).
        room_size: side of each room, walls included (BALROG: 8).

    ``reset(seed)`` is reproducible: the same seed gives the same level and mission. Text that
    names no action plays ``go forward`` and the next observation starts with a notice.
    ``info`` holds ``"state"`` (see :meth:`state`), ``"action_played"``, ``"valid_action"``,
    ``"success"`` and ``"step"``. The minigrid level is :attr:`minigrid_env`.
    """

    actions = list(ACTIONS)
    action_descriptions = list(ACTION_DESCRIPTIONS)
    fallback_action = "go forward"

    def __init__(
        self,
        task: str = "goto",
        num_dists: int = 0,
        held_out: str = "exclude",
        max_steps: int | None = None,
        room_size: int = 8,
    ):
        self.task = task
        self._level = BabyAITextLevel(
            task=task, num_dists=num_dists, held_out=held_out, room_size=room_size, max_steps=max_steps
        )
        self.env_id = f"babyai/{task}"
        self.actions = list(ACTIONS)
        self.action_descriptions = list(ACTION_DESCRIPTIONS)
        self.max_steps = int(self._level.max_steps)
        self.mission = ""
        self._success = False

    @property
    def minigrid_env(self) -> BabyAITextLevel:
        """The underlying (unwrapped) minigrid environment, for planners and bots."""
        return self._level

    @property
    def instruction(self) -> str:
        """The system prompt: the game, the actions, tips, and the mission last.

        Everything before the final ``Your goal: ...`` line is identical for every episode of a
        task, so it is a shared token prefix (KV caching).
        """
        lines = [_GAME_TEXT, "", "Actions:"]
        lines += [f"- {a}: {d}" for a, d in zip(self.actions, self.action_descriptions)]
        lines += ["", "Tips:", _TIPS, f"- You have at most {self.max_steps} steps.", ""]
        lines.append("Answer with exactly one action from the list.")
        lines.append(f"Your goal: {self.mission}")
        return "\n".join(lines)

    def state(self) -> dict[str, Any]:
        """A JSON-serialisable snapshot of the true state.

        Keys: ``task``, ``mission``, ``width``, ``height``, ``agent_pos`` ``[x, y]``,
        ``agent_dir`` (0 east, 1 south, 2 west, 3 north), ``front_pos``, ``carrying``
        (``None`` or ``[type, color]``), ``grid`` (``grid.encode()`` as nested lists indexed
        ``[x][y] = [object, color, state]``, minigrid's tables; the agent is not drawn),
        ``objects`` (every non-wall object: type, color, pos, and for doors
        ``state`` open/closed/locked), ``targets`` (the mission's objects in the order they must
        be handled: ``role`` goto/pickup/open/move/next_to, ``type``, ``color`` (``None`` when the
        mission names none), ``positions`` of matching objects on the grid, ``carried``,
        ``completed``), ``step`` and ``max_steps``.
        """
        return self._level.state_dict(success=self._success)

    def _info(self, played: str | None, valid: bool) -> dict[str, Any]:
        return {
            "state": self.state(),
            "action_played": played,
            "valid_action": valid,
            "success": self._success,
            "step": int(self._level.step_count),
        }

    def _text(self, obs: dict[str, Any]) -> str:
        carrying = self._level.carrying
        return describe(obs["image"], None if carrying is None else (carrying.type, carrying.color))

    def reset(self, seed: int | None = None) -> tuple[str, dict[str, Any]]:
        """Sample a level (reproducibly for a given ``seed``); return the first view and info."""
        with contextlib.redirect_stdout(_SILENT()):  # minigrid prints rejected samples
            obs, _ = self._level.reset(seed=seed)
        self.mission = self._level.mission
        self._success = False
        return self._text(obs), self._info(None, True)

    def play(self, index: int) -> tuple[str, float, bool, bool, dict[str, Any]]:
        """Play ``actions[index]`` (text naming no action plays ``go forward``, see :meth:`TextEnv.step`)."""
        with contextlib.redirect_stdout(_SILENT()):
            obs, reward, terminated, truncated, _ = self._level.step(index)
        self._success = bool(terminated and reward > 0)
        reward = float(reward) if self._success else 0.0
        return self._text(obs), reward, bool(terminated), bool(truncated), self._info(self.actions[index], True)

    def close(self) -> None:
        """Close the minigrid environment."""
        self._level.close()


def make(name: str, **kwargs: Any) -> BabyAITextEnv:
    """Build the BabyAI text environment ``name`` (one of :data:`ENV_IDS`)."""
    if name not in ENV_IDS:
        raise ValueError(f"unknown BabyAI task {name!r}; expected one of {ENV_IDS}")
    return BabyAITextEnv(task=name, **kwargs)


for _task in ENV_IDS:
    register_gymnasium(f"ricol_trl/BabyAI-Text-{_task}-v0", f"babyai/{_task}")
