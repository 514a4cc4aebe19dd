"""The update's loss on one micro-batch of the iteration's rows, per ``loss_type``, written as the
equations of :mod:`ricol_trl.losses`:

* ``"target"``: sum_a pi*(a|x) (-log pi_theta(a|x)) over the K actions of each state;
* ``"token_awr"``: sum_i w_i (-log pi_theta(y_i | x, y_<i)) over the taken action's tokens;
* ``"self_distill"``: the divergence from the feedback-conditioned teacher pi'_k at those tokens;

plus ``kl_coef`` times the KL to the adapter-disabled model. Returns the loss and its parts as
values; the trainer logs the parts.
"""

from __future__ import annotations

import torch

from ..losses import (
    action_set_kl,
    completion_token_logits,
    packed_action_logprobs,
    pad_rows,
    reference_model,
    self_distill_loss,
    target_loss,
    token_awr_loss,
    token_kl,
)
from ..scoring import token_logprobs

__all__ = ["micro_batch_loss"]


def micro_batch_loss(model, rows: list[dict], args, vocabulary_teacher: list[torch.Tensor] | None = None
                     ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """The loss on ``rows`` and its parts (``weighted_nll`` or ``distillation_loss``, and
    ``kl_to_base`` when ``args.kl_coef > 0``, detached).

    Each row holds ``prompt_ids`` and ``weights``, and ``action_ids`` (the K actions' tokens,
    ``loss_type="target"``: ``weights`` is pi* over them) or ``completion_ids`` (the taken
    action's tokens, token-level losses: one weight per token); ``self_distill`` rows add
    ``teacher`` and ``old_logp`` (the taken tokens' log-probs under pi'_k and pi_k) and, for the
    vocabulary modes, ``row``: the index of their ``[n_tokens, V]`` teacher in
    ``vocabulary_teacher``.
    """
    temperature = args.rollout_temperature
    prompts = [r["prompt_ids"] for r in rows]
    kl = None
    if args.loss_type == "target":
        logp, valid = packed_action_logprobs(model, prompts, [r["action_ids"] for r in rows], temperature)
        loss = target_loss(logp, pad_rows([r["weights"] for r in rows], logp), valid)
        if args.kl_coef > 0:
            with reference_model(model) as reference:
                logp_ref, _ = packed_action_logprobs(reference, prompts, [r["action_ids"] for r in rows], temperature)
            kl = action_set_kl(logp, logp_ref, valid)
    else:
        completions = [r["completion_ids"] for r in rows]
        logits, targets, mask = completion_token_logits(model, prompts, completions, temperature)
        if args.loss_type == "self_distill":
            loss = _distillation_loss(rows, logits, targets, mask, vocabulary_teacher, args)
        else:
            token_logp = token_logprobs(logits, targets)
            loss = token_awr_loss(token_logp, pad_rows([r["weights"] for r in rows], token_logp), mask)
        if args.kl_coef > 0:
            with reference_model(model) as reference:
                logits_ref, _, _ = completion_token_logits(reference, prompts, completions, temperature)
            kl = token_kl(logits, logits_ref, mask)
    parts = {"distillation_loss" if args.loss_type == "self_distill" else "weighted_nll": loss.detach()}
    if kl is not None:
        parts["kl_to_base"] = kl.detach()
        loss = loss + args.kl_coef * kl
    return loss, parts


def _distillation_loss(rows: list[dict], logits: torch.Tensor, targets: torch.Tensor, mask: torch.Tensor,
                       vocabulary_teacher, args) -> torch.Tensor:
    """:func:`ricol_trl.losses.self_distill_loss` of a micro-batch toward the iteration's teacher
    pi'_k: the taken tokens' log-probs from the rows, or the vocabulary log-probs of
    ``vocabulary_teacher`` (by each row's ``row``)."""
    token_logp = logits.new_zeros(targets.shape)
    mask = mask & (pad_rows([r["weights"] for r in rows], token_logp) > 0)
    if args.distillation_mode == "sampled_token":
        teacher = pad_rows([r["teacher"] for r in rows], token_logp)
    else:
        teacher = logits.new_zeros(logits.shape)
        for b, r in enumerate(rows):
            values = vocabulary_teacher[r["row"]]
            teacher[b, : values.shape[0]] = values.to(device=logits.device, dtype=logits.dtype)
    return self_distill_loss(
        logits, targets, mask, teacher, mode=args.distillation_mode, alpha=args.distillation_alpha,
        topk=args.distillation_topk, add_tail=args.distillation_add_tail,
        old_logp=pad_rows([r["old_logp"] for r in rows], token_logp), is_clip=args.distillation_is_clip)
