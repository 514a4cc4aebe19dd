"""A reflector backed by a local ``transformers`` causal LM (the policy itself by default)."""

from __future__ import annotations

import hashlib
import json
from typing import Any

import torch

from ..scoring import encode_left_padded
from .prompting import DEFAULT_MAX_FEEDBACK_CHARS, DEFAULT_TEMPLATE, PromptedReflector, PromptTemplate

__all__ = ["HFReflector"]


def _fallback_chat(messages: list[dict[str, str]]) -> str:
    parts = [f"{m['role'].capitalize()}: {m['content']}" for m in messages]
    return "\n\n".join(parts) + "\n\nAssistant:"


class HFReflector(PromptedReflector):
    """Reflect with a local causal LM: one chat prompt per step, generated in batches.

    Args:
        model: a ``transformers`` causal LM (pass the policy's own model to reflect with the
            policy, as the paper does), a model id or folder for
            :func:`ricol_trl.models.load_model`, or ``None`` for the library's default model
            (SmolLM2-135M-Instruct, the default policy; loaded on first use).
        tokenizer: its tokenizer (required with a model object; it needs a chat template, else a
            plain ``System: / User: / Assistant:`` layout is used).
        prompt_template: the prompt (see :data:`~ricol_trl.reflectors.DEFAULT_TEMPLATE`;
            :data:`~ricol_trl.reflectors.HINDSIGHT_TEMPLATE` asks for the best action of every
            step, read back as :class:`~ricol_trl.reflectors.BabyAITrajectoryReflector`'s feedback).
        max_new_tokens: answer budget per step (``per_episode`` mode: per step of the episode,
            capped at 4096).
        temperature: sampling temperature; ``0`` decodes greedily (then the reflector is
            deterministic and every sample is the same).
        top_p: nucleus sampling (``None``: off).
        batch_size: prompts per ``generate`` call (left-padded, sorted by length).
        mode: ``"per_step"`` or ``"per_episode"`` (see :class:`PromptedReflector`).
        seed: sampling seed; sample ``k`` of a batch is drawn under a seed derived from
            ``(seed, k, batch)``, with the global RNG left untouched.
        max_feedback_chars: length cut of the parsed feedback.
        model_revision: a string naming the weights, part of the cache key. ``None`` (default)
            uses the model's ``name_or_path`` and a cheap digest of a strided sample of every
            parameter, so a policy that has been trained since gets new reflections.
        name: the reflector's name (default ``"hf"``).

    The raw generated text (special tokens kept, padding removed) is stored in
    :attr:`Reflection.raw`; :func:`~ricol_trl.reflectors.parse_feedback` (with an ``"action"``
    template :func:`~ricol_trl.reflectors.parse_action`) extracts the feedback.
    """

    runs_in_process = False   # a model must not be forked mid-use: with a time limit it runs in a thread

    def __init__(
        self,
        model: Any = None,
        tokenizer: Any = None,
        prompt_template: PromptTemplate = DEFAULT_TEMPLATE,
        max_new_tokens: int = 64,
        temperature: float = 0.7,
        batch_size: int = 8,
        mode: str = "per_step",
        seed: int = 0,
        top_p: float | None = None,
        max_feedback_chars: int = DEFAULT_MAX_FEEDBACK_CHARS,
        model_revision: str | None = None,
        name: str = "hf",
    ):
        super().__init__(prompt_template=prompt_template, mode=mode, max_feedback_chars=max_feedback_chars)
        if max_new_tokens < 1:
            raise ValueError("max_new_tokens must be >= 1")
        if batch_size < 1:
            raise ValueError("batch_size must be >= 1")
        if temperature < 0:
            raise ValueError("temperature must be >= 0")
        if model is not None and not isinstance(model, str) and tokenizer is None:
            raise ValueError("pass the model's tokenizer along with a model object")
        self._model_spec = model
        self.model = None if model is None or isinstance(model, str) else model
        self.tokenizer = tokenizer
        self.max_new_tokens = int(max_new_tokens)
        self.temperature = float(temperature)
        self.top_p = top_p
        self.batch_size = int(batch_size)
        self.seed = int(seed)
        self.model_revision = model_revision
        self.name = name
        self.deterministic = self.temperature == 0

    # -- model --------------------------------------------------------------------------------

    def _ensure_model(self) -> None:
        if self.model is not None:
            return
        from ..models import load_model

        self.model, tokenizer = load_model(self._model_spec)
        if self.tokenizer is None:
            self.tokenizer = tokenizer

    def _weights_id(self) -> str:
        if self.model_revision is not None:
            return self.model_revision
        if self.model is None:
            return f"lazy:{self._model_spec or 'default'}"
        digest = hashlib.sha256()
        digest.update(str(getattr(self.model.config, "_name_or_path", "") or type(self.model).__name__).encode())
        with torch.no_grad():
            for pname, param in self.model.named_parameters():
                flat = param.detach().reshape(-1)
                stride = max(1, flat.numel() // 64)
                probe = flat[::stride][:64].to(device="cpu", dtype=torch.float64)
                digest.update(pname.encode())
                digest.update(f"{float(probe.sum()):.10e}|{float(probe.abs().sum()):.10e}".encode())
        return digest.hexdigest()[:24]

    def config(self) -> dict[str, Any]:
        """The prompt settings plus the weights id and the generation settings."""
        out = super().config()
        out.update(
            weights=self._weights_id(),
            max_new_tokens=self.max_new_tokens,
            temperature=self.temperature,
            top_p=self.top_p,
            seed=self.seed,
        )
        return out

    def _per_step_tokens(self) -> int:
        return self.max_new_tokens

    def render(self, messages: list[dict[str, str]]) -> str:
        """The prompt text of a chat (the tokenizer's chat template, generation prompt added)."""
        self._ensure_model()
        if getattr(self.tokenizer, "chat_template", None):
            return self.tokenizer.apply_chat_template(messages, tokenize=False, add_generation_prompt=True)
        return _fallback_chat(messages)

    # -- generation ---------------------------------------------------------------------------

    @torch.no_grad()
    def complete(self, requests, sample: int = 0, max_tokens=None):
        """Generate an answer per chat in batches; ``(raw, None)`` each (errors propagate)."""
        self._ensure_model()
        texts = [self.render(m) for m in requests]
        budgets = list(max_tokens) if max_tokens is not None else [self.max_new_tokens] * len(texts)
        lengths = [len(self.tokenizer(t, add_special_tokens=False)["input_ids"]) for t in texts]
        order = sorted(range(len(texts)), key=lambda i: (budgets[i], lengths[i]))
        answers: list[tuple[str | None, str | None]] = [(None, None)] * len(texts)
        device = next(self.model.parameters()).device
        pad_id = self.tokenizer.pad_token_id
        if pad_id is None:
            pad_id = self.tokenizer.eos_token_id
        was_training = self.model.training
        self.model.eval()
        try:
            for batch_index, start in enumerate(range(0, len(order), self.batch_size)):
                chunk = order[start : start + self.batch_size]
                raws = self._generate([texts[i] for i in chunk], max(budgets[i] for i in chunk), sample, batch_index, device, pad_id)
                for i, raw in zip(chunk, raws):
                    answers[i] = (raw, None)
        finally:
            if was_training:
                self.model.train()
        return answers

    def _generate(self, texts, budget, sample, batch_index, device, pad_id) -> list[str]:
        batch = encode_left_padded(self.tokenizer, texts)
        batch = {k: v.to(device) for k, v in batch.items()}
        sampling = self.temperature > 0
        kwargs = dict(max_new_tokens=int(budget), do_sample=sampling, pad_token_id=pad_id)
        if sampling:
            kwargs.update(temperature=self.temperature, top_p=self.top_p, top_k=None)
        else:
            kwargs.update(temperature=None, top_p=None, top_k=None)
        devices = [device.index if device.index is not None else 0] if device.type == "cuda" else []
        seed_material = json.dumps([self.seed, int(sample), int(batch_index)]).encode()
        seed = int.from_bytes(hashlib.sha256(seed_material).digest()[:8], "little") % (2**63)
        with torch.random.fork_rng(devices=devices, device_type=device.type if device.type != "cpu" else "cuda"):
            torch.manual_seed(seed)
            output = self.model.generate(**batch, **kwargs)
        new_tokens = output[:, batch["input_ids"].shape[1] :]
        raws = []
        special_pad = {pad_id}
        for ids in new_tokens.tolist():
            while ids and ids[-1] in special_pad:
                ids.pop()
            raws.append(self.tokenizer.decode(ids, skip_special_tokens=False))
        return raws

    def __repr__(self) -> str:
        model = getattr(getattr(self.model, "config", None), "_name_or_path", None) or self._model_spec
        return (
            f"HFReflector(model={model!r}, mode={self.mode!r}, temperature={self.temperature}, "
            f"max_new_tokens={self.max_new_tokens}, batch_size={self.batch_size})"
        )
