"""Prompts: how a state of a text environment is shown to the policy.

A prompt is a chat (a list of ``{"role", "content"}`` messages) in BALROG's structure:

1. ``system``: the environment's :attr:`~ricol_trl.envs.TextEnv.instruction` (the game, its
   actions with one-line descriptions, tips, and the goal last);
2. the last ``history_window`` steps as alternating turns: ``user`` = that step's observation,
   ``assistant`` = the action taken;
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
"""

from __future__ import annotations

from typing import Sequence

__all__ = [
    "FEEDBACK_POSITIONS",
    "DEFAULT_QUESTION",
    "FEEDBACK_HEADER",
    "build_messages",
    "build_conversation",
    "split_messages",
    "with_feedback",
]

FEEDBACK_POSITIONS = ("after_observation", "before_observation", "system")
DEFAULT_QUESTION = "What is your next action? Answer with one of the actions only."
FEEDBACK_HEADER = "Feedback on this situation, from hindsight:"


def build_messages(
    instruction: str,
    observation: str,
    history: Sequence[tuple[str, str]] = (),
    history_window: int = 2,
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
        history_window: how many past pairs to show (``0`` shows none). Default 2, as in the
            paper's BabyAI prompts.
        feedback: Reflector feedback to insert, or ``None`` for the policy's plain prompt.
        feedback_position: where the feedback goes, one of :data:`FEEDBACK_POSITIONS`.
        question: the closing request for an action.
    """
    if history_window < 0:
        raise ValueError(f"history_window must be >= 0, got {history_window}")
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
