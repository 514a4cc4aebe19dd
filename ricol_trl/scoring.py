"""Action-set scoring: log pi(a | x) of every action of a finite set, for a batch of prompts.

This is the hot path of RICL: every visited state is scored twice (without and with feedback).
:class:`ActionScorer` makes a batch of states cost about one forward pass over the tokens that are
new to it:

* the **shared prefix** of the batch's prompts (the instruction, identical for every step of an
  episode and usually of a whole task) is run once and its KV cache is kept (LRU, keyed by its
  tokens and by the model's weights, so it is recomputed after an optimizer step);
* each state's remaining prompt tokens and its K action continuations are **packed into one
  sequence** under a 4D attention mask: prompt tokens are causal, every continuation sees the
  whole prompt and its own earlier tokens but not the other continuations, and continuation
  positions restart right after the prompt (so each continuation is scored exactly as if it
  followed the prompt alone);
* states are batched (padded rows), and the vocabulary projection runs only at the positions that
  predict continuation tokens.

``method="naive"`` (K padded full sequences per state) and ``method="cache_copy"`` (prompt once,
its cache copied to the K continuations) compute the same numbers and exist for tests and the
benchmark.

:func:`preferred_precision` says what ``precision="auto"`` means on this hardware (``bf16`` where it
runs natively); ``$RICOL_TRL_PRECISION`` forces it for the whole process.

An action's score is the sum of its tokens' log-probabilities, the tokens being the action text
followed by the chat template's end-of-turn token (``include_end=True``), so "pick up" is scored as
a complete answer rather than as the prefix of a longer one. ``logprobs`` are these sums
renormalised over the action set (a distribution over the K actions).
"""

from __future__ import annotations

import contextlib
import functools
import hashlib
import inspect
import math
import os
import struct
from array import array
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple, Sequence

import torch

from .synced import forwards_synced, local_tensor

__all__ = [
    "ActionScores", "ActionScorer", "encode_prompt", "encode_left_padded", "completion_suffix", "SCORING_METHODS",
    "pack_continuations", "pack_states", "PackedStates", "FOLD_TOKENS", "attention_mask_for", "common_prefix_length",
    "expanded_cache", "unusable_scores",
    "cache_argument", "output_cache", "token_logprobs", "conversation_cache", "CONVERSATION_CACHES",
    "uniform_logprobs", "preferred_precision", "PRECISION_ENV", "ScoreMemo", "FunctionFingerprint",
]

SCORING_METHODS = ("packed", "cache_copy", "naive")
_MARK = "\u2063ACTION\u2063"


@dataclass
class ActionScores:
    """Scores of a batch of B states over their action sets.

    Attributes:
        logprobs: ``[B, K]`` log pi(a|x) renormalised over each state's action set (``-inf`` pads
            states with fewer than K actions).
        sequence_logprobs: ``[B, K]`` unnormalised sums of the action tokens' log-probs.
        token_logprobs: ``token_logprobs[b][k]`` is a 1-D tensor, the log-prob of each token of
            action k at state b (action text then end-of-turn token).
        completion_ids: ``completion_ids[b][k]``, the token ids that were scored for action k.
        actions: the action set of each state.
        token_logits: only with ``return_logits=True``: ``token_logits[b][k]`` is a
            ``[n_tokens, vocab]`` tensor of temperature-scaled logits predicting each token.
    """

    logprobs: torch.Tensor
    sequence_logprobs: torch.Tensor
    token_logprobs: list[list[torch.Tensor]]
    completion_ids: list[list[list[int]]]
    actions: list[list[str]]
    token_logits: list[list[torch.Tensor]] | None = None

    @property
    def probs(self) -> torch.Tensor:
        """``[B, K]`` probabilities over each action set."""
        return self.logprobs.exp()

    def rows(self, start: int, stop: int) -> "ActionScores":
        """The scores of states ``start`` to ``stop - 1`` (of one call that scored several lists
        of prompts together)."""
        part = slice(start, stop)
        return ActionScores(self.logprobs[part], self.sequence_logprobs[part], self.token_logprobs[part],
                            self.completion_ids[part], self.actions[part],
                            self.token_logits[part] if self.token_logits is not None else None)


def token_logprobs(logits: torch.Tensor, targets: torch.Tensor) -> torch.Tensor:
    """``log softmax(logits)[..., target]``: the log-probability of each target token, ``logits
    [..., V]`` and ``targets [...]`` (the log-softmax-and-gather of every scoring path and loss).

    TRL's ``selective_log_softmax`` computes the same; importing ``trl.trainer.utils`` costs a
    ``ricol-trl`` process more than twice its start-up time on a 2-core CPU, so this one line is
    kept here."""
    return torch.log_softmax(logits, dim=-1).gather(-1, targets[..., None]).squeeze(-1)


def unusable_scores(logprobs: torch.Tensor) -> bool:
    """Whether log-probabilities over an action set cannot be used (a NaN, or no finite entry):
    what a broken forward (e.g. an overflow in low precision) leaves."""
    return bool(torch.isnan(logprobs).any()) or not bool(torch.isfinite(logprobs).any())


def uniform_logprobs(num_actions: int) -> torch.Tensor:
    """log(1/K) for each of K actions: the uniform policy (the fallback for unusable scores)."""
    return torch.full((num_actions,), -math.log(num_actions))


def encode_prompt(tokenizer, prompt: Sequence[dict] | str | Sequence[int]) -> list[int]:
    """Token ids of a prompt: chat messages (rendered with the chat template and its generation
    prompt), an already rendered string, or ids (returned as a list)."""
    if isinstance(prompt, str):
        return tokenizer(prompt, add_special_tokens=False)["input_ids"]
    prompt = list(prompt)
    if prompt and isinstance(prompt[0], dict):
        if not getattr(tokenizer, "chat_template", None):
            raise ValueError(
                "the tokenizer has no chat template; set tokenizer.chat_template "
                "(ricol_trl.models.CHATML_TEMPLATE is a ready ChatML one) or pass rendered strings"
            )
        text = tokenizer.apply_chat_template(prompt, tokenize=False, add_generation_prompt=True)
        return tokenizer(text, add_special_tokens=False)["input_ids"]
    return [int(t) for t in prompt]


def encode_left_padded(tokenizer, texts: Sequence[str]) -> dict[str, torch.Tensor]:
    """Tokenise rendered prompts as one left-padded batch (what ``generate`` needs), leaving the
    tokenizer's own ``padding_side`` as it was."""
    side = tokenizer.padding_side
    tokenizer.padding_side = "left"
    try:
        return dict(tokenizer(list(texts), return_tensors="pt", padding=True, add_special_tokens=False))
    finally:
        tokenizer.padding_side = side


def completion_suffix(tokenizer) -> str:
    """The text the chat template puts after an assistant answer, cut after the EOS token
    (``"<|im_end|>"`` for ChatML). Empty when the tokenizer has no chat template."""
    if not getattr(tokenizer, "chat_template", None):
        return tokenizer.eos_token or ""
    messages = [{"role": "user", "content": "x"}, {"role": "assistant", "content": _MARK}]
    text = tokenizer.apply_chat_template(messages, tokenize=False)
    suffix = text.split(_MARK, 1)[1] if _MARK in text else (tokenizer.eos_token or "")
    eos = tokenizer.eos_token
    if eos and eos in suffix:
        suffix = suffix[: suffix.index(eos) + len(eos)]
    return suffix


#: The row budget of a folded update (``RICOLConfig.update_fold_tokens``' value where the update runs
#: in fp32): a micro-batch's states share a row while it holds at most this many tokens after the
#: shared prefix. The scorer does not fold by default (``ActionScorer(fold_tokens=0)``): folded
#: no-grad scoring measured about 2x slower on a CPU (docs/scoring.md, "Folded rows").
FOLD_TOKENS = 1024


class PackedStates(NamedTuple):
    """Rows of packed states (:func:`pack_states`): ``input_ids``, ``positions`` ``[R, L]``,
    ``allowed`` ``[R, L, offset + L]`` (bool), and per state ``b``: ``row_of[b]`` (its row),
    ``targets[b][k]`` (continuation k's token ids) and ``predictors[b][k]`` (the positions in that
    row whose logits predict them)."""

    input_ids: torch.Tensor
    positions: torch.Tensor
    allowed: torch.Tensor
    predictors: list
    targets: list
    row_of: list


def pack_states(prompt_tails: Sequence[Sequence[int]], completions: Sequence[Sequence[Sequence[int]]],
                offset: int = 0, fold_tokens: int = 0, groups: Sequence[Sequence[int]] | None = None) -> PackedStates:
    """Pack each prompt with all of its continuations, for one forward under a 4D attention mask.

    State b is the segment ``prompt_tails[b] + c_1 + ... + c_K``; continuation k sees the prompt
    (and the ``offset`` tokens of a shared prefix held in a KV cache before it) and itself,
    causally, but no other continuation, and its position ids restart where the prompt ends, so
    every continuation is scored exactly as if it followed the prompt alone. This is how one
    forward (and, in training, one backward) covers all K actions of a state.

    ``groups`` (lists of state indices, each state in one; default: each state alone) puts the
    states of a group in one segment that runs their tails' common prefix -- the *trunk*, at most
    each tail but its last token -- once: the trunk, then each state's rest of its prompt and its
    continuations, each seeing the shared prefix, the trunk and its own tokens only. A prompt and
    the same prompt with feedback inserted after the observation share the observation this way
    (RICL scores both, :func:`ricol_trl.ricl.score_with_feedback`).

    ``fold_tokens=0`` gives each segment its own row (padded to the longest). ``fold_tokens > 0``
    also folds consecutive segments into one row while it holds at most that many tokens (a
    longer segment gets a row of its own): less padding, and the shared prefix's keys and values
    expanded to fewer rows, but each row's attention runs over all of it (docs/scoring.md,
    "Folded rows"). Either way the numbers are the same up to float rounding. Padding is token 0,
    and a padding query attends to itself only, so no softmax row is empty.
    """
    for tail in prompt_tails:
        if not tail:
            raise ValueError("each packed row needs at least one prompt token after the shared prefix")
    if groups is None:
        groups = [[b] for b in range(len(prompt_tails))]
    elif sorted(b for group in groups for b in group) != list(range(len(prompt_tails))):
        raise ValueError("groups must hold every state exactly once")
    targets: list = [None] * len(prompt_tails)
    predictors: list = [None] * len(prompt_tails)
    # per segment: tokens, positions, the states in it, and what its tokens see as blocks
    # (first query, last query + 1, first key, last key + 1, causal), in the segment's own positions
    segments = []
    for group in groups:
        trunk = common_prefix_length([prompt_tails[b] for b in group]) if len(group) > 1 else 0
        tokens = list(prompt_tails[group[0]][:trunk])
        positions = list(range(offset, offset + trunk))
        blocks = [(0, trunk, 0, trunk, True)]
        for b in group:
            branch = len(tokens)
            tokens += prompt_tails[b][trunk:]
            positions += range(offset + trunk, offset + len(prompt_tails[b]))
            end = len(tokens)        # the prompt's last token, end - 1, predicts each continuation's first
            blocks += [(branch, end, 0, trunk, False), (branch, end, branch, end, True)]
            targets[b], predictors[b] = [], []
            for completion in completions[b]:
                begin = len(tokens)
                tokens += completion
                positions += range(offset + len(prompt_tails[b]), offset + len(prompt_tails[b]) + len(completion))
                stop = len(tokens)
                blocks += [(begin, stop, 0, trunk, False), (begin, stop, branch, end, False), (begin, stop, begin, stop, True)]
                predictors[b].append([end - 1] + list(range(begin, stop - 1)))
                targets[b].append(list(completion))
        segments.append((tokens, positions, blocks, group))

    row_of_segment, starts, row_lengths = [], [], []
    for tokens, *_ in segments:
        if fold_tokens > 0 and row_lengths and row_lengths[-1] + len(tokens) <= fold_tokens:
            starts.append(row_lengths[-1])
            row_lengths[-1] += len(tokens)
        else:
            starts.append(0)
            row_lengths.append(len(tokens))
        row_of_segment.append(len(row_lengths) - 1)

    rows, length = len(row_lengths), max(row_lengths)
    input_ids = torch.zeros(rows, length, dtype=torch.long)
    position_ids = torch.zeros(rows, length, dtype=torch.long)
    allowed = torch.zeros(rows, length, offset + length, dtype=torch.bool)
    allowed[:, :, :offset] = True
    causal = torch.ones(length, length, dtype=torch.bool).tril()
    row_of = [0] * len(prompt_tails)
    for (tokens, positions, blocks, group), r, at in zip(segments, row_of_segment, starts):
        input_ids[r, at : at + len(tokens)] = torch.tensor(tokens)
        position_ids[r, at : at + len(tokens)] = torch.tensor(positions)
        for q0, q1, k0, k1, is_causal in blocks:
            if q1 > q0 and k1 > k0:
                block = causal[: q1 - q0, : k1 - k0] if is_causal else True
                allowed[r, at + q0 : at + q1, offset + at + k0 : offset + at + k1] = block
        for b in group:
            row_of[b] = r
            predictors[b] = [[at + p for p in preds] for preds in predictors[b]]
    for r, used in enumerate(row_lengths):
        pad = torch.arange(used, length)
        allowed[r, pad, offset + pad] = True
    return PackedStates(input_ids, position_ids, allowed, predictors, targets, row_of)


def pack_continuations(prompt_tails: Sequence[Sequence[int]], completions: Sequence[Sequence[Sequence[int]]], offset: int = 0):
    """:func:`pack_states` with one row per state: ``(input_ids [B, L], position_ids [B, L],
    allowed [B, L, offset + L] bool, predictors, targets)``, where ``predictors[b][k]`` are the
    positions of row b whose logits predict ``targets[b][k]``."""
    packed = pack_states(prompt_tails, completions, offset)
    return packed.input_ids, packed.positions, packed.allowed, packed.predictors, packed.targets


def attention_mask_for(model, allowed: torch.Tensor) -> torch.Tensor:
    """A ``[B, 1, Q, K]`` mask from a boolean ``allowed [B, Q, K]`` in the form the model's
    attention implementation takes (boolean for sdpa and flex, additive float otherwise)."""
    mask = allowed[:, None]
    if getattr(model.config, "_attn_implementation", "sdpa") not in ("sdpa", "flex_attention"):
        mask = torch.zeros(mask.shape, dtype=torch.float32).masked_fill(~mask, torch.finfo(torch.float32).min)
    return mask


def common_prefix_length(prompt_ids: Sequence[Sequence[int]]) -> int:
    """Length of the longest common prefix of a batch of prompts that leaves every prompt at least
    one token of its own (a prompt's last token predicts the first action token, so it must be
    run with the prompt's continuations, not with the shared prefix)."""
    first = prompt_ids[0]
    limit = min(map(len, prompt_ids)) - 1
    common = 0
    while common < limit and all(ids[common] == first[common] for ids in prompt_ids):
        common += 1
    return common


def expanded_cache(layers: Sequence[tuple[torch.Tensor, torch.Tensor]], batch: int):
    """A fresh ``DynamicCache`` holding one prefix's per-layer ``(keys, values)`` (batch 1) for
    ``batch`` rows.

    ``expand()`` shares memory and the cache's updates concatenate onto new tensors, so the given
    tensors are never written to: a stored prefix stays valid, and one computed with gradients
    gets them back through the expansion (summed over the rows)."""
    from transformers import DynamicCache

    cache = DynamicCache()
    for index, (keys, values) in enumerate(layers):
        cache.update(keys.expand(batch, -1, -1, -1), values.expand(batch, -1, -1, -1), index)
    return cache


#: How :class:`ActionScorer` keeps a growing conversation's KV cache (``conversation_cache=``).
CONVERSATION_CACHES = ("in_place", "copy")


@functools.cache
def _conversation_cache_type() -> type:
    """The class of :func:`conversation_cache`, defined on first use: importing transformers'
    cache module costs this module's importers about 0.9 s of start-up on a 2-core CPU."""
    from transformers.cache_utils import Cache, CacheLayerMixin

    class GrowingLayer(CacheLayerMixin):
        """One attention layer's keys and values of one conversation: ``[1, kv_heads, capacity,
        head_dim]`` buffers whose first ``length`` positions are filled.

        ``update`` writes the new keys and values at the next free positions and returns views of
        the filled part. What is held is copied only when the buffers are full, into ones twice as
        long, so a conversation of n tokens is copied O(log n) times instead of once per turn."""

        is_sliding = False

        def __init__(self, **kwargs):
            super().__init__(**kwargs)
            self.length = 0

        def lazy_initialization(self, key_states: torch.Tensor, value_states: torch.Tensor) -> None:
            self.keys = key_states.new_empty((*key_states.shape[:2], 0, key_states.shape[-1]))
            self.values = value_states.new_empty((*value_states.shape[:2], 0, value_states.shape[-1]))
            self.is_initialized = True

        def _reserve(self, needed: int) -> None:
            capacity = self.keys.shape[-2]
            if needed <= capacity:
                return
            capacity = max(needed, 2 * capacity)
            for name in ("keys", "values"):
                held = getattr(self, name)
                grown = held.new_empty((*held.shape[:2], capacity, held.shape[-1]))
                grown[:, :, : self.length] = held[:, :, : self.length]
                setattr(self, name, grown)

        def update(self, key_states: torch.Tensor, value_states: torch.Tensor, *args, **kwargs):
            if not self.is_initialized:
                self.lazy_initialization(key_states, value_states)
            end = self.length + key_states.shape[-2]
            self._reserve(end)
            self.keys[:, :, self.length : end] = key_states
            self.values[:, :, self.length : end] = value_states
            self.length = end
            return self.keys[:, :, :end], self.values[:, :, :end]

        def get_seq_length(self) -> int:
            return self.length

        def get_mask_sizes(self, query_length: int) -> tuple[int, int]:
            return self.length + query_length, 0

        def get_max_length(self) -> int:
            return -1

    class ConversationCache(Cache):
        """The KV cache of one kept conversation, one :class:`GrowingLayer` per attention layer
        (added as a forward first reaches it). :meth:`truncate` marks only a prefix as held, so
        the next forward writes over the rest (the positions a turn's action continuations used)."""

        def __init__(self):
            super().__init__(layer_class_to_replicate=GrowingLayer)

        @property
        def length(self) -> int:
            """Positions held (those of the conversation's tokens so far)."""
            return self.layers[0].length if self.layers else 0

        def truncate(self, length: int) -> None:
            """Hold only the first ``length`` positions of every layer."""
            if length > self.length:
                raise ValueError(f"cannot hold {length} positions of {self.length}")
            for layer in self.layers:
                layer.length = length

    return ConversationCache


def conversation_cache(prefix: Sequence[tuple[torch.Tensor, torch.Tensor]] | None = None):
    """A cache that a conversation's forwards write in place (a ``transformers`` ``Cache``; batch
    1), holding a copy of ``prefix``'s per-layer ``(keys, values)`` to start from, if given.

    Its ``update`` returns views of its buffers: use it under ``torch.no_grad()``, as a forward
    that writes into it overwrites what an earlier graph would need."""
    cache = _conversation_cache_type()()
    for index, (keys, values) in enumerate(prefix or ()):
        cache.update(keys, values, index)
    return cache


def cache_argument(model) -> str:
    """transformers >= 5.x names the KV-cache argument ``cache`` (``past_key_values`` before).

    Looked up on the wrapped model, as DDP's and PEFT's ``forward`` only take ``**kwargs``."""
    model = model.module if hasattr(model, "module") else model
    model = model.get_base_model() if hasattr(model, "get_base_model") else model
    parameters = inspect.signature(model.forward).parameters
    return "cache" if "cache" in parameters else "past_key_values"


def output_cache(output):
    """The KV cache a forward with ``use_cache=True`` returned (``cache`` in transformers >= 5)."""
    return getattr(output, "cache", None) or getattr(output, "past_key_values", None)


def _decoder_and_head(model):
    """The transformer body and the vocabulary projection of a causal LM (PEFT-wrapped or not);
    ``(None, None)`` when its forwards must be calls of the whole model (sharded or synchronised,
    :func:`ricol_trl.synced.forwards_synced`)."""
    if forwards_synced(model):
        return None, None
    base = model.get_base_model() if hasattr(model, "get_base_model") else model
    decoder = base.get_decoder() if hasattr(base, "get_decoder") else None
    head = base.get_output_embeddings() if hasattr(base, "get_output_embeddings") else None
    if decoder is None or head is None or decoder is base:
        return None, None
    return decoder, head


@contextlib.contextmanager
def _own_forward(model):
    """Inside, ``model.forward`` is the model's own again where accelerate's mixed precision
    replaced it by an autocast wrapper (``Accelerator.prepare`` keeps the original as
    ``_original_forward``); restored after. The module's hooks run either way."""
    wrapped, original = model.__dict__.get("forward"), model.__dict__.get("_original_forward")
    if wrapped is None or original is None:
        yield
        return
    model.forward = original
    try:
        yield
    finally:
        model.forward = wrapped


#: Forces what every ``"auto"`` precision resolves to in this process: ``fp32``, ``bf16`` or ``auto``.
PRECISION_ENV = "RICOL_TRL_PRECISION"
PRECISIONS = ("fp32", "bf16")


def _cpu_flags() -> set[str]:
    try:
        with open("/proc/cpuinfo") as handle:
            for line in handle:
                if line.startswith("flags"):
                    return set(line.split(":", 1)[1].split())
    except OSError:
        pass
    return set()


def preferred_precision(device: str | torch.device | None = None) -> str:
    """The precision an ``"auto"`` setting resolves to: ``"bf16"`` where bf16 matrix products run
    natively, else ``"fp32"`` -- unless ``$RICOL_TRL_PRECISION`` forces one.

    ``RICOL_TRL_PRECISION=fp32`` or ``=bf16`` makes every ``"auto"`` in the process (the trainer's
    ``scoring_precision``, ``ActionScorer(precision="auto")``, ``ricol-trl eval --precision auto``)
    resolve to that value, whatever the hardware; unset, empty or ``auto`` leaves the choice to the
    hardware. Any other value raises ``ValueError``.

    By hardware: a CUDA device with bf16 support, or a CPU with AVX512-BF16 or AMX-BF16 (read from
    ``/proc/cpuinfo``), gets ``"bf16"``. Any other CPU gets ``"fp32"``: there bf16 is emulated,
    several times slower than fp32.
    """
    forced = os.environ.get(PRECISION_ENV, "").strip().lower()
    if forced in PRECISIONS:
        return forced
    if forced not in ("", "auto"):
        raise ValueError(f"${PRECISION_ENV} must be 'fp32', 'bf16' or 'auto' (or unset), got "
                         f"{os.environ[PRECISION_ENV]!r}")
    if device is None:
        device = torch.device("cuda" if torch.cuda.is_available() else "cpu")
    device = torch.device(device)
    if device.type == "cuda":
        return "bf16" if torch.cuda.is_bf16_supported() else "fp32"
    if device.type == "cpu":
        return "bf16" if _cpu_flags() & {"avx512_bf16", "amx_bf16"} else "fp32"
    return "fp32"


def _lora_parts(model) -> tuple[list, set[int], bool]:
    """The LoRA layers of a (PEFT) model, the ids of their adapter parameters, and whether an
    adapter whose ``B`` matrices are all zero leaves the model computing its base function (LoRA
    only: no other tuner kind, no ``modules_to_save`` copies, no merged weights, no DoRA)."""
    try:
        from peft.tuners.lora import LoraLayer
        from peft.tuners.tuners_utils import BaseTunerLayer
        from peft.utils import ModulesToSaveWrapper
    except ImportError:  # peft is a dependency, but keep scoring usable without it
        return [], set(), False
    layers = [m for m in model.modules() if isinstance(m, LoraLayer)]
    ids = {id(p) for m in layers for part in (m.lora_A, m.lora_B, m.lora_embedding_A, m.lora_embedding_B,
                                               m.lora_magnitude_vector) for p in part.parameters()}
    others = any(isinstance(m, (ModulesToSaveWrapper, BaseTunerLayer)) and not isinstance(m, LoraLayer)
                 for m in model.modules())
    plain_lora = not others and all(not m.merged_adapters and not any(m.lora_variant.values())
                                    and not any(m.lora_bias.values()) for m in layers)
    return layers, ids, plain_lora


def _hash_tensors(named: Sequence[tuple[str, torch.Tensor]], salt: str = "") -> str:
    """A digest of tensors' names, shapes, dtypes and bytes (moved to the CPU one at a time).
    SHA-1 as a content checksum, not for security: it is the fastest in ``hashlib`` here."""
    digest = hashlib.sha1(salt.encode(), usedforsecurity=False)
    for name, tensor in named:
        tensor = tensor.detach()
        digest.update(f"{name}|{tuple(tensor.shape)}|{tensor.dtype}".encode())
        digest.update(tensor.cpu().contiguous().reshape(-1).view(torch.uint8).numpy().data)
    return digest.hexdigest()


class FunctionFingerprint:
    """A content fingerprint of the function a model computes now, as a short string.

    Two calls that return the same string score every prompt the same way, whatever happened in
    between, in this process or another: it hashes the parameters' bytes. Parameters that train
    (``requires_grad``) are hashed at every call -- a fused optimizer step changes them without
    bumping the tensors' version counters -- and frozen ones once, and again only when one of
    them is modified in place (which bumps its counter). For a PEFT model:

    * with the adapter disabled (``with model.disable_adapter():``), the fingerprint is the base
      model's (every parameter but the LoRA matrices);
    * with LoRA active whose ``B`` matrices are all zero -- a freshly initialised adapter, which
      adds exactly zero -- it is the base's too (so the reference critic finds the scores the
      rollout of iteration 0 computed);
    * otherwise the active adapters' names, scalings and matrices are hashed in as well.

    Cost, SmolLM2-135M on a CPU: about 0.3 s for the first call (the frozen base), then about
    10 ms per call for an r=8 LoRA adapter on every linear layer.
    """

    def __init__(self, model):
        self.model = model
        self._lora_layers, lora_ids, self._plain_lora = _lora_parts(model)
        named = list(model.named_parameters())
        self._base = [(n, p) for n, p in named if id(p) not in lora_ids]
        self._lora = [(n, p) for n, p in named if id(p) in lora_ids]
        self._frozen: tuple[tuple, str] | None = None   # (version counters, digest) of the frozen base

    def _base_digest(self) -> str:
        frozen = [(n, p) for n, p in self._base if not p.requires_grad]
        versions = tuple((n, p._version) for n, p in frozen)
        if self._frozen is None or self._frozen[0] != versions:
            self._frozen = (versions, _hash_tensors(frozen))
        training = [(n, p) for n, p in self._base if p.requires_grad]
        return self._frozen[1] if not training else _hash_tensors(training, salt=self._frozen[1])

    def __call__(self) -> str:
        base = self._base_digest()
        layers = [m for m in self._lora_layers if not m.disable_adapters]
        if not layers:
            return base
        active = tuple(layers[0].active_adapters)
        if self._plain_lora and not any(_lora_adds_something(m, active) for m in layers):
            return base
        states = [(n, p) for n, p in self._lora if any(f".{a}." in n or n.endswith(f".{a}") for a in active)]
        layout = repr([(active, m.disable_adapters, [m.scaling.get(a) for a in active]) for m in self._lora_layers])
        return f"{base}+{_hash_tensors(states, salt=layout)}"


def _lora_adds_something(layer, active: Sequence[str]) -> bool:
    """Whether a LoRA layer's active adapters can change its output (a ``B`` matrix not all zero)."""
    for name in active:
        for part in (layer.lora_B, layer.lora_embedding_B):
            if name in part:
                weight = part[name] if isinstance(part[name], torch.Tensor) else part[name].weight
                if bool(weight.detach().ne(0).any()):
                    return True
    return False


class ScoreMemo:
    """Action scores already computed, looked up instead of computed again.

    An entry is keyed by the scoring function (a :class:`FunctionFingerprint`, the precision and
    the temperature), the prompt's tokens and the action set's tokens, and holds the per-token
    log-probabilities of every action (everything :class:`ActionScores` is made of). LRU-bounded
    by ``max_entries`` (about 150 bytes an entry for six short actions); :meth:`save` and
    :meth:`load` carry it across processes, which is sound because the keys hash contents, not
    object identities.

    ``hits`` and ``misses`` count lookups since the memo was made.
    """

    def __init__(self, max_entries: int = 200_000):
        if max_entries < 1:
            raise ValueError(f"max_entries must be >= 1, got {max_entries}")
        self.max_entries = int(max_entries)
        self._entries: OrderedDict[bytes, bytes] = OrderedDict()
        self.hits = 0
        self.misses = 0

    def __len__(self) -> int:
        return len(self._entries)

    @staticmethod
    def key(function: str, prompt_ids: Sequence[int], completions: Sequence[Sequence[int]]) -> bytes:
        """The entry key of ``prompt_ids`` scored over ``completions`` by ``function`` (a string
        naming the scoring function: fingerprint, precision, temperature)."""
        digest = hashlib.blake2b(function.encode(), digest_size=16)
        digest.update(array("q", prompt_ids).tobytes())
        for completion in completions:
            digest.update(b"|")
            digest.update(array("q", completion).tobytes())
        return digest.digest()

    def get(self, key: bytes, lengths: Sequence[int]) -> list[torch.Tensor] | None:
        """The per-action token log-probs stored under ``key`` (split by the actions' token
        ``lengths``), or ``None``."""
        value = self._entries.get(key)
        if value is None or len(value) != 4 * sum(lengths):
            self.misses += 1
            return None
        self.hits += 1
        self._entries.move_to_end(key)
        flat = torch.frombuffer(bytearray(value), dtype=torch.float32)
        return list(flat.split(list(lengths)))

    def put(self, key: bytes, token_logprobs: Sequence[torch.Tensor]) -> None:
        """Store one state's per-action token log-probs under ``key``."""
        self._entries[key] = torch.cat([t.detach().float().cpu().reshape(-1) for t in token_logprobs]).numpy().tobytes()
        self._entries.move_to_end(key)
        while len(self._entries) > self.max_entries:
            self._entries.popitem(last=False)

    MAGIC = b"RICOL-TRL score memo 1\n"

    def save(self, path: str | os.PathLike, durable: bool = False) -> None:
        """Write every entry to ``path`` (through a temporary file: the old file or the new one,
        never a mix; ``durable`` fsyncs it, for power loss). The file is :attr:`MAGIC`, then per
        entry its 16-byte key, the 4-byte length of its value and the value (float32 bytes)."""
        from .durability import durable_replace

        path = Path(path)
        temporary = path.with_name(path.name + ".tmp")
        with open(temporary, "wb") as handle:
            handle.write(self.MAGIC)
            for key, value in self._entries.items():
                handle.write(key + struct.pack("<I", len(value)) + value)
        durable_replace(temporary, path, durable=durable)

    def load(self, path: str | os.PathLike) -> int:
        """Add the entries saved at ``path`` (as older than the ones held, for the LRU order);
        returns how many were read. A missing file adds nothing; another file is an error."""
        path = Path(path)
        if not path.exists():
            return 0
        data = path.read_bytes()
        if not data.startswith(self.MAGIC):
            raise ValueError(f"{path} is not a ricol-trl score memo; delete it to start a new one")
        entries: OrderedDict[bytes, bytes] = OrderedDict()
        offset = len(self.MAGIC)
        while offset < len(data):
            if offset + 20 > len(data):
                raise ValueError(f"{path} is truncated at byte {offset}; delete it to start a new one")
            key, (length,) = data[offset : offset + 16], struct.unpack("<I", data[offset + 16 : offset + 20])
            value = data[offset + 20 : offset + 20 + length]
            if len(value) != length:
                raise ValueError(f"{path} is truncated at byte {offset}; delete it to start a new one")
            entries[key] = value
            offset += 20 + length
        read = len(entries)
        for key, value in self._entries.items():
            entries[key] = value
            entries.move_to_end(key)
        self._entries = entries
        while len(self._entries) > self.max_entries:
            self._entries.popitem(last=False)
        return read


class ActionScorer:
    """Score finite action sets under a causal LM, fast.

    Args:
        model: a ``transformers`` causal LM (PEFT-wrapped is fine).
        tokenizer: its tokenizer, with a chat template for message prompts.
        method: ``"packed"`` (default; shared-prefix KV cache + packed continuations),
            ``"cache_copy"`` or ``"naive"``, see :data:`SCORING_METHODS`.
        temperature: logits are divided by it before the softmax (default 1.0).
        include_end: score the end-of-turn token after each action (default True).
        batch_size: states per forward pass (default 16).
        precision: ``"fp32"`` (default, exact), ``"bf16"`` (autocast; faster on CPUs with bf16
            support and on GPUs, moves log-probs by up to ~0.2 nats on SmolLM2), or ``"auto"``:
            :func:`preferred_precision` on the model's device, resolved here once (the
            :attr:`precision` attribute holds the result).
        prefix_cache_size: how many shared-prefix KV caches to keep (LRU, default 8).
        min_extension: extend a cached prefix to a batch's longer common prefix only when that
            adds at least this many tokens (default 16; a shorter extension costs an extra
            forward call for little saving).
        prompt_cache_size: keep the KV cache of up to this many whole prompts (LRU; default 0,
            off). A prompt that extends a kept one -- the next turn of a growing conversation, as
            in multi-turn GRPO -- is then run on its new tokens only, and replaces the one it
            extends. Prompts are scored one at a time in this mode (their kept prefixes differ in
            length). Each kept prompt holds its keys and values in memory: for SmolLM2-135M in
            fp32, 46 KB per token. ``method="packed"`` only.
        conversation_cache: how a kept prompt's KV cache grows (with ``prompt_cache_size``),
            see :data:`CONVERSATION_CACHES`. ``"in_place"`` (default): each kept conversation has
            its own per-layer buffers, and a turn's forward writes its keys and values at the
            next free positions and attends over the filled part, copying nothing already held
            (the buffers double when full); memory: up to twice the tokens held, 46 KB each for
            SmolLM2-135M in fp32 (plus the last turn's action continuations). ``"copy"``: the
            kept keys and values are copied into a new ``DynamicCache`` every turn and the
            forward concatenates onto them, two copies of the whole conversation per turn;
            memory: the tokens held plus those two copies while a forward runs. Both give the
            same scores (to float rounding).
        memo: a :class:`ScoreMemo` to read scores from and write them to: a prompt and action set
            already scored by the same function (same :class:`FunctionFingerprint`, precision and
            temperature) is looked up instead of run. Used only without ``return_logits``; several
            scorers (of one model in two precisions) may share one. Default ``None``: off.
        fold_tokens: with ``method="packed"``, fold the states of a batch into rows of at most
            this many tokens after the shared prefix (:func:`pack_states`). Default 0: every
            state its own row, the faster layout for scoring (folded rows were measured ~2x
            slower on a CPU, :data:`FOLD_TOKENS`). Same scores to float rounding.
        share_trunks: with ``method="packed"``, run once the tokens that prompts of one call
            share beyond the common prefix of them all, when at least ``min_trunk`` (default 8)
            and at least half of the shorter prompt's tokens after that prefix:
            a prompt and the same prompt with feedback after its observation (RICL scores both,
            in one call) share the observation (:func:`pack_states`' groups). Default True; same
            scores to float rounding.
        min_trunk: the fewest such tokens worth sharing (default 8).
    """

    def __init__(
        self,
        model,
        tokenizer,
        method: str = "packed",
        temperature: float = 1.0,
        include_end: bool = True,
        batch_size: int = 16,
        precision: str = "fp32",
        prefix_cache_size: int = 8,
        min_extension: int = 16,
        prompt_cache_size: int = 0,
        memo: ScoreMemo | None = None,
        conversation_cache: str = "in_place",
        fold_tokens: int = 0,
        share_trunks: bool = True,
        min_trunk: int = 8,
    ):
        if method not in SCORING_METHODS:
            raise ValueError(f"method must be one of {SCORING_METHODS}, got {method!r}")
        if not temperature > 0:
            raise ValueError(f"temperature must be > 0, got {temperature}")
        if precision not in PRECISIONS + ("auto",):
            raise ValueError(f"precision must be 'fp32', 'bf16' or 'auto', got {precision!r}")
        if batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}")
        if prompt_cache_size < 0:
            raise ValueError(f"prompt_cache_size must be >= 0, got {prompt_cache_size}")
        if fold_tokens < 0:
            raise ValueError(f"fold_tokens must be >= 0 (0: one row per state), got {fold_tokens}")
        if min_trunk < 1:
            raise ValueError(f"min_trunk must be >= 1 (share_trunks=False turns trunk sharing off), got {min_trunk}")
        if prompt_cache_size and method != "packed":
            raise ValueError(f"prompt_cache_size needs method='packed', got method={method!r}")
        if conversation_cache not in CONVERSATION_CACHES:
            raise ValueError(f"conversation_cache must be one of {CONVERSATION_CACHES}, got {conversation_cache!r}")
        self.model = model
        self.tokenizer = tokenizer
        self.method = method
        self.temperature = float(temperature)
        self.include_end = include_end
        self.batch_size = batch_size
        self.precision = precision if precision != "auto" else preferred_precision(self.device)
        self.prefix_cache_size = prefix_cache_size
        self.min_extension = min_extension
        self.prompt_cache_size = prompt_cache_size
        self.conversation_cache = conversation_cache
        self.fold_tokens = fold_tokens
        self.share_trunks = share_trunks
        self.min_trunk = min_trunk
        self._tuner_layers: list | None = None
        self._prefix_cache: OrderedDict[tuple, list[tuple[torch.Tensor, torch.Tensor]]] = OrderedDict()
        # kept prompts: per-layer (keys, values) with conversation_cache="copy", a conversation_cache() with "in_place"
        self._prompt_cache: OrderedDict[tuple, list[tuple[torch.Tensor, torch.Tensor]] | object] = OrderedDict()
        self._cached_version: tuple | None = None   # the weights version the two KV caches hold
        self._completion_cache: dict[str, list[int]] = {}
        self._suffix = completion_suffix(tokenizer) if include_end else ""
        self.stats = {"forward_calls": 0, "tokens_forwarded": 0, "prefix_hits": 0, "prefix_misses": 0}
        self.memo = memo
        self._fingerprint: FunctionFingerprint | None = None

    # ------------------------------------------------------------------ helpers
    @property
    def device(self) -> torch.device:
        return next(self.model.parameters()).device

    def completion_ids(self, action: str) -> list[int]:
        """Token ids scored for ``action``: its text, then the end-of-turn suffix."""
        ids = self._completion_cache.get(action)
        if ids is None:
            ids = self.tokenizer(action + self._suffix, add_special_tokens=False)["input_ids"]
            if not ids:
                raise ValueError(f"action {action!r} encodes to no tokens")
            self._completion_cache[action] = ids
        return ids

    def clear_cache(self) -> None:
        """Drop the shared-prefix and kept-prompt KV caches now, to free their memory. Never
        needed for correctness: they are keyed by the function the model computes
        (:meth:`_cache_version`) and emptied whenever it changes."""
        self._prefix_cache.clear()
        self._prompt_cache.clear()

    @contextlib.contextmanager
    def reference(self):
        """Score with the model's adapter disabled -- the base policy, the reference critic::

            with scorer.reference():
                base = scorer.score(prompts, actions)

        The KV caches key the disabled adapter themselves (:meth:`_cache_version`): nothing
        computed with the adapter on is reused inside, nor the other way round. Raises
        ``ValueError`` for a model without adapters."""
        disable = getattr(self.model, "disable_adapter", None)
        if disable is None:
            raise ValueError("reference() needs a model with adapters (peft): the reference is the model with its "
                             "adapter disabled")
        with disable():
            yield self

    def _cache_version(self) -> tuple:
        """The key of what the KV caches hold: :meth:`_weights_version` and the precision. When it
        changes (an optimizer step, an adapter disabled or enabled) both caches are emptied, as
        their entries would only wait to be evicted."""
        version = (self._weights_version(), self.precision)
        if version != self._cached_version:
            self.clear_cache()
            self._cached_version = version
        return version

    PROBE_STRIDE = 257   # trainable values read per cache lookup: 1 in 257

    def _weights_version(self) -> tuple:
        """A cheap fingerprint of the function the model computes now.

        Most in-place updates (``load_state_dict``, ``copy_``, a plain optimizer step) bump a
        tensor's ``_version``, so their sum changes with the weights. A fused optimizer step
        (``torch.optim.AdamW(fused=True)``, the ``transformers.Trainer`` default on torch >= 2.8)
        does not, so the trainable parameters also contribute a probe of their values: the sum of
        every :attr:`PROBE_STRIDE`-th element (an optimizer step moves essentially all of them).
        PEFT adapters add which adapters are active and whether they are disabled (``with
        model.disable_adapter():`` gives the reference policy).
        """
        if self._tuner_layers is None:
            try:
                from peft.tuners.tuners_utils import BaseTunerLayer
            except ImportError:  # peft is a dependency, but keep scoring usable without it
                BaseTunerLayer = ()
            self._tuner_layers = [m for m in self.model.modules() if isinstance(m, BaseTunerLayer)]
        disabled = sum(bool(m.disable_adapters) for m in self._tuner_layers)
        active = tuple(self._tuner_layers[0].active_adapters) if self._tuner_layers else ()
        probe = tuple(float(local_tensor(p).detach().reshape(-1)[:: self.PROBE_STRIDE].double().sum())
                      for p in self.model.parameters() if p.requires_grad)
        return sum(p._version for p in self.model.parameters()), probe, disabled, active

    def function_fingerprint(self) -> str:
        """What this scorer computes now, as a string: the model's :class:`FunctionFingerprint`,
        the precision and the temperature (the memo's notion of "the same function")."""
        if self._fingerprint is None:
            self._fingerprint = FunctionFingerprint(self.model)
        return f"{self._fingerprint()}|{self.precision}|{self.temperature!r}"

    @contextlib.contextmanager
    def autocast(self):
        """The context this scorer's forwards run in: bf16 autocast on the model's device for
        ``precision="bf16"``, else none -- and in either case without the autocast wrapper that
        accelerate's mixed precision puts around ``model.forward`` (a Trainer with ``bf16=True``
        does), so the scorer's precision is its own, not the training loop's. Other forwards
        whose results are compared with this scorer's (e.g. a diagnostic on the same policy)
        run in it too."""
        with _own_forward(self.model):
            if self.precision == "bf16":
                with torch.autocast(device_type=self.device.type, dtype=torch.bfloat16):
                    yield
            else:
                yield

    def _call(self, module, input_ids: torch.Tensor, cache=None, **kwargs):
        """Run ``module`` (the model or its decoder) on ``input_ids``, passing the KV cache under
        the argument name this transformers version uses, and count the work."""
        self.stats["forward_calls"] += 1
        self.stats["tokens_forwarded"] += int(input_ids.numel())
        if cache is not None:
            kwargs[cache_argument(module)] = cache
        return module(input_ids=input_ids, **kwargs)

    # ------------------------------------------------------------------ public API
    @torch.no_grad()
    def score(
        self,
        prompts: Sequence,
        actions: Sequence[str] | Sequence[Sequence[str]],
        return_logits: bool | Sequence[int] = False,
    ) -> ActionScores:
        """Score every action of each prompt.

        Args:
            prompts: B prompts, each chat messages, a rendered string, or token ids.
            actions: one action set for all prompts (a list of strings) or one per prompt.
            return_logits: also return the logits predicting each action token (for the
                per-token KL of RICL's token-level advantages). ``True`` keeps them for every
                action; a sequence of one action index per prompt keeps only that action's
                (``None`` elsewhere), which bounds memory when only the taken action matters.
        """
        prompts = list(prompts)
        if not prompts:
            raise ValueError("no prompts to score")
        keep_only = None
        if not isinstance(return_logits, bool):
            keep_only = [int(k) for k in return_logits]
            if len(keep_only) != len(prompts):
                raise ValueError(f"return_logits has {len(keep_only)} action indices for {len(prompts)} prompts")
            return_logits = True
        if actions and isinstance(actions[0], str):
            action_sets = [list(actions)] * len(prompts)
        else:
            action_sets = [list(a) for a in actions]
        if len(action_sets) != len(prompts):
            raise ValueError(f"{len(action_sets)} action sets for {len(prompts)} prompts")
        for action_set in action_sets:
            if not action_set:
                raise ValueError("an action set is empty")
        prompt_ids = [encode_prompt(self.tokenizer, p) for p in prompts]
        for ids in prompt_ids:
            if not ids:
                raise ValueError("a prompt encodes to no tokens")
        completions = [[self.completion_ids(a) for a in action_set] for action_set in action_sets]

        token_logprobs: list = [None] * len(prompts)
        token_logits: list = [None] * len(prompts)
        # with a memo, each distinct state of this call is looked up (and, if new, run) once
        memo_keys, same_as = None, {}
        if self.memo is not None and not return_logits:
            function = self.function_fingerprint()
            memo_keys = [self.memo.key(function, ids, c) for ids, c in zip(prompt_ids, completions)]
            first: dict[bytes, int] = {}
            for i, key in enumerate(memo_keys):
                same_as[i] = first.setdefault(key, i)
                if same_as[i] == i:
                    token_logprobs[i] = self.memo.get(key, [len(c) for c in completions[i]])
                else:
                    self.memo.hits += 1
        pending = [i for i in range(len(prompts)) if token_logprobs[i] is None and same_as.get(i, i) == i]
        was_training = self.model.training
        self.model.eval()
        try:
            with self.autocast():
                for chunk, groups in self._batches(pending, prompt_ids, completions):
                    chunk_ids, chunk_completions = [prompt_ids[i] for i in chunk], [completions[i] for i in chunk]
                    if self.method == "packed":
                        lp, lg = self._score_packed(chunk_ids, chunk_completions, return_logits, groups)
                    else:
                        run = self._score_cache_copy if self.method == "cache_copy" else self._score_naive
                        lp, lg = run(chunk_ids, chunk_completions, return_logits)
                    for j, i in enumerate(chunk):
                        token_logprobs[i] = lp[j]
                        if return_logits:
                            token_logits[i] = lg[j]
                            if keep_only is not None:
                                token_logits[i] = [x if k == keep_only[i] else None for k, x in enumerate(lg[j])]
        finally:
            self.model.train(was_training)
        if memo_keys is not None:
            for i in pending:
                self.memo.put(memo_keys[i], token_logprobs[i])
            for i, j in same_as.items():
                token_logprobs[i] = token_logprobs[j]

        width = max(len(a) for a in action_sets)
        sequence = torch.full((len(prompts), width), float("-inf"))
        for b, per_action in enumerate(token_logprobs):
            for k, values in enumerate(per_action):
                sequence[b, k] = values.sum()
        logprobs = sequence - torch.logsumexp(sequence, dim=-1, keepdim=True)
        return ActionScores(
            logprobs=logprobs,
            sequence_logprobs=sequence,
            token_logprobs=token_logprobs,
            completion_ids=completions,
            actions=action_sets,
            token_logits=token_logits if return_logits else None,
        )

    def _batches(self, pending: list[int], prompt_ids: list[list[int]], completions: list) -> list[tuple[list[int], list]]:
        """The states to run, as batches of at most ``batch_size`` states: ``(their indices,
        their trunk groups within the batch)`` (:func:`pack_states`' ``groups``).

        With ``share_trunks`` (``method="packed"``, no kept prompts) prompts that share more than
        the common prefix of all of them by ``min_trunk`` tokens or more, and by at least half of
        the shorter one's tokens after it -- a prompt and the same prompt with feedback after the
        observation -- form a group that runs that trunk once; groups are never split across
        batches. Batches are made of groups of similar length,
        which wastes less compute on padding; results go back in input order."""
        def size(i):
            return len(prompt_ids[i]) + sum(map(len, completions[i]))

        if self.prompt_cache_size:   # kept prompts differ in length: each prompt is its own batch
            return [([i], [[0]]) for i in sorted(pending, key=size)]
        groups: list[list[int]] = [[i] for i in pending]
        if self.share_trunks and self.method == "packed" and len(pending) > 1:
            by_tokens = sorted(pending, key=lambda i: prompt_ids[i])   # prompts sharing a prefix end up side by side
            everyone = common_prefix_length([prompt_ids[i] for i in pending])
            groups, trunk = [[by_tokens[0]]], 0
            for i in by_tokens[1:]:
                head = prompt_ids[groups[-1][0]]
                shared = common_prefix_length([head, prompt_ids[i]])
                # Worth it only where the trunk is most of both prompts' own tokens (a prompt and
                # its feedback version: the observation); states that merely start alike would
                # make long segments of unequal length, whose padding costs more than the trunk
                # saves. And joining must not shorten a group's trunk.
                own = min(len(head), len(prompt_ids[i])) - everyone
                if (shared - everyone >= max(self.min_trunk, own // 2) and (len(groups[-1]) == 1 or shared >= trunk)
                        and len(groups[-1]) < self.batch_size):
                    groups[-1].append(i)
                    trunk = shared if len(groups[-1]) == 2 else trunk
                else:
                    groups.append([i])
        groups.sort(key=lambda g: sum(size(i) for i in g))
        batches, current = [], []
        for group in groups:
            if current and sum(map(len, current)) + len(group) > self.batch_size:
                batches.append(current)
                current = []
            current.append(group)
        if current:
            batches.append(current)
        out = []
        for batch in batches:
            chunk = [i for group in batch for i in group]
            local, at = [], 0
            for group in batch:
                local.append(list(range(at, at + len(group))))
                at += len(group)
            out.append((chunk, local))
        return out

    # ------------------------------------------------------------------ methods
    def _gather_logprobs(self, logits, targets, return_logits):
        """Split per-position logits into (per-action token log-probs, optional logits)."""
        scaled = logits.float() / self.temperature
        logprobs = token_logprobs(scaled, targets).cpu()
        return logprobs, (scaled.cpu() if return_logits else None)

    def _score_naive(self, prompt_ids, completions, return_logits):
        rows, spans = [], []  # spans: (state, action, start of completion, length)
        for b, (ids, actions) in enumerate(zip(prompt_ids, completions)):
            for k, completion in enumerate(actions):
                spans.append((b, k, len(ids), len(completion)))
                rows.append(ids + completion)
        out_lp = [[None] * len(a) for a in completions]
        out_lg = [[None] * len(a) for a in completions]
        for start in range(0, len(rows), self.batch_size):
            batch_rows = rows[start : start + self.batch_size]
            length = max(map(len, batch_rows))
            input_ids = torch.zeros(len(batch_rows), length, dtype=torch.long)
            mask = torch.zeros(len(batch_rows), length, dtype=torch.long)
            for i, row in enumerate(batch_rows):
                input_ids[i, : len(row)] = torch.tensor(row)
                mask[i, : len(row)] = 1
            logits = self._call(self.model, input_ids.to(self.device), attention_mask=mask.to(self.device)).logits
            for i, (b, k, offset, n) in enumerate(spans[start : start + self.batch_size]):
                targets = input_ids[i, offset : offset + n].to(logits.device)
                lp, lg = self._gather_logprobs(logits[i, offset - 1 : offset - 1 + n], targets, return_logits)
                out_lp[b][k], out_lg[b][k] = lp, lg
        return out_lp, (out_lg if return_logits else [])

    def _run_prompt(self, ids: list[int]):
        output = self._call(self.model, torch.tensor([ids], device=self.device), use_cache=True)
        return output.logits, output_cache(output)

    def _score_cache_copy(self, prompt_ids, completions, return_logits):
        out_lp, out_lg = [], []
        for ids, actions in zip(prompt_ids, completions):
            logits, cache = self._run_prompt(ids)
            first = logits[0, -1]
            cache.batch_repeat_interleave(len(actions))
            length = max(map(len, actions))
            input_ids = torch.zeros(len(actions), length, dtype=torch.long)
            mask = torch.zeros(len(actions), len(ids) + length, dtype=torch.long)
            mask[:, : len(ids)] = 1
            for k, completion in enumerate(actions):
                input_ids[k, : len(completion)] = torch.tensor(completion)
                mask[k, len(ids) : len(ids) + len(completion)] = 1
            positions = torch.arange(len(ids), len(ids) + length)[None].expand(len(actions), -1)
            cont_logits = self._call(
                self.model,
                input_ids.to(self.device),
                attention_mask=mask.to(self.device),
                position_ids=positions.to(self.device),
                cache=cache,
                use_cache=True,
            ).logits
            lp_row, lg_row = [], []
            for k, completion in enumerate(actions):
                n = len(completion)
                pred = torch.cat([first[None], cont_logits[k, : n - 1]], dim=0)
                lp, lg = self._gather_logprobs(pred, torch.tensor(completion, device=pred.device), return_logits)
                lp_row.append(lp)
                lg_row.append(lg)
            out_lp.append(lp_row)
            out_lg.append(lg_row)
        return out_lp, (out_lg if return_logits else [])

    def _prefix(self, prompt_ids: list[list[int]]) -> tuple[int, list | None]:
        """Length and KV tensors of the prefix shared by a batch of prompts.

        The batch's longest common prefix (leaving each prompt at least one token of its own, as
        its last token's logits predict the first action token) is looked up in the LRU cache.
        A cached shorter prefix is reused, and extended to the batch's common prefix when that
        adds at least ``min_extension`` tokens; a single-prompt batch only reuses, never stores,
        so one-off prompts do not evict the instruction prefix that every step shares.
        """
        first = prompt_ids[0]
        common = common_prefix_length(prompt_ids)
        version = self._cache_version()
        best_length, best_key = 0, None
        for key in self._prefix_cache:
            tokens, key_version = key
            n = len(tokens)
            if key_version == version and best_length < n <= common and tuple(first[:n]) == tokens:
                best_length, best_key = n, key
        layers = None
        if best_key is not None:
            self.stats["prefix_hits"] += 1
            self._prefix_cache.move_to_end(best_key)
            layers = self._prefix_cache[best_key]
        if len(prompt_ids) == 1 or common - best_length < self.min_extension:
            return best_length, layers
        self.stats["prefix_misses"] += 1
        cache = expanded_cache(layers, 1) if layers is not None else None
        output = self._call(
            self.model,
            torch.tensor([first[best_length:common]], device=self.device),
            position_ids=torch.arange(best_length, common, device=self.device)[None],
            cache=cache,
            use_cache=True,
        )
        layers = [(layer.keys, layer.values) for layer in output_cache(output).layers]
        self._prefix_cache[(tuple(first[:common]), version)] = layers
        while len(self._prefix_cache) > self.prefix_cache_size:
            self._prefix_cache.popitem(last=False)
        return common, layers

    _expanded_cache = staticmethod(expanded_cache)   # the name benchmarks/cost/scoring_benchmark.py uses

    def _kept_prompt(self, ids: list[int], version: tuple) -> tuple[int, list | object | None, tuple | None]:
        """The longest kept prompt of weights ``version`` that ``ids`` starts with: ``(tokens it
        covers, its KV, its key)``; without one, the shared-prefix cache's best (reused, not
        stored). The KV is per-layer tensors with ``conversation_cache="copy"``; with
        ``"in_place"`` it is the kept prompt's own :func:`conversation_cache` holding those tokens
        (or a new one holding the shared prefix), for the forward to write the new ones into."""
        best_key = None
        for key in self._prompt_cache:
            tokens, key_version = key
            if (key_version == version and len(tokens) <= len(ids) and (best_key is None or len(tokens) > len(best_key[0]))
                    and tuple(ids[: len(tokens)]) == tokens):
                best_key = key
        in_place = self.conversation_cache == "in_place"
        if best_key is None:
            shared, layers = self._prefix([ids])
            return shared, (conversation_cache(layers) if in_place else layers), None
        self.stats["prefix_hits"] += 1
        self._prompt_cache.move_to_end(best_key)
        # the prompt's last token runs with its continuations, so at most len(ids) - 1 come from the cache
        shared = min(len(best_key[0]), len(ids) - 1)
        kept = self._prompt_cache[best_key]
        if in_place:
            kept.truncate(shared)
            return shared, kept, best_key
        return shared, [(keys[:, :, :shared], values[:, :, :shared]) for keys, values in kept], best_key

    def _keep_prompt(self, ids: list[int], cache, extended: tuple | None, version: tuple) -> None:
        """Keep the KV of ``ids`` (the first ``len(ids)`` positions of a packed forward's cache:
        the prompt comes before its continuations); the kept prompt it extends is dropped. With
        ``conversation_cache="in_place"`` the forward's cache is the extended prompt's own, which
        is kept under the new key, holding the prompt's positions only."""
        key = (tuple(ids), version)
        n = len(ids)
        if self.conversation_cache == "in_place":
            cache.truncate(n)
            self._prompt_cache[key] = cache
            self._prompt_cache.move_to_end(key)
        elif key in self._prompt_cache:       # another conversation at the same point already kept it
            return
        else:
            self._prompt_cache[key] = [(layer.keys[:, :, :n], layer.values[:, :, :n]) for layer in cache.layers]
        if extended is not None and len(extended[0]) < n:
            self._prompt_cache.pop(extended, None)
        while len(self._prompt_cache) > self.prompt_cache_size:
            self._prompt_cache.popitem(last=False)

    def _score_packed(self, prompt_ids, completions, return_logits, groups=None):
        keep = bool(self.prompt_cache_size)
        if keep:    # one prompt per batch in this mode
            version = self._cache_version()   # the same before and after this forward
            shared, prefix_layers, extended = self._kept_prompt(prompt_ids[0], version)
        else:
            shared, prefix_layers = self._prefix(prompt_ids)
        batch = len(prompt_ids)
        packed = pack_states([ids[shared:] for ids in prompt_ids], completions, offset=shared,
                             fold_tokens=0 if keep else self.fold_tokens, groups=groups)
        input_ids, positions, allowed, predictors, targets = packed[:5]
        mask = attention_mask_for(self.model, allowed)
        if keep and self.conversation_cache == "in_place":
            cache = prefix_layers       # the conversation's own cache: this forward appends to it
        else:
            cache = expanded_cache(prefix_layers, input_ids.shape[0]) if prefix_layers is not None else None

        decoder, head = _decoder_and_head(self.model)
        output = self._call(
            decoder if decoder is not None else self.model,
            input_ids.to(self.device),
            attention_mask=mask.to(self.device),
            position_ids=positions.to(self.device),
            cache=cache,
            use_cache=keep or cache is not None,
        )
        if keep:
            self._keep_prompt(prompt_ids[0], output_cache(output), extended, version)
        if decoder is not None:
            hidden = output.last_hidden_state
        else:
            logits_all = output.logits

        flat_rows, flat_cols = [], []
        for b in range(batch):
            for preds in predictors[b]:
                flat_rows += [packed.row_of[b]] * len(preds)
                flat_cols += preds
        rows_index = torch.tensor(flat_rows, device=self.device)
        cols_index = torch.tensor(flat_cols, device=self.device)
        if decoder is not None:
            logits = head(hidden[rows_index, cols_index])
        else:
            logits = logits_all[rows_index, cols_index]
        flat_targets = torch.tensor([t for row in targets for c in row for t in c], device=logits.device)
        scaled = logits.float() / self.temperature
        token_lp = token_logprobs(scaled, flat_targets).cpu()
        out_lp, out_lg, offset = [], [], 0
        for b in range(batch):
            lp_row, lg_row = [], []
            for completion in targets[b]:
                n = len(completion)
                lp_row.append(token_lp[offset : offset + n])
                if return_logits:
                    lg_row.append(scaled[offset : offset + n].cpu())
                offset += n
            out_lp.append(lp_row)
            out_lg.append(lg_row)
        return out_lp, (out_lg if return_logits else [])
