"""Reflectors: hindsight feedback for every step of finished episodes (RICL, step 2).

One protocol (:class:`Reflector`: ``reflect(episodes) -> list[list[Reflection]]``, batched, with a
:class:`HindsightView` per step) and its implementations:

* :class:`HFReflector` -- a local ``transformers`` model (the policy itself by default) with the
  editable prompt :data:`DEFAULT_TEMPLATE`, or :data:`HINDSIGHT_TEMPLATE` (the whole trajectory
  text, the best action of every step asked for and read back as the trajectory reflector's
  feedback);
* :class:`OpenAIReflector` -- any OpenAI-compatible chat-completions endpoint (OpenAI, vLLM) through
  the ``openai`` async client: bounded concurrency, the client's timeouts and retries;
* :class:`BabyAIHindsightReflector` -- the scripted BabyAI expert (true state + shortest paths),
  the hand-crafted feedback of the paper's section 6.6;
* :class:`KeyDoorHindsightReflector` -- the same for the key-door corridor;
* :class:`BabaIsAIReflector` -- the BabaIsAI planning expert behind the same protocol;
* :class:`BabyAITrajectoryReflector` -- BabyAI feedback from the episode's text alone (no true
  state): dead reckoning, a map of what was seen, the target located in hindsight;
* :class:`NoisyReflector` -- wrong feedback with probability ``1 - accuracy``.

:func:`make_reflector` turns a reflector's name (``"expert"``, ``"trajectory"``) into one.
:func:`reflect_dataset` adds the feedback columns to a trajectory dataset; :class:`ReflectionCache`
makes reflections reproducible and cheap to recompute. See ``docs/reflectors.md``.
"""

from typing import Any

from .babaisai import BabaIsAIReflector
from .babyai import BabyAIHindsightReflector
from .base import HindsightView, Reflection, Reflector, ScriptedReflector, hindsight_views
from .cache import ReflectionCache
from .dataset import FEEDBACK_COLUMNS, reflect_dataset
from .hf import HFReflector
from .keydoor import KeyDoorHindsightReflector
from .noisy import NoisyReflector
from .openai_compat import DEFAULT_BASE_URL, OpenAIReflector
from .prompting import (
    DEFAULT_EPISODE_USER,
    DEFAULT_MAX_FEEDBACK_CHARS,
    DEFAULT_MAX_FUTURE_STEPS,
    DEFAULT_STEP_LINE,
    DEFAULT_SYSTEM,
    DEFAULT_TEMPLATE,
    DEFAULT_USER,
    HINDSIGHT_EPISODE_USER,
    HINDSIGHT_SYSTEM,
    HINDSIGHT_TEMPLATE,
    HINDSIGHT_USER,
    PromptedReflector,
    PromptTemplate,
    outcome_text,
    parse_action,
    parse_episode_actions,
    parse_episode_feedback,
    parse_feedback,
)
from .trajectory import BabyAITrajectoryReflector

__all__ = [
    "Reflection",
    "HindsightView",
    "Reflector",
    "ScriptedReflector",
    "ReflectionCache",
    "hindsight_views",
    "reflect_dataset",
    "FEEDBACK_COLUMNS",
    "PromptTemplate",
    "PromptedReflector",
    "DEFAULT_TEMPLATE",
    "DEFAULT_SYSTEM",
    "DEFAULT_USER",
    "DEFAULT_EPISODE_USER",
    "DEFAULT_STEP_LINE",
    "DEFAULT_MAX_FUTURE_STEPS",
    "DEFAULT_MAX_FEEDBACK_CHARS",
    "HINDSIGHT_TEMPLATE",
    "HINDSIGHT_SYSTEM",
    "HINDSIGHT_USER",
    "HINDSIGHT_EPISODE_USER",
    "parse_feedback",
    "parse_episode_feedback",
    "parse_action",
    "parse_episode_actions",
    "outcome_text",
    "HFReflector",
    "OpenAIReflector",
    "DEFAULT_BASE_URL",
    "BabyAIHindsightReflector",
    "KeyDoorHindsightReflector",
    "BabaIsAIReflector",
    "NoisyReflector",
    "BabyAITrajectoryReflector",
    "REFLECTOR_NAMES",
    "make_reflector",
]

#: The names :func:`make_reflector` knows.
REFLECTOR_NAMES = ("expert", "trajectory")


def make_reflector(name: str, env_id: str, **options: Any) -> Reflector:
    """The reflector called ``name`` for the environment ``env_id``.

    * ``"expert"``: the privileged scripted expert of the environment's family (it reads the
      true state): ``babyai/*`` -> :class:`BabyAIHindsightReflector`, ``keydoor*`` ->
      :class:`KeyDoorHindsightReflector`, ``babaisai/*`` -> :class:`BabaIsAIReflector`.
      ``style`` sets the phrasing (not for BabaIsAI, which has one), ``unseen`` the BabyAI
      expert's rule for targets out of view.
    * ``"trajectory"``: :class:`BabyAITrajectoryReflector`, from the episode's text alone
      (``babyai/*`` only). Its one phrasing is the expert's ``"action"`` style; ``unseen`` is
      ``"hindsight"`` (default: toward where later steps saw the target) or ``"search"``.

    Options whose value is ``None`` are left out (the reflector's default); the others go to the
    reflector's constructor. Raises ``ValueError`` for an unknown name, an environment the
    reflector does not serve, or an option it does not take.
    """
    options = {key: value for key, value in options.items() if value is not None}
    family = str(env_id).split("/", 1)[0]
    if name == "expert":
        experts = {"babyai": BabyAIHindsightReflector, "keydoor": KeyDoorHindsightReflector, "babaisai": BabaIsAIReflector}
        if family not in experts:
            raise ValueError(f"no scripted expert for {env_id!r} (experts: {sorted(experts)}); use --reflector self or openai")
        if "style" in options and family == "babaisai":
            raise ValueError("the BabaIsAI expert has a single phrasing: leave reflector_style unset")
        if "unseen" in options and family != "babyai":
            raise ValueError(f"reflector_unseen applies to BabyAI's reflectors only, not to {env_id!r}: leave it unset")
        cls = experts[family]
    elif name == "trajectory":
        if family != "babyai":
            raise ValueError(f"the trajectory reflector reads BabyAI-Text episodes only (babyai/*), not {env_id!r}; "
                             "use --reflector expert, self or openai")
        if options.pop("style", "action") != "action":
            raise ValueError("the trajectory reflector has a single phrasing (the expert's 'action' style): "
                             "leave reflector_style unset")
        cls = BabyAITrajectoryReflector   # unseen: "hindsight" (default), "search" or "advance"
    else:
        raise ValueError(f"unknown reflector {name!r}: expected one of {list(REFLECTOR_NAMES)}")
    try:
        return cls(**options)
    except TypeError as error:   # an option the constructor does not take
        raise ValueError(f"{name} reflector for {env_id!r}: {error}") from None
