"""Prompts: how a state of a text environment is shown to the policy.

A prompt is a chat (a list of ``{"role", "content"}`` messages) in BALROG's structure:

1. ``system``: the environment's :attr:`~ricol_trl.envs.TextEnv.instruction` (the game, its
   actions with one-line descriptions, tips, and the goal last);
2. the last ``history_window`` steps as alternating turns: ``user`` = that step's observation,
   ``assistant`` = the action taken (:data:`DEFAULT_HISTORY_WINDOW`, the one default, shows none);
3. ``user``: the current observation, then the question asking for the next action.

**Feedback** (the Reflector's hindsight text for this state, used by RICL) goes at one of the
places of :data:`FEEDBACK_POSITIONS`:

* ``"after_observation"`` (default): in the last user message, right after the current observation
  and before the question -- the placement that moves the default model the most;
* ``"before_observation"``: in the last user message, before the current observation;
* ``"system"``: appended to the system message.

A prompt with ``feedback=None`` is byte-identical to the policy's own prompt, so pi and pi' differ
only by the inserted text.

:func:`build_conversation` is the other shape: the whole episode as one growing chat (every
observation a user turn asking for the next action, every action an assistant turn), the policy of
multi-turn GRPO. Its first turn is :func:`build_messages`' prompt with no history, and each step's
conversation extends the previous step's by two messages.

A **prompter** decides which of the two a rollout's policy sees at every step
(:func:`~ricol_trl.rollout.run_rollouts`' ``prompter``): :class:`WindowedPrompter` (the last
``history_window`` steps, optionally with feedback: RICOL's policy) or :class:`ConversationPrompter`
(the whole episode: multi-turn GRPO's policy). Anything with the :class:`Prompter` method works.
"""

from __future__ import annotations

import numbers
from dataclasses import dataclass
from typing import Any, Callable, Protocol, Sequence

__all__ = [
    "FEEDBACK_POSITIONS",
    "DEFAULT_QUESTION",
    "FEEDBACK_HEADER",
    "DEFAULT_HISTORY_WINDOW",
    "check_history_window",
    "build_messages",
    "build_conversation",
    "split_messages",
    "with_feedback",
    "Prompter",
    "WindowedPrompter",
    "ConversationPrompter",
]

FEEDBACK_POSITIONS = ("after_observation", "before_observation", "system")
DEFAULT_QUESTION = "What is your next action? Answer with one of the actions only."
FEEDBACK_HEADER = "Feedback on this situation, from hindsight:"
#: Past (observation, action) pairs in a prompt unless told otherwise: none (the paper's BabyAI
#: prompts show 2). The default of :func:`build_messages`, :class:`WindowedPrompter`,
#: :func:`~ricol_trl.rollout.run_rollouts`, ``RICOLConfig.history_window`` and ``ricol-trl eval``.
DEFAULT_HISTORY_WINDOW = 0


def check_history_window(history_window: Any) -> int:
    """Return ``history_window`` if it is a valid number of past steps to show (an integer >= 0);
    raise ``ValueError`` naming the value otherwise. The one check of every ``history_window``."""
    if not isinstance(history_window, numbers.Integral) or history_window < 0:
        raise ValueError(f"history_window must be an integer >= 0, got {history_window!r}")
    return history_window


def build_messages(
    instruction: str,
    observation: str,
    history: Sequence[tuple[str, str]] = (),
    history_window: int = DEFAULT_HISTORY_WINDOW,
    feedback: str | None = None,
    feedback_position: str = "after_observation",
    question: str = DEFAULT_QUESTION,
) -> list[dict[str, str]]:
    """Build the chat messages for one state.

    Args:
        instruction: the system prompt (the environment's ``instruction``).
        observation: the current observation text.
        history: earlier ``(observation, action)`` pairs of the episode, oldest first; only the
            last ``history_window`` are shown.
        history_window: how many past pairs to show (``0`` shows none). Default
            :data:`DEFAULT_HISTORY_WINDOW` (0; the paper's BabyAI prompts show 2).
        feedback: Reflector feedback to insert, or ``None`` for the policy's plain prompt.
        feedback_position: where the feedback goes, one of :data:`FEEDBACK_POSITIONS`.
        question: the closing request for an action.
    """
    check_history_window(history_window)
    if feedback_position not in FEEDBACK_POSITIONS:
        raise ValueError(f"feedback_position must be one of {FEEDBACK_POSITIONS}, got {feedback_position!r}")
    system = instruction
    if feedback is not None and feedback_position == "system":
        system = f"{instruction}\n\n{FEEDBACK_HEADER}\n{feedback}"
    messages = [{"role": "system", "content": system}]
    shown = list(history)[-history_window:] if history_window else []
    for past_observation, past_action in shown:
        messages.append({"role": "user", "content": f"Observation:\n{past_observation}"})
        messages.append({"role": "assistant", "content": past_action})
    parts = []
    if feedback is not None and feedback_position == "before_observation":
        parts.append(f"{FEEDBACK_HEADER}\n{feedback}")
    parts.append(f"Observation:\n{observation}")
    if feedback is not None and feedback_position == "after_observation":
        parts.append(f"{FEEDBACK_HEADER}\n{feedback}")
    parts.append(question)
    messages.append({"role": "user", "content": "\n\n".join(parts)})
    return messages


def _observation_turn(observation: str, question: str) -> dict[str, str]:
    return {"role": "user", "content": f"Observation:\n{observation}\n\n{question}"}


def build_conversation(
    instruction: str,
    observation: str,
    history: Sequence[tuple[str, str]] = (),
    question: str = DEFAULT_QUESTION,
) -> list[dict[str, str]]:
    """The whole episode so far as one chat: the instruction, then for every earlier
    ``(observation, action)`` pair of ``history`` the observation's turn and the action's, then
    the current observation's turn. With no history it equals ``build_messages(instruction,
    observation, (), 0)``."""
    messages = [{"role": "system", "content": instruction}]
    for past_observation, past_action in history:
        messages.append(_observation_turn(past_observation, question))
        messages.append({"role": "assistant", "content": past_action})
    messages.append(_observation_turn(observation, question))
    return messages


def split_messages(messages: Sequence[dict[str, str]], question: str = DEFAULT_QUESTION):
    """Recover ``(instruction, observation, history)`` from a prompt made by :func:`build_messages`
    without feedback. Raises ``ValueError`` for a prompt of another shape."""
    messages = list(messages)
    error = ValueError(
        "this prompt was not built by ricol_trl.prompts.build_messages (without feedback); "
        "rebuild it with build_messages to insert feedback"
    )
    if len(messages) < 2 or len(messages) % 2 or messages[0]["role"] != "system":
        raise error
    observation_prefix = "Observation:\n"
    last = messages[-1]["content"]
    closing = "\n\n" + question
    if messages[-1]["role"] != "user" or not last.startswith(observation_prefix) or not last.endswith(closing):
        raise error
    observation = last[len(observation_prefix) : -len(closing)]
    history = []
    for user, assistant in zip(messages[1:-1:2], messages[2:-1:2]):
        if user["role"] != "user" or assistant["role"] != "assistant" or not user["content"].startswith(observation_prefix):
            raise error
        history.append((user["content"][len(observation_prefix) :], assistant["content"]))
    return messages[0]["content"], observation, history


def with_feedback(
    messages: Sequence[dict[str, str]],
    feedback: str | None,
    feedback_position: str = "after_observation",
    question: str = DEFAULT_QUESTION,
) -> list[dict[str, str]]:
    """The same prompt with ``feedback`` inserted at ``feedback_position`` (pi' of RICL).

    ``messages`` must come from :func:`build_messages` without feedback (the rollout's ``prompt``
    column); the result differs from it only by the inserted feedback block, which is checked.
    ``feedback=None`` (or empty) returns the prompt unchanged.
    """
    instruction, observation, history = split_messages(messages, question)
    if FEEDBACK_HEADER in observation or FEEDBACK_HEADER in instruction:
        raise ValueError("this prompt already holds feedback; pass the plain prompt built by build_messages")
    plain = build_messages(instruction, observation, history, len(history), question=question)
    if plain != list(messages):
        raise ValueError("prompt does not round-trip through build_messages; cannot insert feedback safely")
    if not feedback:
        return plain
    return build_messages(instruction, observation, history, len(history), feedback, feedback_position, question)


class Prompter(Protocol):
    """How a rollout prompts its policy: the chat messages of one step of one episode.

    :func:`~ricol_trl.rollout.run_rollouts` calls :meth:`prompt` once per live environment and
    step, before the policy acts; the messages are the row's ``prompt``. Implementations:
    :class:`WindowedPrompter` and :class:`ConversationPrompter`.
    """

    def prompt(self, env: Any, observation: str, history: Sequence[tuple[str, str]], step: int) -> list[dict[str, str]]:
        """The messages for ``env`` (its ``instruction`` is the system prompt) at ``observation``,
        after the episode's earlier ``(observation, action played)`` pairs ``history`` (oldest
        first; ``step`` = the number of steps played)."""
        ...


@dataclass(frozen=True)
class WindowedPrompter:
    """Prompt with the last ``history_window`` steps (:func:`build_messages`): RICOL's policy.

    Args:
        history_window (`int`, defaults to :data:`DEFAULT_HISTORY_WINDOW`):
            past (observation, action) pairs shown (``0``: the current observation only).
        feedback_fn (`Callable[[dict], str | None]`, *optional*):
            ``feedback_fn(context) -> text | None`` inserted in the prompt while acting (an
            in-context-updated policy, e.g. for evaluating pi' online); ``context`` has ``env``,
            ``observation``, ``history``, ``step``. ``None`` (default): the policy's plain prompt.
    """

    history_window: int = DEFAULT_HISTORY_WINDOW
    feedback_fn: Callable[[dict], str | None] | None = None

    def __post_init__(self):
        check_history_window(self.history_window)

    def prompt(self, env: Any, observation: str, history: Sequence[tuple[str, str]], step: int) -> list[dict[str, str]]:
        feedback = None
        if self.feedback_fn is not None:
            feedback = self.feedback_fn({"env": env, "observation": observation, "history": history, "step": step})
        return build_messages(env.instruction, observation, history, self.history_window, feedback=feedback)


@dataclass(frozen=True)
class ConversationPrompter:
    """Prompt with the whole episode so far as one chat (:func:`build_conversation`): multi-turn
    GRPO's policy (:mod:`ricol_trl.grpo`). Every step's prompt extends the previous step's by two
    messages; it takes no feedback (it would break that growth)."""

    def prompt(self, env: Any, observation: str, history: Sequence[tuple[str, str]], step: int) -> list[dict[str, str]]:
        return build_conversation(env.instruction, observation, history)
