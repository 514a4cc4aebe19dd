"""The reflector prompt (shared by :class:`HFReflector` and :class:`OpenAIReflector`) and the
parser of its answers.

:data:`DEFAULT_TEMPLATE` follows the paper's reflector prompt in spirit: a system message saying
what a reflector does, and a user message with the mission, the trajectory from step ``t`` on as
numbered ``Step k: observation / action / reward`` lines, the outcome, and the request for concise
feedback on what the agent should do at step ``t``. Every part is an editable format string of
:class:`PromptTemplate`; :func:`parse_feedback` turns a model's answer into feedback text.

:data:`HINDSIGHT_TEMPLATE` is the same contract as
:class:`~ricol_trl.reflectors.BabyAITrajectoryReflector`: the whole trajectory text (mission, every
step's observation, action and reward, the outcome; never the hidden state) and a request to name
the best action of the action set for every step (``mode="per_episode"``: one ``Step k: <action>``
line per step); :func:`parse_action` / :func:`parse_episode_actions` read the named action, and the
feedback is the trajectory reflector's own ``"'go forward' is the best action here."``.
"""

from __future__ import annotations

import hashlib
import json
import re
from dataclasses import asdict, dataclass, replace
from typing import Any, Sequence

from .base import HindsightView, Reflection, Reflector, action_of
from .trajectory import BabyAITrajectoryReflector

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
    "HINDSIGHT_TEMPLATE",
    "HINDSIGHT_SYSTEM",
    "HINDSIGHT_USER",
    "HINDSIGHT_EPISODE_USER",
    "ANSWERS",
    "parse_feedback",
    "parse_episode_feedback",
    "parse_action",
    "parse_episode_actions",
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

# what every prompt shows before its request: from step t on (per step), or the whole episode
_FROM_STEP = """\
The agent's goal: {mission}
Actions: {actions}

What happened from step {step} to the end of the episode:
{trajectory}

Outcome: {outcome}

"""
_WHOLE_EPISODE = """\
The agent's goal: {mission}
Actions: {actions}

The episode, step by step:
{trajectory}

Outcome: {outcome}

"""

DEFAULT_USER = _FROM_STEP + """\
Analyse the trajectory from step {step} on. At step {step} the agent saw:
{observation}
and chose "{action}". In one or two sentences, give concise feedback on what the agent should do \
in the situation of step {step}: name the best action and say why. Answer with the feedback only."""

DEFAULT_EPISODE_USER = _WHOLE_EPISODE + """\
Analyse the episode. For every step from {step} to {last_step}, give concise feedback on what the \
agent should do in that situation: name the best action and say why. Write exactly one line per \
step, in the form "Step k: <feedback>", and nothing else."""

DEFAULT_STEP_LINE = "Step {k}: observation: {observation} / action: {action} / reward: {reward}"

HINDSIGHT_SYSTEM = (
    "You are the Reflector of a learning agent that plays a text game. After an episode is over, "
    "you look back at it: what the agent saw at each step, what it did, the rewards it got and how "
    "the episode ended. With this hindsight -- including what the agent only saw later, such as "
    "where the goal turned out to be -- you judge the steps you are asked about: which action was "
    "best in the situation of each. Name an action only where the episode shows it; do not guess."
)

HINDSIGHT_USER = _FROM_STEP + """\
Look back over the episode from step {step} on, including what the agent saw only later. At step \
{step} the agent chose "{action}". Which action was best in the situation of step {step}? Answer \
with one action of the list ({actions}) and nothing else, or "unknown" if the episode does not \
show it."""

HINDSIGHT_EPISODE_USER = _WHOLE_EPISODE + """\
Look back over the whole episode, including what the agent saw only later. For every step from \
{step} to {last_step}, name the best action in the situation of that step: one action of the list \
({actions}). Write exactly one line per step, in the form "Step k: <action>", and nothing else; \
write "Step k: unknown" for a step the episode does not let you judge."""

#: What a template asks for: ``"feedback"`` (free-text feedback, read by :func:`parse_feedback`)
#: or ``"action"`` (one action of the action set, read by :func:`parse_action`).
ANSWERS = ("feedback", "action")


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
        answer: what the user messages ask for, hence how answers are read: ``"feedback"``
            (free text through :func:`parse_feedback`) or ``"action"`` (one action of the action
            set through :func:`parse_action`, turned into the feedback
            ``"'<action>' is the best action here."``).
    """

    system: str = DEFAULT_SYSTEM
    user: str = DEFAULT_USER
    episode_user: str = DEFAULT_EPISODE_USER
    step_line: str = DEFAULT_STEP_LINE
    max_future_steps: int | None = DEFAULT_MAX_FUTURE_STEPS
    final_line: str = "Final observation: {observation}"
    answer: str = "feedback"

    def __post_init__(self):
        if self.answer not in ANSWERS:
            raise ValueError(f"answer must be one of {ANSWERS}, got {self.answer!r}")

    def replace(self, **changes: Any) -> "PromptTemplate":
        """A copy with some fields changed (e.g. ``DEFAULT_TEMPLATE.replace(system=...)``)."""
        return replace(self, **changes)

    def fingerprint(self) -> str:
        """sha256 of every field: changing any text changes the cache key."""
        fields = asdict(self)
        if fields["answer"] == "feedback":
            # the free-text templates predate the field: leaving it out keeps their cache keys
            # (answers already paid for) valid
            del fields["answer"]
        return hashlib.sha256(json.dumps(fields, sort_keys=True).encode("utf-8")).hexdigest()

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

#: The trajectory-only hindsight prompt: the whole trajectory text (no elision), answered with one
#: action of the action set per step (use it with ``mode="per_episode"``: one call per episode).
HINDSIGHT_TEMPLATE = PromptTemplate(system=HINDSIGHT_SYSTEM, user=HINDSIGHT_USER,
                                    episode_user=HINDSIGHT_EPISODE_USER, max_future_steps=None, answer="action")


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


def _clean(text: str) -> str:
    """The answer without chat markup, role tags, ``Feedback:`` prefixes, surrounding quotes,
    control characters and repeated whitespace (the cleaning of :func:`parse_feedback`)."""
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
    return " ".join(text.split())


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
    text = _clean(str(text))
    if not text or _is_garbage(text):
        return None
    return cut_feedback(text, max_chars)


# "the best action is", "Action:", "you should" before the action's name
_LEAD_IN = re.compile(
    r"^(?:(?:the\s+)?(?:(?:best|right|correct|next)\s+)*(?:action|move)(?:\s+(?:is|was|here))*\s*[:\-]?"
    r"|(?:(?:the\s+agent|you|it)\s+)?should(?:\s+have)?)\s*",
    re.IGNORECASE,
)
_LEADING = "'\"`\u201c\u2018*_ "   # quotes and emphasis before an action's name
_ALTERNATIVE = re.compile(r"^[\W_]*(?:or|and/or)\b|^\s*/", re.IGNORECASE)


def parse_action(text: str | None, actions: Sequence[str]) -> str | None:
    """The action of ``actions`` an answer names, or ``None``.

    The answer is cleaned as by :func:`parse_feedback` and lower-cased; leading quotes and
    emphasis and a lead-in (``"The best action is"``, ``"Action:"``, ``"You should"``) are
    dropped; what is left must begin with the whole name of an action (``"turn left"``, not
    ``"turn lefts"``) not followed by ``"or"``. The action is returned as ``actions`` spells it.
    Everything else gives ``None``: ``"unknown"``, a refusal, prose that opens otherwise (``"Do
    not go forward"``), an answer cut inside the action's name, a choice between two actions.
    """
    if not text or not actions:
        return None
    body = _clean(str(text)).lower()
    for _ in range(2):
        body = _LEAD_IN.sub("", body.lstrip(_LEADING), count=1).lstrip(_LEADING)
    for action in sorted(actions, key=len, reverse=True):   # the longest name first: no prefix wins
        name = str(action).lower()
        if body.startswith(name) and not body[len(name) : len(name) + 1].isalnum():
            return None if _ALTERNATIVE.match(body[len(name) :]) else str(action)
    return None


# "Step 3: ...", "**Step 3.** ...", "- step 3 - ...", "3) ...", "Steps 3-5: ..."
_STEP_START = re.compile(
    r"^[\s*_#>\[\-]*(?:steps?\s*#?\s*)?(\d+)(?:\s*(?:-|\u2013|to|through)\s*(\d+))?\s*[*_\]]*\s*"
    r"[:.)\-\u2013\u2014]\s*(.*)$",
    re.IGNORECASE,
)
# a step line of the prompt copied back ("observation: ... / action: ..."), not an answer about it
_ECHO = re.compile(r"\bobservation\s*:.*\baction\s*:", re.IGNORECASE)
_MAX_RANGE = 64


def _step_answers(text: str) -> dict[int, list[str]]:
    """The text of each numbered step's answer, once per time the step is answered."""
    marker = _END_MARKERS.search(text)
    if marker is not None and marker.start() > 0:
        text = text[: marker.start()]
    found: dict[int, list[list[str]]] = {}
    current: list[str] | None = None   # the lines of the answer being read (shared by a range's steps)
    for line in text.splitlines():
        match = _STEP_START.match(line)
        if match:
            first = int(match.group(1))
            last = int(match.group(2)) if match.group(2) else first
            current = [match.group(3)]
            for step in range(first, last + 1) if 0 <= last - first < _MAX_RANGE else ():
                found.setdefault(step, []).append(current)
        elif not line.strip():
            current = None   # a blank line ends the answer: prose after the list is no step's
        elif current is not None:
            current.append(line.strip())
    return {step: [" ".join(lines) for lines in answers] for step, answers in found.items()}


def _per_step(text: str | None, read, steps: Sequence[int] | None) -> dict[int, Any]:
    """``{step: read(its answer)}`` for the steps answered once, or several times alike."""
    answers = _step_answers(str(text)) if text else {}
    if steps is not None and answers:
        asked = set(steps)
        if min(asked) not in answers and any(step not in asked for step in answers):
            # a numbering that skips the first step asked and runs past the others is shifted
            # ("Step 1" written for step 0): each of its lines would land on a wrong step
            return {}
        answers = {step: texts for step, texts in answers.items() if step in asked}
    out = {}
    for step, texts in answers.items():
        values = {None if _ECHO.search(t) else read(t) for t in texts}
        if len(values) == 1 and None not in values:   # answered twice differently: neither is trusted
            out[step] = values.pop()
    return out


def parse_episode_feedback(
    text: str | None, max_chars: int = DEFAULT_MAX_FEEDBACK_CHARS, steps: Sequence[int] | None = None
) -> dict[int, str]:
    """Parse a ``mode="per_episode"`` answer: ``{step: feedback}`` from its numbered lines.

    A step's answer starts at a line ``Step k: ...`` (also ``**Step k.**``, ``- step k -``,
    ``k.``, ``k)``, ``Steps k-m:`` for a range) and runs on over the following lines up to the
    next numbered or blank line; text after an end-of-turn marker is ignored. Each answer goes
    through :func:`parse_feedback`. Left out: steps whose answer is unparseable or a copy of the
    prompt's step line, steps answered twice differently, and with ``steps`` (the step numbers
    asked about) every step outside it -- and everything when the numbering skips the first step
    asked and runs past the others (shifted by one: each line would name a wrong step).
    """
    return _per_step(text, lambda t: parse_feedback(t, max_chars=max_chars), steps)


def parse_episode_actions(text: str | None, actions: Sequence[str], steps: Sequence[int] | None = None) -> dict[int, str]:
    """Parse a ``mode="per_episode"`` answer of :data:`HINDSIGHT_TEMPLATE`: ``{step: action}``,
    each step's answer read by :func:`parse_action`; the numbered lines, ranges and what is left
    out as in :func:`parse_episode_feedback`."""
    return _per_step(text, lambda t: parse_action(t, actions), steps)


# ---------------------------------------------------------------------------------------------
# Shared base of the LLM reflectors
# ---------------------------------------------------------------------------------------------

_MODES = ("per_step", "per_episode")
_ACTION_WORDING = BabyAITrajectoryReflector()


class PromptedReflector(Reflector):
    """Base of the LLM reflectors: builds prompts from a :class:`PromptTemplate`, sends them
    through :meth:`complete` (implemented by the backend) and parses the answers.

    Args:
        prompt_template: the prompt (:data:`DEFAULT_TEMPLATE`: free-text feedback;
            :data:`HINDSIGHT_TEMPLATE`: the best action of every step, from the whole trajectory).
        mode: ``"per_step"`` (one prompt per step, hindsight from that step on; the paper's way)
            or ``"per_episode"`` (one prompt per episode asking for a ``Step k: ...`` line per step:
            far fewer calls, longer answers). In ``per_episode`` mode the prompt starts at the
            earliest step of the episode still to reflect on, and every step's cache key is its
            own hindsight prompt.
        max_feedback_chars: :func:`parse_feedback`'s length cut.

    With a template whose ``answer`` is ``"action"`` a step's reflection is the action named for
    it (:func:`parse_action`; in ``per_episode`` mode :func:`parse_episode_actions`) as
    ``recommended_action``, and its feedback is
    :class:`~ricol_trl.reflectors.BabyAITrajectoryReflector`'s phrasing of it (``"'go forward' is
    the best action here."``, after an invalid answer prefixed ``"Your answer 'xyz' was not a
    valid action, so 'go forward' was played."``); a step named no action, or none of the action
    set, gets no feedback. Such a template needs an action set: a view without one raises
    ``ValueError``.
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
        episode in ``per_episode`` mode (its views in step order; the prompt is the earliest's)."""
        if self.mode == "per_step":
            return [(self.prompt_template.messages(view), [i]) for i, view in enumerate(views)]
        groups: dict[str, list[int]] = {}
        for i, view in enumerate(views):
            groups.setdefault(view.episode_id, []).append(i)
        requests = []
        for indices in groups.values():
            indices = sorted(indices, key=lambda i: views[i].step)
            requests.append((self.prompt_template.episode_messages(views[indices[0]]), indices))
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
        by_action = self.prompt_template.answer == "action"
        if by_action:
            bare = next((view for view in views if not view.actions), None)
            if bare is not None:
                raise ValueError(f"the prompt asks for one action of the action set, but {bare.env_id or 'this'} "
                                 f"episode {bare.episode_id!r} has none: use a free-text template (DEFAULT_TEMPLATE)")
        requests = self.build_requests(views)
        budgets = [self.tokens_for(len(indices), self._per_step_tokens()) for _, indices in requests]
        answers = self.complete([messages for messages, _ in requests], sample=sample, max_tokens=budgets)
        out: list[Reflection | None] = [None] * len(views)
        for (messages, indices), (raw, error) in zip(requests, answers):
            first = views[indices[0]]   # the view the prompt was built from
            if error is not None:
                parsed = {}
            elif self.mode == "per_step":
                parsed = {first.step: parse_action(raw, first.actions) if by_action
                          else parse_feedback(raw, self.max_feedback_chars)}
            else:
                asked = range(first.step, first.last_step + 1)
                parsed = (parse_episode_actions(raw, first.actions, asked) if by_action
                          else parse_episode_feedback(raw, self.max_feedback_chars, asked))
            for i in indices:
                answer = parsed.get(views[i].step)
                if by_action and answer is not None:
                    # worded as the trajectory reflector words its labels: the trainer learns
                    # from the same text whichever of the two labelled the step
                    out[i] = Reflection(feedback=_ACTION_WORDING.feedback_for(views[i].row, answer), raw=raw,
                                        error=error, recommended_action=answer)
                else:
                    out[i] = Reflection(feedback=answer, raw=raw, error=error)
        return out  # type: ignore[return-value]

    def _per_step_tokens(self) -> int:
        return 64
