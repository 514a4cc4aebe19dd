"""The reflector prompt (shared by :class:`HFReflector` and :class:`OpenAIReflector`) and the
parser of its answers.

:data:`DEFAULT_TEMPLATE` follows the paper's reflector prompt in spirit: a system message saying
what a reflector does, and a user message with the mission, the trajectory from step ``t`` on as
numbered ``Step k: observation / action / reward`` lines, the outcome, and the request for concise
feedback on what the agent should do at step ``t``. Every part is an editable format string of
:class:`PromptTemplate`; :func:`parse_feedback` turns a model's answer into feedback text.
"""

from __future__ import annotations

import hashlib
import json
import re
from dataclasses import asdict, dataclass, replace
from typing import Any, Sequence

from .base import HindsightView, Reflection, Reflector, action_of

__all__ = [
    "cut_feedback",
    "PromptTemplate",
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
    "PromptedReflector",
]

#: How many steps (step ``t`` included) the default prompt shows before eliding the rest.
DEFAULT_MAX_FUTURE_STEPS = 12
#: Parsed feedback is cut to at most this many characters (at a sentence or word boundary).
DEFAULT_MAX_FEEDBACK_CHARS = 300

DEFAULT_SYSTEM = (
    "You are the Reflector of a learning agent that plays a text game. After an episode is over, "
    "you look back at what happened from one of its steps to the end: what the agent saw, what it "
    "did, the rewards it got and how the episode ended. From this hindsight you write short, "
    "concrete feedback for that one step: which action the agent should take in that situation, "
    "and why. Be specific to the situation; do not repeat the rules."
)

DEFAULT_USER = """\
The agent's goal: {mission}
Actions: {actions}

What happened from step {step} to the end of the episode:
{trajectory}

Outcome: {outcome}

Analyse the trajectory from step {step} on. At step {step} the agent saw:
{observation}
and chose "{action}". In one or two sentences, give concise feedback on what the agent should do \
in the situation of step {step}: name the best action and say why. Answer with the feedback only."""

DEFAULT_EPISODE_USER = """\
The agent's goal: {mission}
Actions: {actions}

The episode, step by step:
{trajectory}

Outcome: {outcome}

Analyse the episode. For every step from {step} to {last_step}, give concise feedback on what the \
agent should do in that situation: name the best action and say why. Write exactly one line per \
step, in the form "Step k: <feedback>", and nothing else."""

DEFAULT_STEP_LINE = "Step {k}: observation: {observation} / action: {action} / reward: {reward}"


@dataclass(frozen=True)
class PromptTemplate:
    """The reflector's prompt, as format strings.

    Attributes:
        system: the system message (placeholders as in ``user``).
        user: the user message of ``mode="per_step"``. Placeholders: ``{mission}``,
            ``{instruction}`` (the policy's system prompt: game rules), ``{actions}`` (the action
            set, comma-separated, or "free text"), ``{step}`` (``t``), ``{last_step}``,
            ``{trajectory}`` (the step lines), ``{outcome}``, ``{observation}`` and ``{action}``
            (those of step ``t``).
        episode_user: the user message of ``mode="per_episode"`` (one prompt per episode asking
            for one ``Step k: ...`` line per step); same placeholders, ``{step}`` being the first
            step asked about.
        step_line: one trajectory line; placeholders ``{k}`` (the step index), ``{observation}``
            (newlines replaced by ``"; "``), ``{action}`` and ``{reward}`` (``:g`` formatted).
        max_future_steps: how many step lines to show from step ``t`` (``None``: all). Longer
            trajectories show the first ``max_future_steps`` lines, then
            ``"... (n more steps not shown)"``, then the final observation.
        final_line: the line after the steps; placeholder ``{observation}``.
    """

    system: str = DEFAULT_SYSTEM
    user: str = DEFAULT_USER
    episode_user: str = DEFAULT_EPISODE_USER
    step_line: str = DEFAULT_STEP_LINE
    max_future_steps: int | None = DEFAULT_MAX_FUTURE_STEPS
    final_line: str = "Final observation: {observation}"

    def replace(self, **changes: Any) -> "PromptTemplate":
        """A copy with some fields changed (e.g. ``DEFAULT_TEMPLATE.replace(system=...)``)."""
        return replace(self, **changes)

    def fingerprint(self) -> str:
        """sha256 of every field: changing any text changes the cache key."""
        return hashlib.sha256(json.dumps(asdict(self), sort_keys=True).encode("utf-8")).hexdigest()

    # -- rendering ---------------------------------------------------------------------------

    def trajectory(self, rows: Sequence[dict[str, Any]], max_steps: int | None = None) -> str:
        """The numbered step lines for ``rows`` (elided after ``max_steps``) and the final line."""
        limit = self.max_future_steps if max_steps is None else max_steps
        shown = list(rows) if limit is None else list(rows)[: max(1, int(limit))]
        lines = []
        for row in shown:
            lines.append(
                self.step_line.format(
                    k=row.get("step", ""),
                    observation=_flat(row.get("observation", "")),
                    action=action_of(row),
                    reward=f"{float(row.get('reward', 0.0)):g}",
                )
            )
        hidden = len(rows) - len(shown)
        if hidden > 0:
            lines.append(f"... ({hidden} more step{'s' if hidden != 1 else ''} not shown)")
        if rows:
            lines.append(self.final_line.format(observation=_flat(rows[-1].get("next_observation", ""))))
        return "\n".join(lines)

    def fields(self, view: HindsightView, rows: Sequence[dict[str, Any]] | None = None) -> dict[str, Any]:
        """The placeholder values for ``view`` (``rows`` overrides the trajectory shown)."""
        rows = view.rows if rows is None else rows
        actions = view.actions
        return {
            "mission": view.mission,
            "instruction": view.instruction,
            "actions": ", ".join(actions) if actions else "free text",
            "step": view.step,
            "last_step": view.last_step,
            "trajectory": self.trajectory(rows),
            "outcome": outcome_text(view),
            "observation": view.observation,
            "action": view.action,
        }

    def messages(self, view: HindsightView) -> list[dict[str, str]]:
        """The chat messages for one step (``mode="per_step"``)."""
        values = self.fields(view)
        return [
            {"role": "system", "content": self.system.format(**values)},
            {"role": "user", "content": self.user.format(**values)},
        ]

    def episode_messages(self, view: HindsightView) -> list[dict[str, str]]:
        """The chat messages asking about every step from ``view.step`` to the end
        (``mode="per_episode"``; no elision: every step is shown)."""
        values = self.fields(view)
        values["trajectory"] = self.trajectory(view.rows, max_steps=len(view.rows))
        return [
            {"role": "system", "content": self.system.format(**values)},
            {"role": "user", "content": self.episode_user.format(**values)},
        ]


#: The default reflector prompt.
DEFAULT_TEMPLATE = PromptTemplate()


def _flat(text: Any) -> str:
    return "; ".join(part.strip() for part in str(text).splitlines() if part.strip()) or "(nothing)"


def outcome_text(view: HindsightView) -> str:
    """The outcome sentence: success or not, how the episode ended, length and return."""
    steps = view.last_step + 1
    plural = "s" if steps != 1 else ""
    if view.success:
        how = f"the agent reached the goal after {steps} step{plural}"
    elif view.truncated:
        how = f"the agent failed: the step limit ended the episode after {steps} step{plural}"
    elif view.terminated:
        how = f"the agent failed: the episode ended after {steps} step{plural} without reaching the goal"
    else:
        how = f"the episode stopped after {steps} step{plural} without reaching the goal"
    return f"{how} (return from step {view.step}: {view.total_return:g})."


# ---------------------------------------------------------------------------------------------
# Parsing
# ---------------------------------------------------------------------------------------------

_END_MARKERS = re.compile(r"<\|im_end\|>|<\|eot_id\|>|<\|end\|>|<\|endoftext\|>|</s>|<\|im_start\|>|<\|start_header_id\|>")
_SPECIAL = re.compile(r"<\|[^|>]{0,40}\|>|</?s>|\[/?INST\]")
_ROLE = re.compile(r"^\s*(?:assistant|reflector|system|user|model)\s*(?::|\n|$)", re.IGNORECASE)
_PREFIX = re.compile(
    r"^\s*[*_#>\-\s]*(?:feedback|reflection|answer|response)(?:\s+(?:for|on|at)\s+step\s+\d+)?\s*[*_]*\s*[:\-]\s*[*_]*\s*",
    re.IGNORECASE,
)
_NEW_TURN = re.compile(r"\n\s*(?:user|system|assistant|human)\s*:", re.IGNORECASE)
_QUOTES = {'"': '"', "'": "'", "`": "`", "\u201c": "\u201d", "\u2018": "\u2019"}


def _strip_quotes(text: str) -> str:
    while len(text) >= 2 and text[0] in _QUOTES and text[-1] == _QUOTES[text[0]]:
        inner = text[1:-1]
        if text[0] in inner or _QUOTES[text[0]] in inner:  # "'a' or 'b'": not one quoted span
            break
        text = inner.strip()
    return text


def cut_feedback(text: str, max_chars: int) -> str:
    """``text`` cut to at most ``max_chars`` characters at its last sentence end (or word
    boundary, then ``"..."``): the feedback that goes into a prompt, whatever the reflector."""
    if len(text) <= max_chars:
        return text
    head = text[:max_chars]
    ends = [m.end() for m in re.finditer(r"[.!?](?=\s|$)", head)]
    if ends and ends[-1] >= max_chars // 2:
        return head[: ends[-1]].strip()
    space = head.rfind(" ")
    return (head[:space] if space > max_chars // 2 else head).rstrip(" ,;:") + "..."


def _is_garbage(text: str) -> bool:
    words = re.findall(r"[A-Za-z]{2,}", text)
    if len(words) < 2:
        return True
    visible = [c for c in text if not c.isspace()]
    letters = sum(c.isalpha() for c in visible)
    return letters < 0.5 * len(visible)


def parse_feedback(text: str | None, max_chars: int = DEFAULT_MAX_FEEDBACK_CHARS) -> str | None:
    """Turn a model's answer into feedback text, or ``None`` when nothing usable is left.

    In order: cut at the first end-of-turn marker or at the start of a new chat turn
    (``<|im_end|>``, ``<|eot_id|>``, ``</s>``, ``\\nuser:`` ...); drop remaining special tokens;
    strip leading role tags (``assistant``), ``Feedback:`` / ``Reflection:`` / ``Answer:``
    prefixes (with markdown emphasis) and one pair of surrounding quotes; drop control characters
    and undecodable bytes (U+FFFD) and markdown bold markers; collapse whitespace; cut
    to ``max_chars`` at the last sentence end (or word boundary, then ``"..."``). The result is
    ``None`` when it is empty or garbage: fewer than two words of two or more letters, or fewer
    than half of its visible characters letters.
    """
    if not text:
        return None
    text = str(text)
    marker = _END_MARKERS.search(text)
    if marker is not None and marker.start() > 0 and text[: marker.start()].strip():
        text = text[: marker.start()]
    elif marker is not None:  # the answer opens with a marker (e.g. a role header): drop it
        text = _SPECIAL.sub(" ", text)
    text = _SPECIAL.sub(" ", text)
    turn = _NEW_TURN.search(text)
    if turn is not None and text[: turn.start()].strip():
        text = text[: turn.start()]
    text = text.strip()
    for _ in range(4):
        before = text
        text = _ROLE.sub("", text, count=1).strip()
        text = _PREFIX.sub("", text, count=1).strip()
        text = text.strip("*_").strip()
        text = _strip_quotes(text)
        if text == before:
            break
    text = "".join(c for c in text if c.isprintable() or c.isspace()).replace("\ufffd", "")
    text = text.replace("**", "").replace("__", "")
    text = " ".join(text.split())
    if not text or _is_garbage(text):
        return None
    return cut_feedback(text, max_chars)


_STEP_LINE = re.compile(r"^\s*[*_#\-\s]*step\s+(\d+)\s*[*_]*\s*[:.)\-]\s*(.*)$", re.IGNORECASE)


def parse_episode_feedback(text: str | None, max_chars: int = DEFAULT_MAX_FEEDBACK_CHARS) -> dict[int, str]:
    """Parse a ``mode="per_episode"`` answer: ``{step: feedback}`` from its ``Step k: ...`` lines
    (each line's text through :func:`parse_feedback`; a step's continuation lines are joined;
    unparseable steps are left out)."""
    if not text:
        return {}
    marker = _END_MARKERS.search(text)
    if marker is not None and marker.start() > 0:
        text = text[: marker.start()]
    found: dict[int, list[str]] = {}
    current = None
    for line in str(text).splitlines():
        match = _STEP_LINE.match(line)
        if match:
            current = int(match.group(1))
            found.setdefault(current, []).append(match.group(2))
        elif current is not None and line.strip():
            found[current].append(line.strip())
    out = {}
    for step, parts in found.items():
        feedback = parse_feedback(" ".join(parts), max_chars=max_chars)
        if feedback is not None:
            out[step] = feedback
    return out


# ---------------------------------------------------------------------------------------------
# Shared base of the LLM reflectors
# ---------------------------------------------------------------------------------------------

_MODES = ("per_step", "per_episode")


class PromptedReflector(Reflector):
    """Base of the LLM reflectors: builds prompts from a :class:`PromptTemplate`, sends them
    through :meth:`complete` (implemented by the backend) and parses the answers.

    Args:
        prompt_template: the prompt (:data:`DEFAULT_TEMPLATE`).
        mode: ``"per_step"`` (one prompt per step, hindsight from that step on; the paper's way)
            or ``"per_episode"`` (one prompt per episode asking for a ``Step k: ...`` line per step:
            far fewer calls, longer answers). In ``per_episode`` mode the prompt starts at the
            earliest step of the episode still to reflect on, and every step's cache key is its
            own hindsight prompt.
        max_feedback_chars: :func:`parse_feedback`'s length cut.
    """

    def __init__(
        self,
        prompt_template: PromptTemplate = DEFAULT_TEMPLATE,
        mode: str = "per_step",
        max_feedback_chars: int = DEFAULT_MAX_FEEDBACK_CHARS,
    ):
        if mode not in _MODES:
            raise ValueError(f"mode must be one of {_MODES}, got {mode!r}")
        if not isinstance(prompt_template, PromptTemplate):
            raise TypeError("prompt_template must be a PromptTemplate (use DEFAULT_TEMPLATE.replace(...))")
        self.prompt_template = prompt_template
        self.mode = mode
        self.max_feedback_chars = int(max_feedback_chars)

    def config(self) -> dict[str, Any]:
        """The settings that define the answers (part of :meth:`fingerprint`)."""
        return {
            "name": self.name,
            "mode": self.mode,
            "template": self.prompt_template.fingerprint(),
            "max_feedback_chars": self.max_feedback_chars,
        }

    def fingerprint(self) -> str:
        """JSON of :meth:`config` (the prompt template enters as its sha256)."""
        return json.dumps(self.config(), sort_keys=True, default=str)

    def step_input(self, view: HindsightView) -> str:
        """The chat messages of the step (its own hindsight prompt), as JSON."""
        messages = self.prompt_template.messages(view) if self.mode == "per_step" else self.prompt_template.episode_messages(view)
        return json.dumps(messages, ensure_ascii=False)

    def build_requests(self, views: list[HindsightView]) -> list[tuple[list[dict[str, str]], list[int]]]:
        """``(messages, view indices)`` per model call: one per view in ``per_step`` mode, one per
        episode (its earliest view) in ``per_episode`` mode."""
        if self.mode == "per_step":
            return [(self.prompt_template.messages(view), [i]) for i, view in enumerate(views)]
        groups: dict[str, list[int]] = {}
        for i, view in enumerate(views):
            groups.setdefault(view.episode_id, []).append(i)
        requests = []
        for indices in groups.values():
            first = min(indices, key=lambda i: views[i].step)
            requests.append((self.prompt_template.episode_messages(views[first]), indices))
        return requests

    def complete(
        self, requests: list[list[dict[str, str]]], sample: int = 0, max_tokens: list[int] | None = None
    ) -> list[tuple[str | None, str | None]]:
        """Answer each chat: ``(raw text or None, error or None)`` per request (backend hook)."""
        raise NotImplementedError

    def tokens_for(self, num_steps: int, per_step: int) -> int:
        """Answer budget of one request covering ``num_steps`` steps."""
        if self.mode == "per_step":
            return per_step
        return min(per_step * max(1, num_steps), 4096)

    def reflect_views(self, views: list[HindsightView], sample: int = 0) -> list[Reflection]:
        """Build the prompts, :meth:`complete` them, parse the answers (raw kept, errors passed on)."""
        requests = self.build_requests(views)
        budgets = [self.tokens_for(len(indices), self._per_step_tokens()) for _, indices in requests]
        answers = self.complete([messages for messages, _ in requests], sample=sample, max_tokens=budgets)
        out: list[Reflection | None] = [None] * len(views)
        for (messages, indices), (raw, error) in zip(requests, answers):
            if self.mode == "per_step":
                feedback = None if error is not None else parse_feedback(raw, self.max_feedback_chars)
                out[indices[0]] = Reflection(feedback=feedback, raw=raw, error=error)
                continue
            parsed = {} if error is not None else parse_episode_feedback(raw, self.max_feedback_chars)
            for i in indices:
                out[i] = Reflection(feedback=parsed.get(views[i].step), raw=raw, error=error)
        return out  # type: ignore[return-value]

    def _per_step_tokens(self) -> int:
        return 64
