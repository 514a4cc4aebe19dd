"""BabaIsAI (BALROG's second benchmark) as ricol-trl text environments.

``make_env("babaisai/goto_win")`` builds one of BALROG's 40 levels (:data:`ENV_IDS`); Gymnasium ids
``ricol_trl/BabaIsAI-<id>-v0`` are registered at import (see :data:`GYM_IDS`). The package holds
the game engine (:mod:`.engine`), the level generator (:mod:`.levels`), BALROG's observation text
(:mod:`.text`), the text environment (:mod:`.env`) and a PNG renderer (:mod:`.render`); the
planning expert is :mod:`ricol_trl.experts.babaisai`.
"""

from __future__ import annotations

import re
from typing import Any

from ..gym_registration import register_gymnasium
from .engine import ACTIONS, MAX_STEPS, BabaIsAIGame, Rule, RuleSet, parse_rules, win_reward
from .env import BabaIsAIEnv
from .levels import LEVEL_IDS, generate_level, level_config
from .render import render_png
from .text import instruction_text, observation_text

__all__ = [
    "ENV_IDS",
    "GYM_IDS",
    "make",
    "gym_id",
    "ACTIONS",
    "MAX_STEPS",
    "BabaIsAIEnv",
    "BabaIsAIGame",
    "Rule",
    "RuleSet",
    "parse_rules",
    "win_reward",
    "generate_level",
    "level_config",
    "observation_text",
    "instruction_text",
    "render_png",
]

#: The 40 BALROG level ids served as ``babaisai/<id>``.
ENV_IDS: list[str] = list(LEVEL_IDS)


def gym_id(name: str) -> str:
    """The Gymnasium id of level ``name``: ``ricol_trl/BabaIsAI-<name>-v0`` with any character
    Gymnasium's id grammar rejects (anything but letters, digits, ``_``, ``-``, ``.``, ``:``)
    replaced by ``_`` (none of BALROG's ids has one)."""
    return f"ricol_trl/BabaIsAI-{re.sub(r'[^A-Za-z0-9_.:-]', '_', name)}-v0"


#: Gymnasium id -> ricol-trl id, registered at import.
GYM_IDS: dict[str, str] = {gym_id(name): f"babaisai/{name}" for name in ENV_IDS}


def make(name: str, **kwargs: Any) -> BabaIsAIEnv:
    """Build the text environment for level ``name`` (one of :data:`ENV_IDS`)."""
    if name not in ENV_IDS:
        raise ValueError(f"unknown BabaIsAI level {name!r}; known: {ENV_IDS}")
    return BabaIsAIEnv(level=name, **kwargs)


for _gym_id, _text_id in GYM_IDS.items():
    register_gymnasium(_gym_id, _text_id)
