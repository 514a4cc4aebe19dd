"""Advantage estimators: RICL's log-ratio advantages, the RICOL target, and the baselines.

Every function is a pure tensor function matching one equation of docs/method.md (sections 4-7)
line by line (the equation is written in its docstring). Notation, per state x over a finite
action set::

    pi(a|x)   base policy          logp_base = log pi,  renormalised over the K actions
    pi'(a|x)  in-context policy    logp_icl  = log pi', the same model with feedback f in the prompt

    rho(x, a)  = log pi'(a|x) - log pi(a|x)
    log Z(x)   = KL( pi(.|x) || pi'(.|x) ) = - sum_a pi(a|x) rho(x, a)
    A_hat(x,a) = beta * ( rho(x, a) + log Z(x) )                      E_{a~pi}[A_hat] = 0
    pi*(.|x)   ∝ pi^(1-alpha) pi'^alpha = pi exp(alpha A_hat / beta) / Z_alpha

**Padding.** Action sets of different sizes are padded to K with ``-inf`` log-probabilities (as
:class:`ricol_trl.scoring.ActionScores` does). Padded entries must be ``-inf`` in *both* inputs;
they get advantage ``0`` and target probability ``0``, and they contribute nothing to the sums
(``pi = 0`` there, and ``rho`` is set to 0 before multiplying, so there is no ``0 * inf``).

**Renormalisation.** Inputs must be log-probabilities whose exponentials sum to 1 within 1e-3 per
row (scorers renormalise in low precision). After that check each row is renormalised exactly
(``log_softmax``), so the identities above (zero mean, exp-tilt) hold to float precision.

Computations run in float32 at least (float64 inputs stay float64; the exp-weights of
:func:`token_awr_weights` and :func:`rwr_weights` are formed in float64 and returned in the input's
dtype), in log-space: the only exponentials are of log-probabilities (<= 0) or of quantities
shifted by their maximum. The functions compute targets for a loss: call them under
``torch.no_grad()`` (or on detached tensors).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any, Hashable, Sequence

import torch

__all__ = [
    "ricl_advantages",
    "ricl_target",
    "expert_target",
    "tilted_target",
    "token_ricl_advantages",
    "token_awr_weights",
    "monte_carlo_advantages",
    "rwr_weights",
    "gigpo_advantages",
    "GIGPO_MODES",
    "ESTIMATORS",
    "REFLECTED_ESTIMATORS",
    "POLICY_FREE_ESTIMATORS",
]

#: every advantage estimator: RICL's in-context advantage, the expert ceiling (no advantage: pi*
#: read off the scripted expert's optimal actions), plain distillation of the reflector's labels,
#: and the return-based baselines
ESTIMATORS = ("ricl", "expert", "labels", "monte_carlo", "rwr", "gigpo")
#: the estimators that read a reflector's answers (the others read returns only)
REFLECTED_ESTIMATORS = ("ricl", "expert", "labels")
#: the estimators whose target does not depend on the policy that played (pi* is the reflector's
#: labels or the expert's optimal actions), so an earlier iteration's target is still right later
POLICY_FREE_ESTIMATORS = ("expert", "labels")

#: Rows of exponentiated log-probabilities must sum to 1 within this tolerance.
PROB_SUM_ATOL = 1e-3


# ----------------------------------------------------------------------------------------------
# Validation helpers
# ----------------------------------------------------------------------------------------------


def _as_float(name: str, x: Any) -> torch.Tensor:
    """``x`` as a real floating tensor of at least float32 precision."""
    x = torch.as_tensor(x)
    if x.is_complex():
        raise TypeError(f"{name} must be a real tensor, got dtype {x.dtype}")
    return x.to(torch.promote_types(x.dtype, torch.float32) if x.is_floating_point() else torch.float32)


def _check_no_nan(name: str, x: torch.Tensor) -> None:
    if torch.isnan(x).any():
        index = tuple(torch.nonzero(torch.isnan(x))[0].tolist())
        raise ValueError(f"{name} contains NaN (first at index {index})")


def _check_finite(name: str, x: torch.Tensor) -> None:
    _check_no_nan(name, x)
    if torch.isinf(x).any():
        index = tuple(torch.nonzero(torch.isinf(x))[0].tolist())
        raise ValueError(f"{name} contains an infinite value (first at index {index})")


def _check_logprobs(name: str, logp: torch.Tensor, normalised: bool = True) -> None:
    """NaN, +inf, rows that are all -inf, rows whose probabilities do not sum to ~1 (only checked
    when ``normalised``)."""
    _check_no_nan(name, logp)
    if torch.isposinf(logp).any():
        index = tuple(torch.nonzero(torch.isposinf(logp))[0].tolist())
        raise ValueError(f"{name} contains +inf (first at index {index}); log-probabilities must be <= 0")
    empty = torch.isneginf(logp).all(dim=-1)
    if empty.any():
        index = tuple(torch.nonzero(empty)[0].tolist())
        raise ValueError(f"{name} has a row that is all -inf (row {index}): a state needs at least one action")
    if not normalised:
        return
    sums = logp.exp().sum(dim=-1)
    bad = (sums - 1.0).abs() > PROB_SUM_ATOL
    if bad.any():
        index = tuple(torch.nonzero(bad)[0].tolist())
        raise ValueError(
            f"{name} must hold log-probabilities renormalised over the action set: row {index} "
            f"exponentiates to a sum of {sums[index].item():.6g}, not 1 (tolerance {PROB_SUM_ATOL}); "
            "use ActionScores.logprobs or apply log_softmax over the actions"
        )


def _check_beta(beta: float) -> float:
    beta = float(beta)
    if not beta > 0 or not math.isfinite(beta):
        raise ValueError(f"beta must be a finite number > 0, got {beta}")
    return beta


def _check_alpha(alpha: float) -> float:
    alpha = float(alpha)
    if not (alpha >= 0.0 and math.isfinite(alpha)):  # also rejects NaN
        raise ValueError(f"alpha must be a finite number >= 0 (0 keeps pi, 1 copies pi', above 1 "
                         f"extrapolates past pi'), got {alpha}")
    return alpha


def _action_set_logprobs(
    logp_base: Any, logp_icl: Any, renormalise: bool = False
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Validate the action-set inputs; return renormalised ``(logp_base, logp_icl, pad)``.

    With ``renormalise=True`` the rows may be unnormalised log-scores (e.g.
    ``ActionScores.sequence_logprobs``): they are defined up to a constant per row and only their
    ``log_softmax`` is used, so adding a constant to a row changes nothing.

    ``logp_base`` is ``[N, K]`` (or ``[S, N, K]``), ``logp_icl`` is ``[N, K]`` or ``[S, N, K]``;
    ``pad`` is the boolean ``-inf`` mask broadcast to ``logp_icl``'s shape.
    """
    logp_base = _as_float("logp_base", logp_base)
    logp_icl = _as_float("logp_icl", logp_icl)
    dtype = torch.promote_types(logp_base.dtype, logp_icl.dtype)
    logp_base, logp_icl = logp_base.to(dtype), logp_icl.to(dtype)
    if logp_icl.dim() not in (2, 3):
        raise ValueError(f"logp_icl must be [N, K] or [S, N, K] (S feedback samples), got shape {tuple(logp_icl.shape)}")
    same = logp_base.shape == logp_icl.shape
    broadcast = logp_base.dim() == 2 and logp_icl.dim() == 3 and logp_base.shape == logp_icl.shape[1:]
    if not (same or broadcast):
        raise ValueError(
            f"shape mismatch: logp_base {tuple(logp_base.shape)} vs logp_icl {tuple(logp_icl.shape)}; "
            "expected both [N, K], both [S, N, K], or logp_base [N, K] with logp_icl [S, N, K]"
        )
    if renormalise and torch.isposinf(torch.cat([logp_base.flatten(), logp_icl.flatten()])).any():
        raise ValueError("logp_base/logp_icl contain +inf")
    _check_logprobs("logp_base", logp_base, normalised=not renormalise)
    _check_logprobs("logp_icl", logp_icl, normalised=not renormalise)
    pad = torch.isneginf(logp_base).expand_as(logp_icl)
    if (pad != torch.isneginf(logp_icl)).any():
        index = tuple(torch.nonzero(pad != torch.isneginf(logp_icl))[0].tolist())
        raise ValueError(
            "logp_base and logp_icl must be -inf (padding) at the same positions: the action set is the "
            f"same with and without feedback; they differ first at index {index}"
        )
    if pad.dim() == 3 and (pad != pad[:1]).any():
        raise ValueError("the -inf padding of a state must be the same in every feedback sample (axis 0)")
    return torch.log_softmax(logp_base, dim=-1), torch.log_softmax(logp_icl, dim=-1), pad


# ----------------------------------------------------------------------------------------------
# RICL over a finite action set
# ----------------------------------------------------------------------------------------------


def ricl_advantages(
    logp_base: Any, logp_icl: Any, beta: float = 1.0, average_samples: bool = True, renormalise: bool = False
) -> tuple[torch.Tensor, torch.Tensor]:
    """RICL advantages from the log-ratio of the in-context and the base policy (docs/method.md,
    section 4).

    ::

        rho(x, a)  = log pi'(a|x) - log pi(a|x)
        log Z(x)   = KL( pi(.|x) || pi'(.|x) ) = - sum_a pi(a|x) rho(x, a)
        A_hat(x,a) = beta * ( rho(x, a) + log Z(x) )            so that  sum_a pi(a|x) A_hat(x,a) = 0

    i.e. the advantage for which ``pi'(a|x) = pi(a|x) exp(A_hat(x,a) / beta) / Z(x)`` (the
    KL-regularised closed form; Theorem 4.1).

    Args:
        logp_base: ``[N, K]`` log pi(a|x) over each state's action set (``ActionScores.logprobs``
            without feedback), or ``[S, N, K]``.
        logp_icl: ``[N, K]`` log pi'(a|x) with the feedback in the prompt, or ``[S, N, K]`` for S
            feedback samples per state (``logp_base`` then is usually ``[N, K]``, broadcast).
        beta: the KL temperature (> 0); the advantages scale linearly with it.
        average_samples: with S samples, the estimate is the mean of the per-sample advantages
            (docs/method.md, section 4): ``A_bar = mean_s A_hat_s = beta * (mean_s rho_s +
            mean_s log Z_s)``, returned as ``[N, K]`` with ``log_z`` ``[N]``. ``False`` keeps the
            sample axis: ``[S, N, K]`` and ``[S, N]``.
        renormalise: accept unnormalised per-action log-scores (e.g. summed token log-probs) and
            renormalise each row over the action set first; the result is then invariant to adding
            a constant to any row. Default ``False``: rows must already sum to 1 (within 1e-3),
            which catches inputs that are not log-probabilities over the action set.

    Returns:
        ``(advantages, log_z)``: ``advantages`` ``[N, K]`` (0 at ``-inf`` padding), ``log_z``
        ``[N]``, the KL per state (>= 0).

    Raises:
        ValueError: shape mismatch, NaN, +inf, an all ``-inf`` row, a row whose probabilities do
            not sum to 1 within 1e-3, padding at different positions in the two inputs, ``beta <= 0``.
    """
    beta = _check_beta(beta)
    logp_base, logp_icl, pad = _action_set_logprobs(logp_base, logp_icl, renormalise)
    pi = logp_base.exp()                                                      # pi(a|x), 0 at padding
    rho = logp_icl.masked_fill(pad, 0.0) - logp_base.masked_fill(pad, 0.0)    # rho = log pi' - log pi
    log_z = -(pi * rho).sum(dim=-1)                                           # log Z = KL(pi || pi')
    advantages = torch.where(pad, 0.0, beta * (rho + log_z.unsqueeze(-1)))    # A = beta (rho + log Z)
    if advantages.dim() == 3 and average_samples:
        advantages, log_z = advantages.mean(dim=0), log_z.mean(dim=0)         # average over samples
    return advantages, log_z


def ricl_target(
    logp_base: Any, logp_icl: Any, alpha: float, return_log: bool = False, renormalise: bool = False
) -> torch.Tensor:
    """The RICOL trust-region target over the action set (docs/method.md, section 5).

    ::

        pi*(.|x) ∝ pi(.|x)^(1-alpha) * pi'(.|x)^alpha  =  pi(.|x) exp(alpha * A_hat / beta) / Z_alpha

    computed in log-space: ``log pi* = log_softmax((1 - alpha) log pi + alpha log pi')``. The second
    form follows from ``A_hat / beta = rho + log Z`` (:func:`ricl_advantages`): ``pi exp(alpha
    (rho + log Z)) ∝ pi (pi'/pi)^alpha``, the constant ``exp(alpha log Z)`` cancelling in the
    normalisation; the result is therefore independent of beta.

    Args:
        logp_base: ``[N, K]`` log pi (``-inf`` padding allowed, as in :func:`ricl_advantages`).
        logp_icl: ``[N, K]`` log pi', or ``[S, N, K]`` for S feedback samples: then ``log pi'`` is
            replaced by its mean over the samples (the normalised geometric mean of the pi'_s),
            which is the same as tilting pi with the sample-averaged ``A_bar``.
        alpha: ``>= 0``; ``alpha = 0`` returns pi, ``alpha = 1`` returns pi' (the trust region
            ``[0, 1]`` interpolates geometrically between them). ``alpha > 1`` steps further
            along the same advantage, ``pi exp(alpha A_hat / beta)``: a sharper target than pi'
            when the in-context shift is small.
        return_log: return ``log pi*`` instead of the probabilities.
        renormalise: accept unnormalised rows, as in :func:`ricl_advantages`.

    Returns:
        ``[N, K]`` target probabilities pi*(a|x) (rows sum to 1; 0 at padding), the weights of the
        weighted-NLL training rows.
    """
    alpha = _check_alpha(alpha)
    logp_base, logp_icl, pad = _action_set_logprobs(logp_base, logp_icl, renormalise)
    if logp_icl.dim() == 3:  # S feedback samples: mean log-probs (geometric means over samples)
        logp_icl = logp_icl.masked_fill(pad, 0.0).mean(dim=0)
        logp_base = logp_base.masked_fill(pad, 0.0).mean(dim=0) if logp_base.dim() == 3 else logp_base
        pad = pad[0]
    mixed = (1.0 - alpha) * logp_base.masked_fill(pad, 0.0) + alpha * logp_icl.masked_fill(pad, 0.0)
    log_target = torch.log_softmax(mixed.masked_fill(pad, -math.inf), dim=-1)  # (1-a) log pi + a log pi'
    return log_target if return_log else log_target.exp()


def tilted_target(logp_policy: Any, advantages: Any, alpha: float, beta: float = 1.0, *,
                  logp_base: Any = None, base_anchor: float = 0.0) -> torch.Tensor:
    """The RICOL target for a policy pi_k and advantages measured by another model (a frozen
    in-context critic, e.g. the base model with and without feedback)::

        pi*(.|x) ∝ pi_k(.|x)^(1 - eta) pi_base(.|x)^eta exp(alpha * A(x, .) / beta)

    the maximiser of E_pi[alpha A] - beta [(1 - eta) KL(pi || pi_k) + eta KL(pi || pi_base)]:
    ``eta = base_anchor`` is the share of the trust region measured from the base model instead of
    from pi_k. With ``eta = 0`` (default) it is pi_k exp(alpha A / beta), and with ``A`` from
    :func:`ricl_advantages` of pi_k itself this equals :func:`ricl_target`; with ``eta = 1`` it is
    the base tilted by the critic's shift, which does not depend on pi_k (with the reference
    critic and ``alpha = beta = 1``: the base model's own policy with the feedback in its prompt).

    Args:
        logp_policy: ``[N, K]`` log pi_k (``-inf`` padding allowed).
        advantages: ``[N, K]`` advantages over the same action sets (0 at padding).
        alpha: the step, ``>= 0``.
        beta: the temperature of the advantages.
        logp_base: ``[N, K]`` log pi_base over the same action sets (same padding); needed when
            ``base_anchor > 0``.
        base_anchor: ``eta`` in ``[0, 1]``.

    Returns ``[N, K]`` target probabilities (rows sum to 1; 0 at padding).
    """
    alpha, beta = _check_alpha(alpha), _check_beta(beta)
    if not (isinstance(base_anchor, (int, float)) and 0.0 <= float(base_anchor) <= 1.0):
        raise ValueError(f"base_anchor must be a number in [0, 1], got {base_anchor!r}")
    logp = _as_float("logp_policy", logp_policy)
    adv = _as_float("advantages", advantages)
    if logp.shape != adv.shape:
        raise ValueError(f"logp_policy {tuple(logp.shape)} and advantages {tuple(adv.shape)} differ in shape")
    pad = torch.isneginf(logp)
    _check_finite("advantages", adv.masked_fill(pad, 0.0))
    if base_anchor > 0:
        if logp_base is None:
            raise ValueError("base_anchor > 0 needs logp_base, the base model's log-probabilities of the same actions")
        base = _as_float("logp_base", logp_base)
        if base.shape != logp.shape:
            raise ValueError(f"logp_base {tuple(base.shape)} and logp_policy {tuple(logp.shape)} differ in shape")
        # the padding of both is -inf; elsewhere mix the two log-policies (0 * -inf would be NaN)
        logp = torch.where(pad, logp, (1.0 - base_anchor) * logp + base_anchor * base.masked_fill(pad, 0.0))
    return torch.log_softmax((logp + alpha * adv / beta).masked_fill(pad, -math.inf), dim=-1).exp()


def expert_target(optimal_actions: Sequence[Sequence[str]], action_sets: Sequence[Sequence[str]]) -> list[list[float]]:
    """The expert-distillation target::

        pi*(a|x) = 1[a in O(x)] / |O(x)|        O(x) = the planner's optimal actions at x

    Args:
        optimal_actions: per state, the optimal actions (a reflector's ``optimal_actions``).
        action_sets: per state, the action set the policy scores.

    Returns one list of K_x weights per state (summing to 1), all zeros for a state with no
    known optimal action in its set (it then adds nothing to the loss).
    """
    if len(optimal_actions) != len(action_sets):
        raise ValueError(f"{len(optimal_actions)} optimal-action sets for {len(action_sets)} states")
    out = []
    for optimal, actions in zip(optimal_actions, action_sets):
        hits = [a in set(optimal or ()) for a in actions]
        n = sum(hits)
        out.append([1.0 / n if hit else 0.0 for hit in hits] if n else [0.0] * len(actions))
    return out


# ----------------------------------------------------------------------------------------------
# RICL per token (free-text actions)
# ----------------------------------------------------------------------------------------------


def _token_inputs(logits_base: Any, logits_icl: Any, tokens: Any, mask: Any) -> tuple[torch.Tensor, ...]:
    logits_base = _as_float("logits_base", logits_base)
    logits_icl = _as_float("logits_icl", logits_icl)
    tokens = torch.as_tensor(tokens)
    if logits_base.dim() not in (2, 3):
        raise ValueError(f"logits_base must be [B, T, V] or [T, V], got shape {tuple(logits_base.shape)}")
    if logits_icl.shape != logits_base.shape:
        raise ValueError(f"shape mismatch: logits_base {tuple(logits_base.shape)} vs logits_icl {tuple(logits_icl.shape)}")
    if tokens.shape != logits_base.shape[:-1]:
        raise ValueError(
            f"shape mismatch: tokens {tuple(tokens.shape)} must be the logits' shape without the vocabulary "
            f"axis, {tuple(logits_base.shape[:-1])}"
        )
    if tokens.is_floating_point() or tokens.dtype == torch.bool:
        raise ValueError(f"tokens must be integer token ids, got dtype {tokens.dtype}")
    if mask is None:
        mask = torch.ones(tokens.shape, dtype=torch.bool)
    else:
        mask = torch.as_tensor(mask)
        if mask.shape != tokens.shape:
            raise ValueError(f"shape mismatch: mask {tuple(mask.shape)} vs tokens {tuple(tokens.shape)}")
        mask = mask.bool()
    mask = mask.to(logits_base.device)
    tokens = tokens.to(logits_base.device)
    vocab = logits_base.shape[-1]
    bad = mask & ((tokens < 0) | (tokens >= vocab))
    if bad.any():
        index = tuple(torch.nonzero(bad)[0].tolist())
        raise ValueError(f"tokens has an id outside 0..{vocab - 1} at unmasked position {index}: {tokens[index].item()}")
    # Masked positions are ignored: neutral logits there, and a valid index for the gather.
    logits_base = logits_base.masked_fill(~mask.unsqueeze(-1), 0.0)
    logits_icl = logits_icl.masked_fill(~mask.unsqueeze(-1), 0.0)
    for name, logits in (("logits_base", logits_base), ("logits_icl", logits_icl)):
        _check_no_nan(name, logits)
        if torch.isposinf(logits).any():
            raise ValueError(f"{name} contains +inf at an unmasked position")
        if torch.isneginf(logits).all(dim=-1).any():
            index = tuple(torch.nonzero(torch.isneginf(logits).all(dim=-1))[0].tolist())
            raise ValueError(f"{name} is all -inf over the vocabulary at position {index}")
    return logits_base, logits_icl, tokens.masked_fill(~mask, 0).long(), mask


def token_ricl_advantages(
    logits_base: Any, logits_icl: Any, tokens: Any, mask: Any = None, beta: float = 1.0
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Per-token RICL advantages of a sampled completion (docs/method.md, section 6).

    For the completion's tokens y_1..y_n::

        delta_i = log p'(y_i | x+f, y_<i) - log p(y_i | x, y_<i)
        log Z_i = KL( p(.|x, y_<i) || p'(.|x+f, y_<i) )   = sum_v p(v) (log p(v) - log p'(v)),  exact
        A_i     = beta * (delta_i + log Z_i)                 so that  E_{y_i ~ p}[A_i] = 0

    Args:
        logits_base: ``[B, T, V]`` (or ``[T, V]``) logits of the base prompt, position i predicting
            ``tokens[:, i]`` (already shifted; e.g. ``ActionScores.token_logits``).
        logits_icl: the same shape, with the feedback in the prompt.
        tokens: ``[B, T]`` (or ``[T]``) the completion's token ids.
        mask: ``[B, T]`` bool/0-1, ``True`` for real completion tokens (default: all). Masked
            positions are ignored (their tokens may be padding such as -100) and get 0 in all outputs.
        beta: the KL temperature (> 0).

    Returns:
        ``(advantages, delta, log_z)``, each ``[B, T]`` (or ``[T]``), 0 at masked positions.

    Vocabulary entries with ``-inf`` logits in the base model (``p(v) = 0``) add nothing to the
    KL; an entry that is ``-inf`` only under p' while p gives it mass makes the KL infinite and is
    reported as an error, as is a sampled token impossible under either model.
    """
    beta = _check_beta(beta)
    logits_base, logits_icl, tokens, mask = _token_inputs(logits_base, logits_icl, tokens, mask)
    logp = torch.log_softmax(logits_base, dim=-1)                                # log p(.|x, y_<i)
    logq = torch.log_softmax(logits_icl, dim=-1)                                 # log p'(.|x+f, y_<i)
    delta = (logq - logp).gather(-1, tokens.unsqueeze(-1)).squeeze(-1)           # delta_i
    p = logp.exp()
    log_z = (p * torch.where(p > 0, logp - logq, 0.0)).sum(dim=-1)               # log Z_i = KL(p || p')
    if not torch.isfinite(log_z).all() or not torch.isfinite(delta[mask]).all():
        raise ValueError(
            "logits_icl puts -inf where logits_base gives probability (infinite KL), or a token is "
            "impossible under one of the models"
        )
    advantages = beta * (delta + log_z)                                          # A_i = beta (delta_i + log Z_i)
    zero = torch.zeros((), dtype=advantages.dtype, device=advantages.device)
    return torch.where(mask, advantages, zero), torch.where(mask, delta, zero), torch.where(mask, log_z, zero)


def token_awr_weights(
    advantages: Any,
    alpha: float,
    beta: float = 1.0,
    mask: Any = None,
    clip: float | tuple[float | None, float | None] | None = 20.0,
    normalise: bool = True,
) -> torch.Tensor:
    """Clipped, batch-normalised per-token AWR weights (docs/method.md, section 6).

    ::

        w_i = exp(alpha * A_i / beta)                              (the exp-tilt of pi* per token)
        w_i <- w_i / mean_{j unmasked in the batch} w_j            (normalise: estimate of Z_alpha)
        w_i <- clip(w_i, min, max)

    Order: **normalise, then clip.** The batch mean of ``exp(alpha A / beta)`` over tokens sampled
    from p estimates ``Z_alpha = E_p[exp(alpha A / beta)]``, the normaliser of pi*; dividing by it
    makes the weights average 1 whatever the scale of the advantages. Clipping *after* that bounds
    every weight by ``max`` for sure; clipping first and normalising after would let a weight reach
    ``max / mean``, unbounded when most weights are tiny. The price is that the mean of the clipped
    weights can differ from 1 (it moves only through the clipped tokens). The normalisation is done
    in log-space, ``w_i = exp(z_i - logmeanexp(z))`` with ``z = alpha A / beta``, so large
    advantages do not overflow. Note the mean runs over all unmasked tokens of the batch passed
    in (per device under data parallelism).

    Args:
        advantages: ``[B, T]`` (any shape) per-token advantages, e.g. from
            :func:`token_ricl_advantages`.
        alpha: trust-region coefficient in ``[0, 1]`` (0 gives weights 1: plain NLL).
        beta: the KL temperature (> 0) the advantages were computed with.
        mask: same shape, ``True`` for real tokens (default: all); masked weights are 0 and are
            left out of the mean.
        clip: ``max`` (a number; AWR's default 20), ``(min, max)`` (either may be ``None``), or
            ``None`` for no clipping.
        normalise: divide by the batch mean as above (default); ``False`` returns the raw
            (clipped) ``exp(alpha A / beta)``.

    Returns:
        weights, the shape of ``advantages``.
    """
    alpha, beta = _check_alpha(alpha), _check_beta(beta)
    advantages = _as_float("advantages", advantages)
    if mask is None:
        mask = torch.ones(advantages.shape, dtype=torch.bool, device=advantages.device)
    else:
        mask = torch.as_tensor(mask, device=advantages.device)
        if mask.shape != advantages.shape:
            raise ValueError(f"shape mismatch: mask {tuple(mask.shape)} vs advantages {tuple(advantages.shape)}")
        mask = mask.bool()
    if not mask.any():
        raise ValueError("mask selects no token")
    _check_finite("advantages", advantages[mask])
    if clip is None:
        low, high = None, None
    elif isinstance(clip, (tuple, list)):
        if len(clip) != 2:
            raise ValueError(f"clip must be a number (max), a (min, max) pair or None, got {clip!r}")
        low, high = clip
    else:
        low, high = None, clip
    if (low is not None and not low >= 0) or (high is not None and not high > 0) or (
        low is not None and high is not None and low > high
    ):
        raise ValueError(f"clip must satisfy 0 <= min <= max and max > 0, got {clip!r}")
    # float64 for the log-space arithmetic: z can be large and z - logmeanexp(z) must stay exact
    z = torch.where(mask, alpha * advantages.double() / beta, -math.inf)        # log w_i = alpha A_i / beta
    if normalise:
        log_mean = torch.logsumexp(z.flatten(), dim=0) - math.log(int(mask.sum()))
        z = z - log_mean                                                         # w_i / mean_j w_j
    weights = z.exp()
    if low is not None or high is not None:
        weights = weights.clamp(min=low, max=high)                               # clip(w, min, max)
    weights = torch.where(mask, weights, 0.0).to(advantages.dtype)
    if not torch.isfinite(weights).all():
        raise ValueError("weights overflow; use normalise=True, a finite clip, or a smaller alpha / beta")
    return weights


# ----------------------------------------------------------------------------------------------
# Baselines: Monte-Carlo advantages, RWR, exact key-door advantages
# ----------------------------------------------------------------------------------------------


def _returns_vector(returns: Any) -> torch.Tensor:
    returns = _as_float("returns", returns)
    if returns.dim() != 1:
        raise ValueError(f"returns must be 1-D [N] (one return-to-go per step), got shape {tuple(returns.shape)}")
    if returns.numel() == 0:
        raise ValueError("returns is empty")
    _check_finite("returns", returns)
    return returns


def _hashable_id(state_id: Any) -> Hashable:
    """Dict states (``info["state"]``) become sorted item tuples; lists become tuples."""
    if isinstance(state_id, Mapping):
        return tuple(sorted((k, _hashable_id(v)) for k, v in state_id.items()))
    if isinstance(state_id, (list, tuple)):
        return tuple(_hashable_id(v) for v in state_id)
    if isinstance(state_id, torch.Tensor):
        return _hashable_id(state_id.tolist())
    return state_id


def _group_index(name: str, ids: Sequence[Hashable] | torch.Tensor, n: int) -> tuple[torch.Tensor, int]:
    """``(group [n], number of groups)``: the index of each entry's id among the distinct ids, in
    order of first appearance (dicts and lists are made hashable by :func:`_hashable_id`)."""
    ids = ids.tolist() if isinstance(ids, torch.Tensor) else list(ids)
    if len(ids) != n:
        raise ValueError(f"shape mismatch: {name} has {len(ids)} entries, returns has {n}")
    groups: dict[Hashable, int] = {}
    try:
        group = torch.tensor([groups.setdefault(_hashable_id(s), len(groups)) for s in ids], dtype=torch.long)
    except TypeError as error:
        raise ValueError(f"{name} must be hashable (or dicts/lists of hashables): {error}") from error
    return group, len(groups)


def _group_normalised(values: torch.Tensor, group: torch.Tensor, n_groups: int, std: bool,
                      epsilon: float = 1e-6) -> torch.Tensor:
    """``(x - mean_g x) / F_g`` for every entry x of group g, with ``F_g = std_g + epsilon`` (the
    unbiased standard deviation) when ``std`` and the group has two entries or more, else 1."""
    zeros = torch.zeros(n_groups, dtype=values.dtype)
    counts = zeros.index_add(0, group, torch.ones_like(values))
    centred = values - (zeros.index_add(0, group, values) / counts)[group]        # x - mean_g x
    if not std:
        return centred
    variance = zeros.index_add(0, group, centred * centred) / (counts - 1).clamp(min=1)
    scale = torch.where(counts > 1, variance.sqrt() + epsilon, torch.ones_like(variance))
    return centred / scale[group]                                                # / (std_g + eps)


def monte_carlo_advantages(
    returns: Any, baseline: str | None = "batch", state_ids: Sequence[Hashable] | torch.Tensor | None = None
) -> torch.Tensor:
    """Monte-Carlo advantages: return-to-go minus a baseline (docs/method.md, section 7).

    ::

        G_t = sum_{t' >= t} gamma^(t'-t) r_t'        (the dataset's ``return_to_go`` column)
        baseline="batch":  A_t = G_t - mean_j G_j
        baseline="state":  A_t = G_t - mean_{j : s_j = s_t} G_j
        baseline=None:     A_t = G_t

    ``"state"`` estimates ``A(s, a) = Q(s, a) - V(s)`` with the mean return of the visits to the
    same state as ``V(s)``. The visit's own return is part of its state's mean, so for a state
    visited n times ``A_t = (n-1)/n * (G_t - mean_{j != t, s_j = s_t} G_j)``: shrunk towards 0 by
    ``(n-1)/n``, and exactly 0 for a state visited once. The per-state advantages sum to 0 over
    each state's visits, the batch ones over the batch (a single baseline for every state, so
    ``A_t`` also carries ``V(s_t) - mean V``). Either needs many returns per state to be accurate:
    the noise the paper contrasts RICL with.

    Args:
        returns: ``[N]`` return-to-go of each step.
        baseline: ``"batch"``, ``"state"`` or ``None``.
        state_ids: for ``"state"``, one hashable id per step (e.g. the ``state`` dicts of the key-door
            task, which are made hashable, or a tensor of ints).

    Returns:
        ``[N]`` advantages.
    """
    returns = _returns_vector(returns)
    if baseline is None:
        return returns.clone()
    if baseline == "batch":
        return returns - returns.mean()
    if baseline != "state":
        raise ValueError(f"baseline must be 'batch', 'state' or None, got {baseline!r}")
    if state_ids is None:
        raise ValueError("state_ids is required for baseline='state' (one id per step)")
    group, n_groups = _group_index("state_ids", state_ids, returns.numel())
    return _group_normalised(returns, group, n_groups, std=False)                # G_t - mean of its state


def rwr_weights(returns: Any, beta: float = 1.0, normalise: bool | str = True) -> torch.Tensor:
    """Reward-weighted regression weights, no credit assignment (docs/method.md, section 7).

    ::

        w_t = exp(G_t / beta)
        normalise=True / "mean":  w_t = exp(G_t/beta - logmeanexp_j(G_j/beta))   (mean 1)
        normalise="max":          w_t = exp((G_t - max_j G_j) / beta)            (max 1)
        normalise=False:          w_t = exp(G_t / beta)                          (raw)

    The normalised forms subtract the maximum inside (``logsumexp``), so they never overflow;
    the raw form raises ``ValueError`` when it would.

    Args:
        returns: ``[N]`` return (or return-to-go) of each step.
        beta: temperature (> 0).
        normalise: see above.

    Returns:
        ``[N]`` weights.
    """
    beta = _check_beta(beta)
    returns = _returns_vector(returns)
    z = returns.double() / beta                                                  # log w_t = G_t / beta
    if normalise is True or normalise == "mean":
        z = z - (torch.logsumexp(z, dim=0) - math.log(z.numel()))
    elif normalise == "max":
        z = z - z.max()
    elif normalise is not False and normalise is not None:
        raise ValueError(f"normalise must be True/'mean', 'max' or False, got {normalise!r}")
    weights = z.exp().to(returns.dtype)
    if not torch.isfinite(weights).all():
        raise ValueError("exp(returns / beta) overflows; use normalise=True or 'max', or a larger beta")
    return weights


#: GiGPO's normalisations (verl-agent's ``algorithm.gigpo.mode``): divide the centred returns by
#: the group's standard deviation (+ epsilon), or only centre them (the no-std option).
GIGPO_MODES = ("mean_std_norm", "mean_norm")


def gigpo_advantages(
    rewards: Any,
    episode_ids: Sequence[Hashable],
    steps: Sequence[int] | torch.Tensor,
    group_ids: Sequence[Hashable],
    anchor_ids: Sequence[Hashable],
    gamma: float = 0.95,
    step_weight: float = 1.0,
    mode: str = "mean_std_norm",
    epsilon: float = 1e-6,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """GiGPO's group-in-group advantages (Feng et al. 2025; docs/method.md, section 7).

    Episodes that share a group id (started from the same initial state: same environment, same
    reset seed) form an episode group G; within it, every visit to the same anchor state s forms
    an anchor group S(s), whichever episode and step it came from (a state visited twice in one
    episode puts two returns into its group)::

        R_i      = sum_t r_t^i                                     episode i's return (undiscounted)
        A_E(i)   = (R_i - mean_{j in G} R_j) / F({R_j : j in G})     episode-level advantage
        G_t^i    = sum_{t' >= t} gamma^(t'-t) r_t'^i                discounted return-to-go
        A_S(i,t) = (G_t^i - mean_{(j,u) in S(s_t^i)} G_u^j) / F({G_u^j : (j,u) in S(s_t^i)})
        A(i,t)   = A_E(i) + step_weight * A_S(i,t)

        F(X) = std(X) + epsilon    mode="mean_std_norm"   (std unbiased, as torch.std)
        F(X) = 1                   mode="mean_norm"       (the no-std option)

    A group of one (a singleton anchor group, or an episode alone in its group) has F = 1 and its
    own value as mean, hence advantage 0 at that level. verl-agent's code gives a lone *episode*
    mean 0 instead (it keeps its raw return); here both levels follow the equations above.

    Args:
        rewards: ``[N]`` reward r_t of each step (rows in any order).
        episode_ids: one id per step: the steps of an episode share it.
        steps: the step index t of each row within its episode (orders the discounting).
        group_ids: one id per step, the same for every step of an episode (e.g. ``(env_id,
            seed)``): episodes with the same id form an episode group.
        anchor_ids: one hashable id per step naming the state the action was taken in (the
            observation text, or the true state; dicts and lists are made hashable).
        gamma: discount of the step-level returns-to-go, in ``[0, 1]`` (verl-agent: 0.95).
        step_weight: weight ``w >= 0`` of the step-level term (verl-agent's ``step_advantage_w``, 1).
        mode: one of :data:`GIGPO_MODES`.
        epsilon: added to the standard deviation (verl-agent: 1e-6).

    Returns:
        ``(advantages, episode_advantages, step_advantages)``, each ``[N]`` in the input's row
        order (``episode_advantages`` repeats A_E(i) on every step of episode i).
    """
    rewards = _returns_vector(rewards)
    dtype, rewards, n = rewards.dtype, rewards.double(), rewards.numel()
    gamma, step_weight, epsilon = float(gamma), float(step_weight), float(epsilon)
    if not 0.0 <= gamma <= 1.0:
        raise ValueError(f"gamma must be in [0, 1], got {gamma}")
    if not (step_weight >= 0.0 and math.isfinite(step_weight)):
        raise ValueError(f"step_weight must be a finite number >= 0, got {step_weight}")
    if not (epsilon > 0.0 and math.isfinite(epsilon)):
        raise ValueError(f"epsilon must be a finite number > 0, got {epsilon}")
    if mode not in GIGPO_MODES:
        raise ValueError(f"mode must be one of {GIGPO_MODES}, got {mode!r}")
    episode, n_episodes = _group_index("episode_ids", episode_ids, n)
    group, _ = _group_index("group_ids", group_ids, n)
    anchor, _ = _group_index("anchor_ids", anchor_ids, n)
    steps = torch.as_tensor(steps.tolist() if isinstance(steps, torch.Tensor) else list(steps), dtype=torch.long)
    if steps.numel() != n:
        raise ValueError(f"shape mismatch: steps has {steps.numel()} entries, returns has {n}")
    # episode e's group, checked to be one per episode
    episode_group = torch.full((n_episodes,), -1, dtype=torch.long).scatter_(0, episode, group)
    if (episode_group[episode] != group).any():
        row = int(torch.nonzero(episode_group[episode] != group)[0])
        raise ValueError(f"the steps of an episode must share one group id: row {row} differs from its episode's")

    # R_i, and G_t^i by the recursion G_t = r_t + gamma G_{t+1} over each episode's steps in order
    returns = torch.zeros(n_episodes, dtype=rewards.dtype).index_add(0, episode, rewards)
    to_go = torch.zeros_like(rewards)
    order = sorted(range(n), key=lambda r: (int(episode[r]), int(steps[r])))
    following: dict[int, tuple[int, float]] = {}                         # episode -> (step, G) after it
    for r in reversed(order):
        e, t = int(episode[r]), int(steps[r])
        if e in following and following[e][0] == t:
            raise ValueError(f"episode {list(episode_ids)[r]!r} has two rows for step {t}")
        to_go[r] = rewards[r] + gamma * following.get(e, (None, 0.0))[1]
        following[e] = (t, float(to_go[r]))

    std = mode == "mean_std_norm"
    _, episode_group_index = torch.unique(episode_group, return_inverse=True)
    episode_level = _group_normalised(returns, episode_group_index, int(episode_group_index.max()) + 1, std, epsilon)
    # anchor groups live inside episode groups: key = (episode group, anchor state)
    step_group, n_step_groups = _group_index("anchor groups", list(zip(group.tolist(), anchor.tolist())), n)
    step_level = _group_normalised(to_go, step_group, n_step_groups, std, epsilon)
    episode_advantages = episode_level[episode]
    advantages = episode_advantages + step_weight * step_level                 # A = A_E + w A_S
    return advantages.to(dtype), episode_advantages.to(dtype), step_level.to(dtype)
