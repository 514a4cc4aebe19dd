"""One RICOL iteration's data: the rollouts of pi_k in, the rows the update trains on out.

Read top to bottom, :func:`build_iteration` is the method::

    rows   <- the episodes pi_k played (or an offline trajectory dataset)
    1. reflect   the reflector writes hindsight feedback for every step     reflect_dataset
    2. score     log pi and log pi' of every state, without / with it      score_with_feedback
    3. estimate  the advantages (or the labels' sanity)                    add_advantages
    4. target    the weights the update trains toward                      training_weights

What each step does depends on the configuration -- the estimator, the in-context critic, the
loss -- and is looked up in three small tables (:data:`FEEDBACK_COLUMN`, :data:`SCORING`,
:data:`ESTIMATION`) instead of being branched on. The trainer
(:class:`~ricol_trl.trainer.RICOLTrainer`) collects the rollouts, calls :func:`build_iteration`,
saves the :class:`Iteration` it returns and trains on its rows.
"""

from __future__ import annotations

import time
import warnings
from dataclasses import dataclass, field
from typing import Any, Callable

import datasets
import torch

from .reflectors import ReflectionCache, reflect_dataset
from .ricl import add_advantages, score_with_feedback, score_with_feedback_and_teacher
from .scoring import ActionScorer
from .targets import WEIGHTS_COLUMN, training_weights, zero_nonfinite
from .trajectories import replace_columns

__all__ = ["Iteration", "Scorers", "build_iteration", "FEEDBACK_COLUMN", "SCORING", "ESTIMATION"]


@dataclass
class Scorers:
    """The scorers of one iteration.

    Attributes:
        policy: pi_k as it acts (the rollout's scorer).
        critic: the scorer of the target's forwards (in-context scoring, pi_k): ``policy`` itself
            when the two precisions agree, else a second scorer on the same model.
        icl_scorer: which model measures the in-context shift: ``"policy"`` (pi_k with feedback,
            the paper's critic) or ``"reference"`` (the model with its adapter disabled).
    """

    policy: ActionScorer
    critic: ActionScorer
    icl_scorer: str = "policy"


@dataclass
class Iteration:
    """What :func:`build_iteration` returns.

    Attributes:
        rows: the iteration's rows with every derived column, ``train_weights`` included.
        teacher: the self-distillation teacher over the vocabulary, one ``[n_tokens, V]`` tensor
            per row (``loss_type="self_distill"`` with a vocabulary ``distillation_mode``), else
            ``None``.
        times: seconds spent in ``time/reflect`` and ``time/score`` (scoring, estimation, targets).
        counts: the fault counts handed in (environment failures, NaN fallbacks while acting)
            plus ``nonfinite_rows``, the rows whose scores held NaN/inf (they train with weight 0).
    """

    rows: datasets.Dataset
    teacher: list[torch.Tensor] | None = None
    times: dict[str, float] = field(default_factory=dict)
    counts: dict[str, int] = field(default_factory=dict)


#: the column an estimator reads from the reflection: without it in the rows, the reflector runs
FEEDBACK_COLUMN = {"ricl": "feedback", "expert": "optimal_actions", "labels": "feedback_action"}


# ---------------------------------------------------------------------------- 1. reflect
def reflect(data: datasets.Dataset, args, reflector, cache: ReflectionCache | None) -> datasets.Dataset:
    """``data`` with the reflection's columns (:func:`reflect_dataset`), when the estimator reads
    a reflector and the rows do not already carry what it reads (an offline dataset may)."""
    needed = FEEDBACK_COLUMN.get(args.advantage_estimator)
    if needed is None or not len(data) or ("feedback" in data.column_names and needed in data.column_names):
        return data
    if cache is not None:   # room for a few iterations (or the whole offline dataset): memory stays flat
        cache.max_entries = max(cache.max_entries or 0, 2 * len(data) * args.num_feedback_samples)
    data = reflect_dataset(data, reflector, num_samples=args.num_feedback_samples, cache=cache,
                           progress=not args.disable_tqdm, max_feedback_chars=args.max_feedback_chars,
                           timeout=args.reflector_timeout, worker=args.reflector_worker)
    if cache is not None and args.durable_saves:   # a resumed run re-reads these answers instead of asking again
        cache.sync()
    return data


# ---------------------------------------------------------------------------- 2. score
def _no_scoring(data, args, scorers, recorded_policy):
    """The estimators that need no in-context scoring (the ceiling, the labels, the returns)."""
    return data, None


def _score_with_reference_critic(data, args, scorers, recorded_policy):
    """pi_k (as it acted, or scored now), then log pi and log pi' of the frozen base model: the
    target is pi_k tilted by the base model's in-context shift."""
    critic = scorers.critic
    policy = data["action_logprobs"] if recorded_policy else critic.score(data["prompt"], data["actions"]).logprobs.tolist()
    data = replace_columns(data, {"logprobs_policy": [list(map(float, row[: len(a)])) for row, a in zip(policy, data["actions"])]})
    with critic.reference():
        data = score_with_feedback(data, critic, feedback_position=args.feedback_position,
                                   token_level=False, progress=not args.disable_tqdm)
    return data, None


def _score_with_policy_critic(data, args, scorers, recorded_policy):
    """log pi and log pi' of pi_k itself (the paper's critic), per token for the token losses; the
    rollout's recorded log pi is reused when no token terms are wanted."""
    token_level = args.loss_type in ("token_awr", "self_distill")
    # full_logits / topk_logits distil toward pi' over the vocabulary: kept from the scoring pass
    keep_teacher = args.loss_type == "self_distill" and args.distillation_mode != "sampled_token"
    reuse = recorded_policy and not token_level
    if keep_teacher:
        return score_with_feedback_and_teacher(data, scorers.critic, feedback_position=args.feedback_position,
                                               progress=not args.disable_tqdm)
    scored = score_with_feedback(data, scorers.critic, feedback_position=args.feedback_position, token_level=token_level,
                                 progress=not args.disable_tqdm, base_column="action_logprobs" if reuse else None)
    return scored, None


#: (estimator, in-context critic) -> the scoring step; estimators other than "ricl" score nothing
SCORING: dict[tuple[str, str], Callable] = {
    ("ricl", "reference"): _score_with_reference_critic,
    ("ricl", "policy"): _score_with_policy_critic,
}


# ---------------------------------------------------------------------------- 3. estimate
def _check_labels(data, args, acted):
    """The ceiling and the labels take pi* straight from the reflection: check it has some, and
    keep pi_k as recorded while acting for the KL metrics."""
    estimator = args.advantage_estimator
    if estimator == "expert" and not any(data["optimal_actions"]):
        raise ValueError("advantage_estimator='expert' needs a reflector that reports optimal_actions "
                         "(a scripted expert such as BabyAIHindsightReflector); none of this iteration's steps has them")
    if estimator == "labels" and not any(a for labels in data["feedback_action"] for a in labels):
        raise ValueError("advantage_estimator='labels' needs a reflector that names actions (a scripted expert, the "
                         "trajectory reflector, or an LLM reflector with the hindsight prompt); none of this "
                         "iteration's steps has a recommended action")
    return replace_columns(data, {"logprobs_base": data["action_logprobs"]}) if acted else data


def _advantages(data, args, acted):
    """RICL's in-context advantages, or the baselines' return-based ones (:func:`add_advantages`)."""
    return add_advantages(data, args.advantage_estimator, beta=args.beta, baseline=args.monte_carlo_baseline,
                          gigpo_gamma=args.gigpo_gamma, gigpo_step_weight=args.gigpo_step_weight,
                          gigpo_mode=args.gigpo_mode, gigpo_anchor=args.gigpo_anchor)


#: estimator -> the estimation step
ESTIMATION: dict[str, Callable] = {"expert": _check_labels, "labels": _check_labels, "ricl": _advantages,
                                   "monte_carlo": _advantages, "rwr": _advantages, "gigpo": _advantages}


# ---------------------------------------------------------------------------- the iteration
def build_iteration(data: datasets.Dataset, args, *, reflector: Any, scorers: Scorers,
                    reflection_cache: ReflectionCache | None = None, acted: bool = True,
                    counts: dict[str, int] | None = None, iteration: int = 0) -> Iteration:
    """Reflect, score, estimate and weight one iteration's rows.

    Args:
        data: the iteration's trajectory rows (:mod:`ricol_trl.trajectories`): the rollouts of
            pi_k, or an offline dataset.
        args: the run's :class:`~ricol_trl.trainer.RICOLConfig`.
        reflector: the :class:`~ricol_trl.reflectors.Reflector` (``None`` for the return-based
            baselines, or rows that already carry their reflection).
        scorers: the iteration's :class:`Scorers`.
        reflection_cache: where reflections are kept across iterations and resumes.
        acted: whether ``data`` holds rows pi_k just played (their ``action_logprobs`` are pi_k's);
            ``False`` offline.
        counts: fault counts of the rollout, carried into the result.
        iteration: the iteration's number (for warnings).

    Returns an :class:`Iteration`.
    """
    counts = dict(counts or {})
    times = {}
    started = time.perf_counter()
    data = reflect(data, args, reflector, reflection_cache)   # rows as they are for the return-based estimators
    times["time/reflect"] = time.perf_counter() - started

    started = time.perf_counter()
    teacher, counts["nonfinite_rows"] = None, 0
    if len(data):
        # the rollout's log pi is pi_k's only when it was scored in the critic's precision
        recorded_policy = acted and scorers.critic is scorers.policy
        score = SCORING.get((args.advantage_estimator, scorers.icl_scorer), _no_scoring)
        data, teacher = score(data, args, scorers, recorded_policy)
        data = ESTIMATION[args.advantage_estimator](data, args, acted)
        weights = training_weights(data, estimator=args.advantage_estimator, loss_type=args.loss_type,
                                   alpha=args.alpha, beta=args.beta, awr_clip=args.awr_clip,
                                   base_anchor=args.base_anchor,
                                   completion_length=lambda action: len(scorers.policy.completion_ids(action)))
        # a row whose scores held NaN/inf trains with zero weight instead of a NaN loss
        flagged = data["nonfinite_scores"] if "nonfinite_scores" in data.column_names else [False] * len(data)
        weights, counts["nonfinite_rows"] = zero_nonfinite(weights, flagged)
        if counts["nonfinite_rows"]:
            warnings.warn(f"iteration {iteration}: {counts['nonfinite_rows']} rows with non-finite scores get zero weight")
        data = replace_columns(data, {WEIGHTS_COLUMN: weights})
    times["time/score"] = time.perf_counter() - started
    return Iteration(rows=data, teacher=teacher, times=times, counts=counts)
