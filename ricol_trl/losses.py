"""The RICOL update: training rows, packed forwards and the two weighted-NLL losses.

Training rows are plain records (docs/method.md, section 8) built from a scored trajectory dataset:

* ``"target"`` loss -- one row per state: ``prompt_ids``, the token ids of every action of the
  set (``action_ids``, K lists), and ``weights`` = pi*(a|x) over the K actions (they sum to 1);
* ``"token_awr"`` loss -- one row per state: ``prompt_ids``, the taken action's ``completion_ids``
  and ``weights``, one clipped, batch-normalised AWR weight per completion token;
* ``"self_distill"`` loss -- one row per state: ``prompt_ids``, the taken action's
  ``completion_ids``, the teacher pi'_k's log-probs at those tokens (of the taken tokens, or over
  the vocabulary) and pi_k's own token log-probs (for the importance ratio).

Losses, written as the equations of docs/method.md (sections 5 and 6)::

    target:     L = mean_x [ - sum_a pi*(a|x) log pi_theta(a|x) ]        (= KL(pi* || pi_theta) + const)
    token_awr:  L = sum_{x,i} w_i * ( - log p_theta(y_i | x, y_<i) ) / #tokens
    self_distill: L = mean_x [ (1/n_x) sum_i D_i(p_theta(.|x, y_<i), p'(.|x+f, y_<i)) ]   (SDPO's D_i)

with ``log pi_theta(a|x)`` the action's summed token log-probs renormalised over the action set
(the same quantity the scorer computes for acting). For the target loss a state's prompt and its
K continuations are packed in one sequence under a 4D attention mask
(:func:`ricol_trl.scoring.pack_states`): one forward and one backward per state, not K; with
``fold_tokens`` the states of a micro-batch also share rows, each state's segment seeing only the
prefix and itself.

**Shared prefix.** Every prompt of a micro-batch starts with the same system instruction (~420
tokens of SmolLM2's chat template, against ~40-100 that differ per state). With
``share_prefix=True`` (the default) the micro-batch's longest common prefix is run once (batch 1,
with gradients), its KV cache is expanded to the rows and the packed tails run against it: the
same log-probs and, through the cached keys/values, the same gradients, for one prefix's forward
and backward instead of B. Under gradient checkpointing (which drops KV caches) or for a
micro-batch without a common prefix of :data:`MIN_SHARED_PREFIX` tokens, each row holds its
whole prompt.

An optional KL-to-reference term ``kl_coef * KL(pi_theta || pi_ref)`` (over the action set, or
over the vocabulary per token) uses the same model with its adapter disabled as the reference.
"""

from __future__ import annotations

import contextlib
from typing import Sequence

import torch

from .scoring import (
    attention_mask_for,
    cache_argument,
    common_prefix_length,
    expanded_cache,
    output_cache,
    pack_states,
    token_logprobs,
)

__all__ = [
    "LOSS_TYPES",
    "MIN_SHARED_PREFIX",
    "packed_action_logprobs",
    "completion_token_logits",
    "target_loss",
    "target_loss_backward",
    "pad_rows",
    "token_awr_loss",
    "self_distill_loss",
    "DISTILLATION_MODES",
    "action_set_kl",
    "token_kl",
]

LOSS_TYPES = ("target", "token_awr", "self_distill")
#: SDPO's distillation objectives (``trl.experimental.sdpo``'s ``distillation_mode``).
DISTILLATION_MODES = ("sampled_token", "full_logits", "topk_logits")
# Below this many shared tokens (or for a single prompt) the extra forward call of the prefix costs
# more than the tokens it saves.
MIN_SHARED_PREFIX = 8


def _checkpointing(model) -> bool:
    """Whether this forward runs under gradient checkpointing, which drops KV caches
    (transformers' ``GradientCheckpointingLayer``), so a prefix cannot be shared."""
    return model.training and torch.is_grad_enabled() and any(
        getattr(m, "gradient_checkpointing", False) for m in model.modules())


def pad_rows(values: Sequence[Sequence[float]], like: torch.Tensor) -> torch.Tensor:
    """Right-pad ragged rows with zeros into a tensor of ``like``'s shape, dtype and device (the
    per-row weights, targets and teachers of a micro-batch, beside its log-probs)."""
    out = torch.zeros_like(like)
    for b, row in enumerate(values):
        out[b, : len(row)] = torch.tensor(row, dtype=like.dtype, device=like.device)
    return out


def _shared_prefix(model, prompt_ids: Sequence[Sequence[int]], share_prefix: bool) -> tuple[int, list | None]:
    """Run the prompts' common prefix once (batch 1, with gradients when they are enabled):
    ``(its length, its per-layer (keys, values))``, or ``(0, None)`` when it is not shared (turned
    off, a single prompt, fewer than :data:`MIN_SHARED_PREFIX` tokens, gradient checkpointing).

    Rows run against expanded views of these keys/values (:func:`ricol_trl.scoring.expanded_cache`),
    so the backward sums their gradients into the prefix forward: exactly the gradient of B
    separate prefixes."""
    base = model.module if hasattr(model, "module") else model   # DDP keeps the model in .module
    shared = common_prefix_length(prompt_ids) if share_prefix and len(prompt_ids) > 1 else 0
    if shared < MIN_SHARED_PREFIX or _checkpointing(base):
        return 0, None
    device = next(model.parameters()).device
    output = model(input_ids=torch.tensor([list(prompt_ids[0][:shared])], device=device),
                   position_ids=torch.arange(shared, device=device)[None],
                   use_cache=True, logits_to_keep=1)   # no prefix position predicts an action: one logit row, unused
    return shared, [(layer.keys, layer.values) for layer in output_cache(output).layers]


def _packed_logits(model, prompt_ids, completions, shared: int = 0, prefix_layers: list | None = None,
                   fold_tokens: int = 0):
    """Pack each prompt's tail (after the ``shared`` tokens held in ``prefix_layers``) with its
    continuations, folded into rows of at most ``fold_tokens`` tokens, and run them: ``(logits
    [R, P, V], column of each row position in it, the packing)`` (:func:`ricol_trl.scoring.pack_states`:
    its ``predictors``, ``targets`` and ``row_of``).

    ``logits_to_keep`` (a tensor of sequence positions) makes the LM head run on the union of the
    positions that predict a continuation token rather than on every prompt token, which saves the
    [R, L, vocabulary] logits of the prompt (most of the memory of a forward with SmolLM2's 49k
    vocabulary)."""
    device = next(model.parameters()).device
    base = model.module if hasattr(model, "module") else model
    packed = pack_states([ids[shared:] for ids in prompt_ids], completions, offset=shared, fold_tokens=fold_tokens)
    keep = sorted({p for per_state in packed.predictors for preds in per_state for p in preds})
    column = {p: j for j, p in enumerate(keep)}
    rows = packed.input_ids.shape[0]
    cache = {cache_argument(base): expanded_cache(prefix_layers, rows)} if shared else {}
    logits = model(input_ids=packed.input_ids.to(device), attention_mask=attention_mask_for(base, packed.allowed).to(device),
                   position_ids=packed.positions.to(device), use_cache=bool(shared),
                   logits_to_keep=torch.tensor(keep, device=device), **cache).logits
    return logits, column, packed


def _action_logprobs(model, prompt_ids, action_ids, temperature: float, shared: int = 0,
                     prefix_layers: list | None = None, fold_tokens: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    """:func:`packed_action_logprobs` of rows whose first ``shared`` tokens are in ``prefix_layers``."""
    device = next(model.parameters()).device
    logits, column, packed = _packed_logits(model, prompt_ids, action_ids, shared, prefix_layers, fold_tokens)
    predictors, targets = packed.predictors, packed.targets
    rows = [packed.row_of[b] for b, per_state in enumerate(predictors) for preds in per_state for _ in preds]
    cols = [column[p] for per_state in predictors for preds in per_state for p in preds]
    flat_targets = torch.tensor([t for per_state in targets for c in per_state for t in c], device=device)
    token_lp = token_logprobs(logits[rows, cols].float() / temperature, flat_targets)
    width = max(len(a) for a in action_ids)
    # sum each action's token log-probs: scatter-add into [B * K_max] slots
    slot = torch.tensor([b * width + k for b, per_state in enumerate(targets) for k, c in enumerate(per_state) for _ in c],
                        device=device)
    sequence = torch.zeros(len(action_ids) * width, device=device, dtype=token_lp.dtype).index_add(0, slot, token_lp)
    sequence = sequence.view(len(action_ids), width)
    valid = torch.zeros(len(action_ids), width, dtype=torch.bool, device=device)
    for b, per_state in enumerate(action_ids):
        valid[b, : len(per_state)] = True
    sequence = sequence.masked_fill(~valid, float("-inf"))
    return torch.log_softmax(sequence, dim=-1), valid


def packed_action_logprobs(model, prompt_ids: Sequence[Sequence[int]], action_ids: Sequence[Sequence[Sequence[int]]],
                           temperature: float = 1.0, share_prefix: bool = True,
                           fold_tokens: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    """``log pi_theta(a|x)`` over each state's action set, with gradients, in one packed forward.

    Args:
        model: the causal LM (PEFT-wrapped, DDP-wrapped: anything called like one).
        prompt_ids: B prompts' token ids.
        action_ids: per prompt, the K_b actions' token ids.
        temperature: logits are divided by it, as when acting.
        share_prefix: run the prompts' common prefix once, through a KV cache (same result).
        fold_tokens: fold the states into rows of at most this many tokens after the prefix
            (:func:`ricol_trl.scoring.pack_states`; default 0: a row per state). Same result.

    Returns ``(logprobs [B, K_max], valid [B, K_max])``: renormalised over each action set,
    ``-inf`` where ``valid`` is False (padding of shorter sets).
    """
    shared, layers = _shared_prefix(model, prompt_ids, share_prefix)
    return _action_logprobs(model, prompt_ids, action_ids, temperature, shared, layers, fold_tokens)


def target_loss_backward(model, prompt_ids: Sequence[Sequence[int]], action_ids: Sequence[Sequence[Sequence[int]]],
                         target: Sequence[Sequence[float]], temperature: float = 1.0, chunk_size: int = 2,
                         scale: float = 1.0, fold_tokens: int = 0) -> torch.Tensor:
    """The target loss of a micro-batch and its gradient, in chunks of states: same gradient as
    ``target_loss(packed_action_logprobs(...)).backward()``, a fraction of its memory.

    The micro-batch's common prefix runs once with gradients (:func:`_shared_prefix`); its keys and
    values are cut from it as leaves. Then each chunk of ``chunk_size`` states runs against them,
    and its loss (the micro-batch mean's share: ``target_loss`` of the chunk times its size over B)
    is differentiated at once -- into the trainable parameters and the prefix's keys/values --
    and its graph freed. Last, the keys' and values' summed gradients go back through the prefix.
    Only the prefix's graph and one chunk's are alive at a time (the whole micro-batch's
    otherwise); each chunk's states are folded into rows of ``fold_tokens`` as in
    :func:`packed_action_logprobs`. The gradients are added, times ``scale`` (``1 / gradient_accumulation_steps``),
    to each trainable parameter's ``.grad``, but only once every chunk's loss is finite: a
    non-finite loss is returned with no gradient added (the caller skips the micro-batch).

    Returns the micro-batch's loss (detached, unscaled).
    """
    if chunk_size < 1:
        raise ValueError(f"chunk_size must be >= 1, got {chunk_size}")
    params = [p for p in model.parameters() if p.requires_grad]
    shared, layers = _shared_prefix(model, prompt_ids, share_prefix=True)
    leaves = [(k.detach().requires_grad_(), v.detach().requires_grad_()) for k, v in layers] if shared else None
    flat_leaves = [t for pair in leaves for t in pair] if shared else []
    param_grads = [torch.zeros_like(p) for p in params]
    leaf_grads = [torch.zeros_like(t) for t in flat_leaves]
    total = torch.zeros((), device=params[0].device if params else None)
    n = len(prompt_ids)
    for start in range(0, n, chunk_size):
        chunk = slice(start, start + chunk_size)
        logp, valid = _action_logprobs(model, prompt_ids[chunk], action_ids[chunk], temperature, shared, leaves, fold_tokens)
        loss = target_loss(logp, pad_rows(target[chunk], logp), valid) * (logp.shape[0] / n)
        if not torch.isfinite(loss):
            return loss.detach()
        grads = torch.autograd.grad(loss * scale, params + flat_leaves, allow_unused=True)
        for accumulated, grad in zip(param_grads + leaf_grads, grads):
            if grad is not None:
                accumulated.add_(grad)
        total = total + loss.detach()
    if shared:
        outputs = [t for pair in layers for t in pair]
        grads = torch.autograd.grad(outputs, params, grad_outputs=leaf_grads, allow_unused=True)
        for accumulated, grad in zip(param_grads, grads):
            if grad is not None:
                accumulated.add_(grad)
    for p, grad in zip(params, param_grads):
        if p.grad is None:
            p.grad = grad
        else:
            p.grad.add_(grad)
    return total


def completion_token_logits(model, prompt_ids: Sequence[Sequence[int]], completion_ids: Sequence[Sequence[int]],
                            temperature: float = 1.0, share_prefix: bool = True,
                            fold_tokens: int = 0) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Logits predicting each completion token, right-padded: ``(logits [B, T, V], targets [B, T],
    mask [B, T])``, from one forward over the prompt + completion rows (one continuation each),
    the prompts' common prefix run once with ``share_prefix`` and the states folded into rows of
    ``fold_tokens`` as in :func:`packed_action_logprobs`."""
    device = next(model.parameters()).device
    shared, layers = _shared_prefix(model, prompt_ids, share_prefix)
    logits, column, packed = _packed_logits(model, prompt_ids, [[c] for c in completion_ids], shared, layers,
                                           fold_tokens)
    width = max(len(c) for c in completion_ids)
    index = torch.zeros(len(completion_ids), width, dtype=torch.long)
    token_targets = torch.zeros(len(completion_ids), width, dtype=torch.long)
    token_mask = torch.zeros(len(completion_ids), width, dtype=torch.bool)
    for b, (preds, target) in enumerate(zip(packed.predictors, packed.targets)):
        n = len(target[0])
        index[b, :n] = torch.tensor([column[p] for p in preds[0]])
        token_targets[b, :n] = torch.tensor(target[0])
        token_mask[b, :n] = True
    # each state's logits from its own row: [B, T, V]
    picked = logits[torch.tensor(packed.row_of, device=device)[:, None], index.to(device)]
    return picked.float() / temperature, token_targets.to(device), token_mask.to(device)


def target_loss(logp_theta: torch.Tensor, target: torch.Tensor, valid: torch.Tensor | None = None) -> torch.Tensor:
    """``mean_x [ - sum_a pi*(a|x) log pi_theta(a|x) ]``: the weighted NLL whose minimiser over
    pi_theta is pi* (docs/method.md, section 5). ``target`` rows are pi* (sum to 1, 0 at padding)."""
    if valid is None:
        valid = torch.isfinite(logp_theta)
    per_action = torch.where(valid, target * logp_theta, torch.zeros_like(logp_theta))
    return -per_action.sum(dim=-1).mean()


def token_awr_loss(token_logp: torch.Tensor, weights: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """``sum_{x,i} w_i (- log p_theta(y_i|x,y_<i)) / #tokens``: per-token advantage-weighted
    regression with precomputed weights (:func:`ricol_trl.advantages.token_awr_weights`)."""
    n_tokens = mask.sum().clamp(min=1)
    return -(torch.where(mask, weights * token_logp, torch.zeros_like(token_logp))).sum() / n_tokens


def _sdpo_helpers():
    """``trl.experimental.sdpo.loss_utils`` (imported on first use; its experimental-API notice is
    silenced, since this project pins the TRL it is tested with)."""
    import warnings

    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=".*trl.experimental.*")
        from trl.experimental.sdpo import loss_utils
    return loss_utils


def self_distill_loss(
    logits: torch.Tensor,
    targets: torch.Tensor,
    mask: torch.Tensor,
    teacher: torch.Tensor,
    mode: str = "sampled_token",
    alpha: float = 1.0,
    topk: int | None = None,
    add_tail: bool = False,
    old_logp: torch.Tensor | None = None,
    is_clip: float | None = None,
) -> torch.Tensor:
    """SDPO's self-distillation loss on the taken action's tokens (docs/method.md, section 7)::

        sampled_token:  D_i = sg( log p_theta(y_i) - log p'(y_i) ) * log p_theta(y_i)
                        (its gradient is the reverse KL's, E_{y ~ p_theta}; alpha must be 1)
        full_logits:    D_i = D_alpha( p_theta(.|x, y_<i), p'(.|x+f, y_<i) )   over the vocabulary
        topk_logits:    D_i = D_alpha over the student's top-k tokens (renormalised, or + a tail bucket)
        D_0 = KL(p' || p_theta),  D_1 = KL(p_theta || p'),  between: TRL's mixture interpolation
        is_clip:        D_i <- D_i * min(p_theta(y_i) / p_k(y_i), is_clip)     (ratio not differentiated)
        L = mean_x [ sum_i m_i D_i / max(sum_i m_i, 1) ]

    The divergences are TRL's (``trl.experimental.sdpo.loss_utils``: ``compute_full_logit_*``,
    ``compute_topk_*``, whose ``compute_divergence`` defines D_alpha, and
    ``apply_importance_sampling_clipping``); the sampled-token term is TRL's
    ``compute_sampled_token_self_distillation_loss`` written on the teacher's log-probs of the
    taken tokens, so that only those need storing (equal to it, tests/test_losses.py).

    Args:
        logits: ``[B, T, V]`` student logits predicting each completion token (temperature-scaled,
            :func:`completion_token_logits`), with gradients.
        targets: ``[B, T]`` the completion's token ids.
        mask: ``[B, T]`` bool, the positions that count (real tokens of rows with weight).
        teacher: the teacher p' = pi_k with feedback, fixed: ``[B, T]`` log p'(y_i) for
            ``"sampled_token"``, ``[B, T, V]`` log-probs (or logits) for the other modes.
        mode: one of :data:`DISTILLATION_MODES`.
        alpha: the divergence's interpolation (TRL's ``distillation_alpha``).
        topk: ``"topk_logits"``'s k.
        add_tail: ``"topk_logits"``'s tail bucket (the probability mass outside the top k).
        old_logp: ``[B, T]`` log p_k(y_i) of the policy that acted, for ``is_clip``.
        is_clip: clip of the importance ratio (``None``: no correction).
    """
    helpers = _sdpo_helpers()
    token_logp = token_logprobs(logits, targets)
    teacher = teacher.to(logits.dtype)
    if mode == "sampled_token":
        if alpha != 1.0:
            raise ValueError(f"mode='sampled_token' estimates the reverse KL only (alpha=1.0), got alpha={alpha}")
        per_token = (token_logp - teacher).detach() * token_logp
    elif mode == "full_logits":
        per_token = helpers.compute_full_logit_self_distillation_loss(logits, teacher, distillation_alpha=alpha)
    elif mode == "topk_logits":
        if topk is None:
            raise ValueError("mode='topk_logits' needs topk")
        per_token = helpers.compute_topk_self_distillation_loss(
            logits, teacher, distillation_topk=min(topk, logits.shape[-1]), distillation_alpha=alpha,
            distillation_add_tail=add_tail)
    else:
        raise ValueError(f"mode must be one of {DISTILLATION_MODES}, got {mode!r}")
    if is_clip is not None and old_logp is not None:
        per_token = helpers.apply_importance_sampling_clipping(per_token, token_logp, old_logp.to(token_logp.dtype), is_clip)
    per_token = torch.where(mask, per_token, torch.zeros_like(per_token))
    return (per_token.sum(-1) / mask.sum(-1).clamp(min=1)).mean()


def action_set_kl(logp_theta: torch.Tensor, logp_ref: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """``mean_x KL(pi_theta(.|x) || pi_ref(.|x))`` over the action set."""
    p = logp_theta.exp()
    term = torch.where(valid, p * (logp_theta - logp_ref), torch.zeros_like(p))
    return term.sum(dim=-1).mean()


def token_kl(logits_theta: torch.Tensor, logits_ref: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Mean over completion tokens of the exact ``KL(p_theta || p_ref)`` over the vocabulary."""
    logp = torch.log_softmax(logits_theta, dim=-1)
    logq = torch.log_softmax(logits_ref, dim=-1)
    kl = (logp.exp() * (logp - logq)).sum(dim=-1)
    return torch.where(mask, kl, torch.zeros_like(kl)).sum() / mask.sum().clamp(min=1)


@contextlib.contextmanager
def reference_model(model):
    """The reference policy: the same model with its PEFT adapter disabled (no second copy)."""
    base = model.module if hasattr(model, "module") else model
    disable = getattr(base, "disable_adapter", None)
    if disable is None:
        raise ValueError("a KL to the reference needs a PEFT model (pass peft_config): the reference "
                         "policy is the model with its adapter disabled")
    with torch.no_grad(), disable():
        yield base
