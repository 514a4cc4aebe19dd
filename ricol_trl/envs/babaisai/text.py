"""BabaIsAI observation text exactly as BALROG shows it, and our instruction prompt.

Observation (no trailing newline)::

    Active rules:
    door is win
    baba is you

    Objects on the map:
    rule `door` 2 step to the left and 2 step up
    ...

* Rules: one ``<noun> is <property>`` line per NOUN IS PROPERTY rule, in reading order (NOUN IS
  NOUN rules are not listed).
* Reference point: the first cell (row-major) whose top is the object named in the *last*
  "is you" rule. Listed: every cell whose top is a ball, key, door, (dividing) wall or rule block,
  row by row; baba and the border never appear.
* Offsets: ``dx = x - ref_x``, ``dy = y - ref_y``; ``"{dx} step(s) to the right"`` /
  ``"{-dx} step to the left"``, ``" and "``, ``"{dy} step(s) down"`` / ``"{-dy} step up"``. BALROG's
  quirk is kept: "steps" only when the *signed* value exceeds 1, so left and up always say "step".
  The reference object's own line (when it is a listed type) is empty.
"""

from __future__ import annotations

from .engine import CODE_TO_NAME, NOUN_BLOCKS, PROPERTY_BLOCKS, IS_CODE, BabaIsAIGame

__all__ = [
    "ACTION_DESCRIPTIONS",
    "NO_YOU_NOTICE",
    "rules_text",
    "objects_text",
    "observation_text",
    "reset_observation_text",
    "instruction_text",
    "describe_offset",
]

#: Prefix BALROG shows when no object is YOU and the level is reset (it is followed directly,
#: without a line break, by the rules that were in force and the new level).
NO_YOU_NOTICE = "[...] IS YOU rule was broken, environment reset"

#: One-line description per action, in the order of the action list.
ACTION_DESCRIPTIONS = [
    "wait one step; nothing moves",
    "move everything that is YOU one cell up (y - 1), pushing word blocks in the way",
    "move everything that is YOU one cell to the right (x + 1), pushing word blocks in the way",
    "move everything that is YOU one cell down (y + 1), pushing word blocks in the way",
    "move everything that is YOU one cell to the left (x - 1), pushing word blocks in the way",
]

_LISTED_OBJECTS = {"l": "ball", "k": "key", "d": "door", "w": "wall"}


def _listed_name(code: str) -> str | None:
    if code in _LISTED_OBJECTS:
        return _LISTED_OBJECTS[code]
    if code in NOUN_BLOCKS or code in PROPERTY_BLOCKS or code == IS_CODE:
        return f"rule `{CODE_TO_NAME[code].split(':', 1)[1]}`"
    return None


def rules_text(game: BabaIsAIGame) -> str:
    """The active NOUN IS PROPERTY rules, one ``"<noun> is <property>"`` per line."""
    return "\n".join(f"{noun} is {prop}" for noun, prop in game.ruleset.property_rules())


def _step_word(value: int) -> str:
    return "steps" if value > 1 else "step"  # signed on purpose: BALROG's quirk


def describe_offset(name: str, dx: int, dy: int) -> str:
    """One object line: ``name`` and its offset from the reference point (``""`` at (0, 0))."""
    x_part = ""
    if dx > 0:
        x_part = f"{dx} {_step_word(dx)} to the right"
    elif dx < 0:
        x_part = f"{-dx} {_step_word(dx)} to the left"
    y_part = ""
    if dy > 0:
        y_part = f"{dy} {_step_word(dy)} down"
    elif dy < 0:
        y_part = f"{-dy} {_step_word(dy)} up"
    if x_part and y_part:
        return f"{name} {x_part} and {y_part}"
    if x_part:
        return f"{name} {x_part}"
    if y_part:
        return f"{name} {y_part}"
    return ""


def objects_text(game: BabaIsAIGame) -> str | None:
    """The "Objects on the map" lines, or ``None`` when there is no reference (no YOU object)."""
    reference = game.reference_position()
    if reference is None:
        return None
    rx, ry = reference
    lines = []
    for k, stack in enumerate(game.cells):
        if not stack:
            continue
        name = _listed_name(stack[-1])
        if name is None:
            continue
        x, y = game.position(k)
        lines.append(describe_offset(name, x - rx, y - ry))
    return "\n".join(lines)


def observation_text(game: BabaIsAIGame) -> str:
    """The full observation of a game that has a YOU reference (see the module docstring)."""
    objects = objects_text(game)
    if objects is None:
        raise ValueError("no object is YOU: use reset_observation_text")
    return f"Active rules:\n{rules_text(game)}\n\nObjects on the map:\n{objects}"


def reset_observation_text(broken: BabaIsAIGame, new_level: BabaIsAIGame) -> str:
    """The observation after a step that left no YOU object: BALROG's notice, the rules that were
    in force, then the new level's observation (under "Objects on the map:", as BALROG nests it)."""
    return (
        f"{NO_YOU_NOTICE}Active rules:\n{rules_text(broken)}\n\n"
        f"Objects on the map:\n{observation_text(new_level)}"
    )


_GENERIC_INSTRUCTION = """You are playing Baba Is You, a puzzle on a grid where the rules of the game are themselves word blocks lying on the grid. You can push the word blocks around to change the rules.

How the game works:
- A rule is three word blocks in a line, read left to right or top to bottom: "[Subject] IS [Property]", for example "baba is you" or "door is win". Only complete, straight rules are active; the observation lists them under "Active rules".
- Whatever is YOU is what you control: every action moves all YOU objects one cell at once.
- You win as soon as YOU steps onto an object that is WIN.
- Objects that are STOP cannot be walked through (for example, walls when "wall is stop" is active).
- Word blocks can always be pushed (a line of them is pushed together) but can never be walked onto. Objects that are not STOP can be walked over.
- A rule "[Subject] IS [Object]", such as "ball is key", turns every subject into that object.
- If nothing is YOU any more, nothing can move and the level restarts.
- The observation gives the position of every object and word block relative to you, for example "rule `is` 2 steps to the right and 1 step up" ("step" and "steps" are used loosely). Your own object, baba, is not listed, nor is the border around the level.

Actions (answer with exactly one of them):
{actions}

Tips:
- Read the active rules first: they tell you what you are, what wins and what blocks you.
- If some object is already WIN, walk onto it.
- If nothing is WIN, make a rule "[Object] IS WIN" by pushing a noun block in line with "is" and "win", then walk onto that object.
- If a wall that is STOP is in the way, break "wall is stop" by pushing one of its three blocks out of line.
- You can become another object: a rule "[Object] IS YOU" lets you control that object instead.
- Do not break the rule that makes you YOU unless another object becomes YOU.
- Some word blocks and objects are distractors; you have at most 100 steps, and fewer steps score higher."""


def instruction_text(actions: list[str], descriptions: list[str], mission: str) -> str:
    """The system prompt: the generic explanation first (shared by every episode, so it can be a
    cached token prefix), the episode-specific goal last."""
    listing = "\n".join(f"- {a}: {d}" for a, d in zip(actions, descriptions))
    return _GENERIC_INSTRUCTION.format(actions=listing) + f"\n\nYour goal: {mission}."
