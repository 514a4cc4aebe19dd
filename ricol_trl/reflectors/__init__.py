"""Reflectors: hindsight feedback for every step of finished episodes (RICL, step 2).

One protocol (:class:`Reflector`: ``reflect(episodes) -> list[list[Reflection]]``, batched, with a
:class:`HindsightView` per step) and its implementations:

* :class:`HFReflector` -- a local ``transformers`` model (the policy itself by default) with the
  editable prompt :data:`DEFAULT_TEMPLATE`;
* :class:`OpenAIReflector` -- any OpenAI-compatible chat-completions endpoint (OpenAI, vLLM) through
  the ``openai`` async client: bounded concurrency, the client's timeouts and retries;
* :class:`BabyAIHindsightReflector` -- the scripted BabyAI expert (true state + shortest paths),
  the hand-crafted feedback of the paper's section 6.6;
* :class:`KeyDoorHindsightReflector` -- the same for the key-door corridor;
* :class:`BabaIsAIReflector` -- the BabaIsAI planning expert behind the same protocol;
* :class:`NoisyReflector` -- wrong feedback with probability ``1 - accuracy``.

:func:`reflect_dataset` adds the feedback columns to a trajectory dataset; :class:`ReflectionCache`
makes reflections reproducible and cheap to recompute. See ``docs/reflectors.md``.
"""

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
    PromptedReflector,
    PromptTemplate,
    outcome_text,
    parse_episode_feedback,
    parse_feedback,
)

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
    "parse_feedback",
    "parse_episode_feedback",
    "outcome_text",
    "HFReflector",
    "OpenAIReflector",
    "DEFAULT_BASE_URL",
    "BabyAIHindsightReflector",
    "KeyDoorHindsightReflector",
    "BabaIsAIReflector",
    "NoisyReflector",
]
