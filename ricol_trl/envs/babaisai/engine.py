"""The BabaIsAI game engine: stacked cells, rules read from word blocks, pushing, YOU / WIN / STOP.

This is an independent implementation of the behaviour of the original ``baba-is-ai`` package as
BALROG runs it, as measured by running it (documented in docs/envs_babaisai.md). Coordinates are
``(x, y)``, x to the right, y down.

Representation. The grid is a row-major list of ``width * height`` cells; each cell is a *stack*
of objects, bottom first, and only the top object acts, blocks, wins or is described. Internally
a stack is a short string of one-character codes (fast to copy and hash, which the planner needs);
the public API and the JSON snapshot (:meth:`BabaIsAIGame.to_state`) use readable names:

* objects: ``"baba"``, ``"ball"``, ``"key"``, ``"door"``, ``"wall"`` (the dividing wall, which
  rules apply to) and ``"border"`` (the solid frame: never entered, never pushed, untouched by
  rules, never described);
* rule blocks: ``"rule:<noun>"`` for the nouns baba / ball / key / door / wall, ``"rule:is"``, and
  ``"rule:you"``, ``"rule:win"``, ``"rule:stop"`` for the properties.

Mechanics (one non-idle step, all YOU objects move the same way):

1. the rules in force are those read at the end of the previous non-idle step (or at reset);
2. every cell is visited in row-major order; if its top (at that moment) is a YOU object that has
   not moved yet this step, it moves: it first pushes a pushable top (a rule block) ahead of it,
   recursively, then enters when the target's top is now empty or enterable (an object that is not
   STOP), else it stays; its win flag is whether the top of the cell it ends on -- the target if it
   enters, its own cell if blocked -- is WIN *before* it enters; only the last mover's flag counts;
3. the rules are read again, then each NOUN IS NOUN rule ``A is B`` stacks a new ``B`` on every
   cell whose top is an ``A``.

``idle`` only advances the step counter (nothing moves, rules are not re-read, nothing transforms).
"""

from __future__ import annotations

import heapq
import json
from dataclasses import dataclass
from typing import Any, Iterable, NamedTuple

__all__ = [
    "ACTIONS",
    "NOUNS",
    "PROPERTIES",
    "OBJECT_NAMES",
    "RULE_NAMES",
    "MAX_STEPS",
    "Rule",
    "RuleSet",
    "BabaIsAIGame",
    "parse_rules",
    "advance",
    "win_reward",
    "SOLID",
]

#: The five actions, in BALROG's index order (idle = 0, up = 1, right = 2, down = 3, left = 4).
ACTIONS: list[str] = ["idle", "up", "right", "down", "left"]
#: Steps per episode.
MAX_STEPS = 100

#: Nouns that rule blocks can name (the objects rules apply to).
NOUNS: tuple[str, ...] = ("baba", "ball", "key", "door", "wall")
#: Properties that occur in BALROG's levels.
PROPERTIES: tuple[str, ...] = ("you", "win", "stop")
#: Every object name a cell may hold (rule blocks excluded).
OBJECT_NAMES: tuple[str, ...] = NOUNS + ("border",)
#: Every rule-block name.
RULE_NAMES: tuple[str, ...] = tuple(f"rule:{n}" for n in NOUNS) + ("rule:is",) + tuple(
    f"rule:{p}" for p in PROPERTIES
)

# -- one-character codes used internally ------------------------------------------------------
_OBJ_CODE = {"baba": "b", "ball": "l", "key": "k", "door": "d", "wall": "w", "border": "#"}
_NOUN_CODE = {"baba": "B", "ball": "L", "key": "K", "door": "D", "wall": "W"}
_PROP_CODE = {"you": "Y", "win": "V", "stop": "S"}
IS_CODE = "I"
BORDER_CODE = "#"

NAME_TO_CODE: dict[str, str] = dict(_OBJ_CODE)
NAME_TO_CODE.update({f"rule:{n}": c for n, c in _NOUN_CODE.items()})
NAME_TO_CODE.update({f"rule:{p}": c for p, c in _PROP_CODE.items()})
NAME_TO_CODE["rule:is"] = IS_CODE
CODE_TO_NAME: dict[str, str] = {c: n for n, c in NAME_TO_CODE.items()}

NOUN_BLOCKS = frozenset(_NOUN_CODE.values())
PROPERTY_BLOCKS = frozenset(_PROP_CODE.values())
#: Rule blocks: always pushable, never entered.
RULE_BLOCKS = frozenset(NOUN_BLOCKS | PROPERTY_BLOCKS | {IS_CODE})
#: The object code each noun block names.
NOUN_TO_OBJ = {_NOUN_CODE[n]: _OBJ_CODE[n] for n in NOUNS}
PROP_CODE_TO_NAME = {c: p for p, c in _PROP_CODE.items()}
OBJ_CODE_TO_NAME = {c: n for n, c in _OBJ_CODE.items()}
#: Codes that are never entered whatever the rules say.
#: Cell codes nothing can be pushed into: rule blocks and the border.
SOLID = frozenset(RULE_BLOCKS | {BORDER_CODE})


def win_reward(step: int, max_steps: int = MAX_STEPS) -> float:
    """Reward of a win on step ``step`` (counting the winning step): ``1 - 0.9 * step / max_steps``."""
    return 1.0 - 0.9 * (step / max_steps)


@dataclass(frozen=True)
class Rule:
    """One active rule: ``subject is target``.

    ``kind`` is ``"property"`` (target is you / win / stop) or ``"noun"`` (NOUN IS NOUN: every
    ``subject`` object gets a ``target`` object stacked on it after each non-idle step).
    """

    subject: str
    kind: str
    target: str

    def __str__(self) -> str:
        return f"{self.subject} is {self.target}"


class RuleSet(NamedTuple):
    """The rules in force, in reading order, with the derived property sets (object codes)."""

    #: (subject object code, "p" | "n", property code | object code), in reading order.
    rules: tuple
    you: frozenset
    win: frozenset
    stop: frozenset
    #: (A, B) object codes of the NOUN IS NOUN rules, in reading order.
    transforms: tuple
    #: Object code named by the *last* "X is you" rule (BALROG's reference object), or None.
    last_you: str | None
    #: Row-major indices of the cells whose top is an ``is`` block (where rules are read).
    is_cells: tuple

    def as_rules(self) -> list[Rule]:
        """The rules as :class:`Rule` objects with readable names, in reading order."""
        out = []
        for subject, kind, target in self.rules:
            if kind == "p":
                out.append(Rule(OBJ_CODE_TO_NAME[subject], "property", PROP_CODE_TO_NAME[target]))
            else:
                out.append(Rule(OBJ_CODE_TO_NAME[subject], "noun", OBJ_CODE_TO_NAME[target]))
        return out

    def property_rules(self) -> list[tuple[str, str]]:
        """``(noun, property)`` pairs of the NOUN IS PROPERTY rules, in reading order."""
        return [(OBJ_CODE_TO_NAME[s], PROP_CODE_TO_NAME[t]) for s, k, t in self.rules if k == "p"]


_DERIVED: dict[tuple, tuple] = {}  # rules -> (you, win, stop, transforms, last_you), memoised


def _derive(rules: tuple) -> tuple:
    derived = _DERIVED.get(rules)
    if derived is None:
        you, win, stop, transforms = set(), set(), set(), []
        last_you = None
        for subject, kind, target in rules:
            if kind == "p":
                if target == "Y":
                    you.add(subject)
                    last_you = subject
                elif target == "V":
                    win.add(subject)
                elif target == "S":
                    stop.add(subject)
            else:
                transforms.append((subject, target))
        derived = (frozenset(you), frozenset(win), frozenset(stop), tuple(transforms), last_you)
        if len(_DERIVED) < 100_000:
            _DERIVED[rules] = derived
    return derived


def parse_rules(cells: list[str], width: int, is_cells: Iterable[int] | None = None) -> RuleSet:
    """Read the rules from the tops of ``cells`` (row-major stacks of codes).

    Every cell whose top is an ``is`` block is visited row by row (top to bottom, left to right);
    for each, the horizontal reading (left, is, right) comes first, then the vertical one (above,
    is, below). Valid readings are NOUN IS PROPERTY and NOUN IS NOUN. ``is_cells`` optionally
    gives the cells whose top is ``is`` (ascending), sparing the scan.
    """
    height = len(cells) // width
    if is_cells is None:
        is_cells = [k for k, stack in enumerate(cells) if stack and stack[-1] == IS_CODE]
    rules = []
    for k in is_cells:
        x = k % width
        for a, b in (
            (cells[k - 1], cells[k + 1]) if 0 < x < width - 1 else ("", ""),
            (cells[k - width], cells[k + width]) if 0 < k // width < height - 1 else ("", ""),
        ):
            if a and b:
                ta, tb = a[-1], b[-1]
                if ta in NOUN_BLOCKS:
                    if tb in PROPERTY_BLOCKS:
                        rules.append((NOUN_TO_OBJ[ta], "p", tb))
                    elif tb in NOUN_BLOCKS:
                        rules.append((NOUN_TO_OBJ[ta], "n", NOUN_TO_OBJ[tb]))
    rules = tuple(rules)
    return RuleSet(rules, *_derive(rules), tuple(is_cells))


def _move(cells: list[str], pos: int, delta: int, stop: frozenset, win: frozenset, touched: list) -> tuple[int, bool]:
    """Move the top object of ``pos`` by ``delta`` (pushing ahead of it); return (new pos, win flag).

    Every cell whose stack changes is appended to ``touched``.
    """
    fwd = pos + delta
    stack = cells[fwd]
    if stack and stack[-1] in RULE_BLOCKS:
        _move(cells, fwd, delta, stop, win, touched)
        stack = cells[fwd]
    if not stack or (stack[-1] not in SOLID and stack[-1] not in stop):
        new = fwd
    else:
        new = pos
    target = cells[new]
    won = bool(target) and target[-1] in win
    if new != pos:
        source = cells[pos]
        cells[pos] = source[:-1]
        cells[new] = target + source[-1]
        touched.append(pos)
        touched.append(new)
    return new, won


def _deltas(width: int) -> tuple[int, int, int, int, int]:
    return (0, -width, 1, width, -1)


def advance(
    cells: list[str], width: int, action: int, ruleset: RuleSet, you_cells: list[int] | None = None
) -> tuple[bool, RuleSet]:
    """Play one action on ``cells`` in place with ``ruleset`` in force; return (won, rules after).

    This is the single implementation of a step's mechanics, shared by :class:`BabaIsAIGame` and
    the planner. ``idle`` (0) changes nothing. ``you_cells`` optionally gives the indices of the
    cells whose top is YOU, ascending (the planner computes them once for the four moves).
    """
    if action == 0:
        return False, ruleset
    delta = _deltas(width)[action]
    you = ruleset.you
    won = False
    touched: list[int] = []
    if you:
        stop, win = ruleset.stop, ruleset.win
        # Visit cells in row-major order, reading each top when its index is reached (as the
        # original's lazy scan does): the YOU tops now, plus cells ahead whose top a move changes.
        if you_cells is None:
            pending = [k for k, stack in enumerate(cells) if stack and stack[-1] in you]
        else:
            pending = list(you_cells)
        queued = set(pending)
        moved: set[tuple[int, int]] = set()  # (cell, depth) of objects that already moved
        while pending:
            k = heapq.heappop(pending)
            stack = cells[k]
            if not stack or stack[-1] not in you or (k, len(stack) - 1) in moved:
                continue
            start = len(touched)
            new, won = _move(cells, k, delta, stop, win, touched)
            moved.add((new, len(cells[new]) - 1))
            if delta > 0:
                for j in touched[start:]:
                    if j > k and j not in queued:
                        top = cells[j]
                        if top and top[-1] in you:
                            queued.add(j)
                            heapq.heappush(pending, j)
    changed = False
    for j in touched:
        stack = cells[j]
        # rules are read from tops, and a top changes to or from a rule block only where a rule
        # block now lies on a touched cell (it moved there, or an object left it uncovered)
        if stack and stack[-1] in RULE_BLOCKS:
            changed = True
            break
    if changed:
        is_cells = set(ruleset.is_cells)
        for j in touched:
            stack = cells[j]
            if stack and stack[-1] == IS_CODE:
                is_cells.add(j)
            else:
                is_cells.discard(j)
        after = parse_rules(cells, width, sorted(is_cells))
    else:
        after = ruleset
    for source, target in after.transforms:
        for k, stack in enumerate(cells):
            if stack and stack[-1] == source:
                cells[k] = stack + target
    return won, after


def _to_codes(stack: Iterable[str] | str) -> str:
    if isinstance(stack, str):
        stack = [stack]
    try:
        return "".join(NAME_TO_CODE[name] for name in stack)
    except KeyError as error:
        raise ValueError(f"unknown object name {error.args[0]!r}; known: {sorted(NAME_TO_CODE)}") from None


class BabaIsAIGame:
    """A BabaIsAI game state with the step mechanics (see the module docstring).

    Args:
        width: grid width, border included.
        height: grid height, border included.
        cells: ``width * height`` stacks in row-major order, each a list of object names (bottom
            first) -- or the internal code strings when ``encoded=True``.
        step_count: steps played so far.
        max_steps: the episode's step limit (100 in BALROG).
        colors: optional colour per object name (``{"door": "red"}``), for rendering only.
        level: optional level id, carried in the snapshot.
    """

    def __init__(
        self,
        width: int,
        height: int,
        cells: list,
        step_count: int = 0,
        max_steps: int = MAX_STEPS,
        colors: dict[str, str] | None = None,
        level: str | None = None,
        encoded: bool = False,
    ):
        if len(cells) != width * height:
            raise ValueError(f"{len(cells)} cells for a {width} x {height} grid")
        self.width = int(width)
        self.height = int(height)
        self.cells: list[str] = list(cells) if encoded else [_to_codes(stack) for stack in cells]
        self.step_count = int(step_count)
        self.max_steps = int(max_steps)
        self.colors = dict(colors or {})
        self.level = level
        self._ruleset: RuleSet | None = None

    # -- construction ----------------------------------------------------------------------
    @classmethod
    def empty(cls, width: int, height: int, border: bool = True, **kwargs: Any) -> "BabaIsAIGame":
        """An empty grid, framed by a border unless ``border=False``."""
        cells = []
        for y in range(height):
            for x in range(width):
                on_edge = x in (0, width - 1) or y in (0, height - 1)
                cells.append(BORDER_CODE if border and on_edge else "")
        return cls(width, height, cells, encoded=True, **kwargs)

    @classmethod
    def from_objects(
        cls, width: int, height: int, objects: dict[tuple[int, int], Any], border: bool = True, **kwargs: Any
    ) -> "BabaIsAIGame":
        """A grid framed by a border holding ``objects``: ``{(x, y): name or [names bottom first]}``."""
        game = cls.empty(width, height, border=border, **kwargs)
        for (x, y), stack in objects.items():
            game.cells[game.index(x, y)] += _to_codes(stack)
        return game

    @classmethod
    def from_state(cls, state: dict[str, Any] | str) -> "BabaIsAIGame":
        """Rebuild a game from :meth:`to_state` (a dict or its JSON text)."""
        if isinstance(state, str):
            state = json.loads(state)
        width, height = int(state["width"]), int(state["height"])
        grid = state["grid"]
        if len(grid) != height or any(len(row) != width for row in grid):
            raise ValueError("state['grid'] must be height rows of width stacks")
        cells = [stack for row in grid for stack in row]
        return cls(
            width,
            height,
            cells,
            step_count=state.get("step", 0),
            max_steps=state.get("max_steps", MAX_STEPS),
            colors=state.get("colors"),
            level=state.get("level"),
        )

    def to_state(self) -> dict[str, Any]:
        """A JSON-serialisable snapshot: grid size, every cell's stack (``grid[y][x]``, bottom
        first), step counter, step limit, colours and level id. Enough to plan or restore from."""
        w = self.width
        grid = [
            [[CODE_TO_NAME[c] for c in self.cells[y * w + x]] for x in range(w)] for y in range(self.height)
        ]
        return {
            "width": self.width,
            "height": self.height,
            "grid": grid,
            "step": self.step_count,
            "max_steps": self.max_steps,
            "colors": dict(self.colors),
            "level": self.level,
        }

    def copy(self) -> "BabaIsAIGame":
        """An independent copy."""
        game = BabaIsAIGame(
            self.width, self.height, self.cells, self.step_count, self.max_steps, self.colors, self.level, encoded=True
        )
        game._ruleset = self._ruleset
        return game

    # -- access ----------------------------------------------------------------------------
    def index(self, x: int, y: int) -> int:
        """Row-major index of cell ``(x, y)``."""
        if not (0 <= x < self.width and 0 <= y < self.height):
            raise IndexError(f"({x}, {y}) is outside the {self.width} x {self.height} grid")
        return y * self.width + x

    def position(self, index: int) -> tuple[int, int]:
        """``(x, y)`` of a row-major index."""
        return index % self.width, index // self.width

    def stack(self, x: int, y: int) -> list[str]:
        """The names of the objects on ``(x, y)``, bottom first."""
        return [CODE_TO_NAME[c] for c in self.cells[self.index(x, y)]]

    def top(self, x: int, y: int) -> str | None:
        """The name of the top object on ``(x, y)`` (``None`` for an empty cell)."""
        stack = self.cells[self.index(x, y)]
        return CODE_TO_NAME[stack[-1]] if stack else None

    def put(self, x: int, y: int, name: str) -> None:
        """Stack object ``name`` on ``(x, y)``."""
        self.cells[self.index(x, y)] += _to_codes(name)
        self._ruleset = None

    def move_top(self, source: tuple[int, int], target: tuple[int, int]) -> None:
        """Move the top object of ``source`` onto ``target`` (level generation helper)."""
        i, j = self.index(*source), self.index(*target)
        if i == j or not self.cells[i]:
            return
        code = self.cells[i][-1]
        self.cells[i] = self.cells[i][:-1]
        self.cells[j] += code
        self._ruleset = None

    def find(self, name: str) -> list[tuple[int, int]]:
        """Cells whose top is ``name``, in row-major order."""
        code = NAME_TO_CODE[name]
        return [self.position(k) for k, s in enumerate(self.cells) if s and s[-1] == code]

    @property
    def ruleset(self) -> RuleSet:
        """The rules in force (read from the current grid)."""
        if self._ruleset is None:
            self._ruleset = parse_rules(self.cells, self.width)
        return self._ruleset

    @property
    def rules(self) -> list[Rule]:
        """The active rules, in reading order (NOUN IS NOUN included)."""
        return self.ruleset.as_rules()

    def you_objects(self) -> list[tuple[int, int]]:
        """Cells whose top object is YOU under the current rules."""
        you = self.ruleset.you
        return [self.position(k) for k, s in enumerate(self.cells) if s and s[-1] in you]

    def reference_position(self) -> tuple[int, int] | None:
        """BALROG's reference point: the first cell (row-major) whose top is the object named in the
        last "is you" rule; ``None`` when there is none (BALROG then resets the level)."""
        code = self.ruleset.last_you
        if code is None:
            return None
        for k, stack in enumerate(self.cells):
            if stack and stack[-1] == code:
                return self.position(k)
        return None

    def key(self) -> str:
        """A hashable identity of the grid contents (the step counter is not part of it)."""
        return ",".join(self.cells)

    # -- play ------------------------------------------------------------------------------
    def step(self, action: int | str) -> tuple[float, bool, bool]:
        """Play one action (index or name); return ``(reward, done, won)``.

        A win gives ``1 - 0.9 * t / max_steps`` with ``t`` the winning step and ends the game; the
        game also ends when ``t`` reaches ``max_steps``.
        """
        if isinstance(action, str):
            action = ACTIONS.index(action)
        if not 0 <= int(action) < len(ACTIONS):
            raise ValueError(f"action {action} is not in 0..{len(ACTIONS) - 1}")
        self.step_count += 1
        won, self._ruleset = advance(self.cells, self.width, int(action), self.ruleset)
        reward = win_reward(self.step_count, self.max_steps) if won else 0.0
        done = won or self.step_count >= self.max_steps
        return reward, done, won

    def ascii(self) -> str:
        """A compact text picture of the tops (one character per cell; rule blocks upper case,
        ``I`` for is, ``Y``/``V``/``S`` for you/win/stop, objects lower case, ``#`` border)."""
        rows = []
        for y in range(self.height):
            row = ""
            for x in range(self.width):
                stack = self.cells[y * self.width + x]
                row += stack[-1] if stack else "."
            rows.append(row)
        return "\n".join(rows)

    def __repr__(self) -> str:
        return f"BabaIsAIGame({self.width}x{self.height}, step={self.step_count}, level={self.level!r})"
