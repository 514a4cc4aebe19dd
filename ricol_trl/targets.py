"""From scored rows to what the update trains toward: one list of weights per row.

:func:`ricol_trl.ricl.add_advantages` gives every row its advantage columns (the same meaning
whatever the estimator: ``advantage`` is the taken action's advantage, or for ``"rwr"`` the
return it weighs by; ``advantages`` the whole action set's, for RICL); this module turns them into
the ``train_weights`` column the loss reads (:data:`WEIGHTS_COLUMN`):

* ``loss_type="target"``: pi* over the row's action set (sums to 1) --
  ``ricl``: pi* = normalise(pi^(1 - alpha) pi'^alpha) (:func:`ricl_target`; with
  ``icl_scorer="reference"``, pi* = normalise(pi_k^(1 - eta) pi_base^eta exp(alpha A / beta)),
  :func:`tilted_target`, ``eta = base_anchor``, 0 by default);
  ``expert``: uniform over the state's optimal actions (:func:`expert_target`);
  ``labels``: uniform over the actions the reflector recommended at the state, one per feedback
  sample (``feedback_action``; :func:`expert_target` on them) -- plain distillation of the labels
  as given, wrong ones included;
* ``loss_type="token_awr"``: one weight per token of the taken action -- RICL's per-token
  exp(alpha A_i / beta), the baselines' exp(alpha A / beta) on every token, both normalised over
  the iteration and clipped at ``awr_clip`` (:func:`token_awr_weights`); RWR's
  exp(G / beta) / mean (:func:`rwr_weights`), clipped;
* ``loss_type="self_distill"``: 1 on every token of the taken action (the teacher is in other
  columns).

A row whose scores held NaN/inf, or whose weights came out non-finite, gets all-zero weights
(:func:`zero_nonfinite`): it is kept, and trains nothing.
"""

from __future__ import annotations

import math
from typing import Callable

import datasets
import torch

from .advantages import ESTIMATORS, expert_target, ricl_target, rwr_weights, tilted_target, token_awr_weights

__all__ = ["WEIGHTS_COLUMN", "training_weights", "zero_nonfinite"]

#: the column of a trained iteration's rows that holds each row's weights
WEIGHTS_COLUMN = "train_weights"


def training_weights(data: datasets.Dataset, *, estimator: str, loss_type: str, alpha: float, beta: float,
                     awr_clip: float, completion_length: Callable[[str], int],
                     base_anchor: float = 0.0) -> list[list[float]]:
    """The weights of every row of an iteration's scored ``data`` (see the module docstring).

    ``completion_length(action)`` is the number of tokens of an action's completion (the
    token-level losses weight each of them; a row whose answer named no action, ``action_index``
    -1, gets none). ``base_anchor`` is :func:`~ricol_trl.advantages.tilted_target`'s ``eta``, for
    the reference critic's rows (``logprobs_policy`` beside the critic's ``logprobs_base``)."""
    if estimator not in ESTIMATORS:
        raise ValueError(f"estimator must be one of {ESTIMATORS}, got {estimator!r}")
    if estimator == "expert":
        return expert_target(data["optimal_actions"], data["actions"])
    if estimator == "labels":
        return expert_target([[a for a in labels if a] for labels in data["feedback_action"]], data["actions"])
    if loss_type == "target":
        if estimator != "ricl":
            raise ValueError(f"loss_type='target' needs pi* over the action set, which {estimator!r} does not give")
        if "logprobs_policy" in data.column_names:   # icl_scorer="reference": pi_k tilted by the critic's A
            return [tilted_target(torch.tensor([policy]), torch.tensor([advantages]), alpha, beta,
                                  logp_base=torch.tensor([base]), base_anchor=base_anchor)[0].tolist()
                    for policy, advantages, base in zip(data["logprobs_policy"], data["advantages"], data["logprobs_base"])]
        if base_anchor:
            raise ValueError("base_anchor > 0 anchors pi* to the frozen critic's base model: it needs the reference "
                             "critic's rows (icl_scorer='reference')")
        return [ricl_target(torch.tensor([base]), torch.tensor(icl)[:, None, :], alpha, renormalise=True)[0].tolist()
                for base, icl in zip(data["logprobs_base"], data["logprobs_icl"])]
    lengths = [completion_length(actions[i]) if i >= 0 else 0 for actions, i in zip(data["actions"], data["action_index"])]
    if loss_type == "self_distill":
        return [[1.0] * n for n in lengths]
    width = max(lengths, default=0)
    if width == 0:
        return [[] for _ in lengths]
    if estimator == "rwr":   # one weight per row, exp(G / beta) normalised to mean 1 over the iteration
        per_row = rwr_weights(data["return_to_go"], beta=beta).clamp(max=awr_clip).tolist()
        return [[w] * n for w, n in zip(per_row, lengths)]
    if estimator == "ricl":
        per_token = [list(values) if i >= 0 else [] for values, i in zip(data["token_advantages"], data["action_index"])]
    else:
        per_token = [[a] * n for a, n in zip(data["advantage"], lengths)]
    table = torch.zeros(len(lengths), width)
    mask = torch.zeros(len(lengths), width, dtype=torch.bool)
    for r, values in enumerate(per_token):
        table[r, : len(values)] = torch.tensor(values, dtype=torch.float32)
        mask[r, : len(values)] = True
    weights = token_awr_weights(table, alpha, beta, mask=mask, clip=awr_clip)
    return [weights[r, :n].tolist() for r, n in enumerate(lengths)]


def zero_nonfinite(weights: list[list[float]], flagged: list[bool]) -> tuple[list[list[float]], int]:
    """``weights`` with every row that is ``flagged`` (its scores held NaN/inf) or holds a
    non-finite weight set to zeros, and how many rows that was (a NaN times 0 would still be NaN
    in the loss, so the row gets exact zeros)."""
    out, broken = [], 0
    for row, bad in zip(weights, flagged):
        if bad or not all(math.isfinite(v) for v in row):
            out.append([0.0] * len(row))
            broken += 1
        else:
            out.append(row)
    return out, broken
