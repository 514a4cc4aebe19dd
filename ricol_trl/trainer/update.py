"""The update's loss on one micro-batch of the iteration's rows, per ``loss_type``, written as the
equations of :mod:`ricol_trl.losses`:

* ``"target"``: sum_a pi*(a|x) (-log pi_theta(a|x)) over the K actions of each state;
* ``"token_awr"``: sum_i w_i (-log pi_theta(y_i | x, y_<i)) over the taken action's tokens;
* ``"self_distill"``: the divergence from the feedback-conditioned teacher pi'_k at those tokens;

plus ``kl_coef`` times the KL to the adapter-disabled model. Returns the loss and its parts as
values; the trainer logs the parts. :func:`training_rows` turns an iteration's scored rows into
the rows these losses read.
"""

from __future__ import annotations

import math
import warnings
from typing import Callable

import datasets
import torch

from ..losses import (
    action_set_kl,
    completion_token_logits,
    packed_action_logprobs,
    pad_rows,
    reference_model,
    self_distill_loss,
    target_loss,
    target_loss_backward,
    token_awr_loss,
    token_kl,
)
from ..scoring import encode_prompt, token_logprobs
from ..targets import WEIGHTS_COLUMN
from .schedule import aggregated_iterations

__all__ = ["training_rows", "AggregatedRows", "balance_labels", "check_training_rows", "micro_batch_loss",
           "trains_in_chunks", "chunked_target_backward"]


def _finite(values: list[float]) -> list[float]:
    """``values`` with NaN/inf replaced by 0 (a row with unusable scores trains with weight 0, but
    a NaN times 0 would still be NaN)."""
    return [v if math.isfinite(v) else 0.0 for v in values]


def training_rows(data: datasets.Dataset, tokenizer, completion_ids: Callable[[str], list[int]],
                  loss_type: str) -> list[dict]:
    """The rows the update trains on, from an iteration's scored rows ``data`` (its
    ``train_weights`` column), the prompts encoded with ``tokenizer`` and each action's tokens from
    ``completion_ids``:

    * ``loss_type="target"``: every state, with ``action_ids`` (the K actions' tokens) and
      ``weights`` (pi* over them);
    * the token-level losses: the states whose answer named an action (``action_index >= 0``) and
      that have weights, with ``completion_ids`` (the taken action's tokens) and one weight per
      token; ``self_distill`` adds ``teacher`` and ``old_logp`` (pi'_k and pi_k of the taken
      tokens, NaN/inf as 0) and ``row`` (the row's number in ``data``, that of its vocabulary
      teacher).
    """
    rows = []
    if not len(data):
        return rows
    distill = loss_type == "self_distill"
    teacher = data["token_logprobs_icl"] if distill else [None] * len(data)
    acted = data["token_logprobs_base"] if distill else [None] * len(data)
    for r, (prompt, actions, index, weights) in enumerate(
            zip(data["prompt"], data["actions"], data["action_index"], data[WEIGHTS_COLUMN])):
        if loss_type == "target":
            rows.append({"prompt_ids": encode_prompt(tokenizer, prompt),
                         "action_ids": [completion_ids(a) for a in actions], "weights": weights})
        elif index >= 0 and weights:
            row = {"prompt_ids": encode_prompt(tokenizer, prompt),
                   "completion_ids": completion_ids(actions[index]), "weights": weights}
            if distill:   # pi'_k(y_i) and pi_k(y_i) of the taken tokens; the vocabulary teacher by row number
                row.update(teacher=_finite(teacher[r]), old_logp=_finite(acted[r]), row=r)
            rows.append(row)
    return rows


class AggregatedRows:
    """``RICOLConfig.aggregate_iterations`` (DAgger's aggregation): the update rows of the earlier
    iterations an iteration's update also draws from. Each iteration's rows are kept in memory
    while they are in the window of ``count`` iterations (-1: all), and read back from their saved
    rows (``saved_rows(iteration)``: a ``datasets.Dataset``, or ``None`` when not saved), made into
    update rows by ``to_rows``, where they are not (a resumed run)."""

    def __init__(self, count: int, saved_rows: Callable[[int], datasets.Dataset | None],
                 to_rows: Callable[[datasets.Dataset], list[dict]]):
        self.count, self.saved_rows, self.to_rows = count, saved_rows, to_rows
        self.kept: dict[int, list[dict]] = {}

    def earlier(self, iteration: int, current: list[dict]) -> list[dict]:
        """The rows of the earlier iterations in ``iteration``'s window, newest first (none with a
        count of 0); ``current``, iteration ``iteration``'s own, is kept for the iterations after it."""
        window = aggregated_iterations(self.count, iteration)
        rows = [row for j in window for row in self._rows_of(j)]
        if self.count:   # those past the window are dropped
            self.kept = {j: self.kept[j] for j in window if j in self.kept}
            self.kept[iteration] = current
        return rows

    def _rows_of(self, iteration: int) -> list[dict]:
        if iteration not in self.kept:
            data = self.saved_rows(iteration)
            if data is None:
                warnings.warn(f"aggregate_iterations: iteration {iteration}'s rows are not saved; the update goes "
                              "on without them")
                return []
            self.kept[iteration] = self.to_rows(data)
        return self.kept[iteration]


def balance_labels(rows: list[dict], power: float) -> list[dict]:
    """``RICOLConfig.label_balance``: the update's pool of ``loss_type="target"`` ``rows`` with each
    row's target pi* scaled by the rarity of the actions it names, so that a rare label is not
    drowned by the common ones.

    An action's mass is its target probability summed over the pool (actions are told apart by
    their tokens, so "drop" is one label whatever state names it); a row's scale is
    ``sum_a pi*(a|x) mass(a)^-power``, divided by the pool's mean scale so that the loss keeps its
    size. With one-hot targets and ``power=1``, each row of a label named ``n_label`` times weighs
    ``N / (L * n_label)`` (``N`` rows, ``L`` labels named): every label weighs ``N / L`` in total.
    The loss is linear in pi*, so a scaled target is a weighted row. ``power=0`` returns ``rows``
    as given; the rows are copied, never changed in place (the earlier iterations' rows are kept
    for later pools)."""
    if not power or not rows:
        return rows
    mass: dict[tuple[int, ...], float] = {}
    for row in rows:
        for ids, p in zip(row["action_ids"], row["weights"]):
            mass[tuple(ids)] = mass.get(tuple(ids), 0.0) + p
    scales = [sum(p * mass[tuple(ids)] ** -power for ids, p in zip(row["action_ids"], row["weights"]) if p > 0)
              for row in rows]
    mean = sum(scales) / len(scales)
    if mean <= 0:   # no row names an action: nothing to balance
        return rows
    return [{**row, "weights": [p * scale / mean for p in row["weights"]]} for row, scale in zip(rows, scales)]


def check_training_rows(iteration: int, steps: int, rows: int) -> None:
    """Refuse an iteration of no ``steps`` (every episode empty or dropped), and warn about one
    whose steps gave no trainable ``rows`` (its optimizer steps are then skipped)."""
    if not steps:
        raise RuntimeError(f"iteration {iteration} produced no training rows (every episode empty or dropped)")
    if not rows:
        warnings.warn(f"iteration {iteration}: none of its {steps} steps can be trained on (every answer "
                      "named no action); its optimizer steps are skipped")


def micro_batch_loss(model, rows: list[dict], args, vocabulary_teacher: list[torch.Tensor] | None = None,
                     share_prefix: bool = True) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """The loss on ``rows`` and its parts (``weighted_nll`` or ``distillation_loss``, and
    ``kl_to_base`` when ``args.kl_coef > 0``, detached).

    Each row holds ``prompt_ids`` and ``weights``, and ``action_ids`` (the K actions' tokens,
    ``loss_type="target"``: ``weights`` is pi* over them) or ``completion_ids`` (the taken
    action's tokens, token-level losses: one weight per token); ``self_distill`` rows add
    ``teacher`` and ``old_logp`` (the taken tokens' log-probs under pi'_k and pi_k) and, for the
    vocabulary modes, ``row``: the index of their ``[n_tokens, V]`` teacher in
    ``vocabulary_teacher``. ``share_prefix=False`` runs whole prompts: exactly one forward with
    gradients (synchronised forwards need the same number on every process).
    """
    temperature = args.rollout_temperature
    prompts = [r["prompt_ids"] for r in rows]
    kl = None
    if args.loss_type == "target":
        logp, valid = packed_action_logprobs(model, prompts, [r["action_ids"] for r in rows], temperature, share_prefix,
                                             args.update_fold_tokens)
        loss = target_loss(logp, pad_rows([r["weights"] for r in rows], logp), valid)
        if args.kl_coef > 0:
            with reference_model(model) as reference:
                logp_ref, _ = packed_action_logprobs(reference, prompts, [r["action_ids"] for r in rows], temperature,
                                                     share_prefix, args.update_fold_tokens)
            kl = action_set_kl(logp, logp_ref, valid)
    else:
        completions = [r["completion_ids"] for r in rows]
        logits, targets, mask = completion_token_logits(model, prompts, completions, temperature, share_prefix,
                                                        args.update_fold_tokens)
        if args.loss_type == "self_distill":
            loss = _distillation_loss(rows, logits, targets, mask, vocabulary_teacher, args)
        else:
            token_logp = token_logprobs(logits, targets)
            loss = token_awr_loss(token_logp, pad_rows([r["weights"] for r in rows], token_logp), mask)
        if args.kl_coef > 0:
            with reference_model(model) as reference:
                logits_ref, _, _ = completion_token_logits(reference, prompts, completions, temperature, share_prefix,
                                                           args.update_fold_tokens)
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


def trains_in_chunks(args, plain_process: bool) -> bool:
    """Whether a micro-batch is trained in chunks (:func:`chunked_target_backward`): the target
    loss without a KL term, ``update_chunk_size`` below the micro-batch, in a ``plain_process``
    (no DDP or DeepSpeed, whose gradient hooks expect one backward per forward; no fp16 loss
    scaler)."""
    return (args.loss_type == "target" and args.kl_coef == 0
            and 0 < args.update_chunk_size < args.per_device_train_batch_size and plain_process)


def chunked_target_backward(model, rows: list[dict], args, scale: float) -> torch.Tensor:
    """The target loss of ``rows`` and its gradient in chunks of ``args.update_chunk_size``
    states (:func:`ricol_trl.losses.target_loss_backward`): the gradient, times ``scale``, is added
    to the trainable parameters' ``.grad`` only when the loss is finite. Returns the loss
    (detached, unscaled)."""
    return target_loss_backward(model, [r["prompt_ids"] for r in rows], [r["action_ids"] for r in rows],
                                [r["weights"] for r in rows], args.rollout_temperature,
                                chunk_size=args.update_chunk_size, scale=scale, fold_tokens=args.update_fold_tokens)
