"""RICL over a trajectory dataset: score every state again with its feedback, then estimate
advantages.

Two steps, each adding documented columns to the ``datasets.Dataset`` (so every stage can be
saved, inspected and reloaded):

1. :func:`score_with_feedback` -- after :func:`ricol_trl.reflectors.reflect_dataset` has added a
   ``feedback`` column (a list of S feedback samples per step, ``""`` for none), score each state
   without feedback (pi) and with each sample inserted in its prompt (pi'), with the same scorer.
   Adds:

   =====================  ======================  =============================================
   column                 type                    meaning
   =====================  ======================  =============================================
   logprobs_base          list[float32] ``[K]``   log pi(a|x) over the action set
   logprobs_icl           list[list[float32]]     log pi'(a|x+f_s) per sample s (``[S][K]``); equal
                                                  to ``logprobs_base`` for an empty sample
   completion_ids         list[int32]             tokens of the taken action (+ end of turn)
   token_logprobs_base    list[float32]           log p(y_i | x, y_<i) of the taken action
   token_delta            list[list[float32]]     per sample: log p'(y_i) - log p(y_i)
   token_log_z            list[list[float32]]     per sample: KL(p(.|x,y_<i) || p'(.|x+f,y_<i))
                                                  over the whole vocabulary
   =====================  ======================  =============================================

   Steps whose every sample is empty get pi' = pi, hence zero advantage (docs/method.md,
   sections 3-4).

2. :func:`add_advantages` -- the estimators of :mod:`ricol_trl.advantages` applied per row:
   ``advantages`` (``[K]``, averaged over samples), ``log_z``, ``advantage`` (of the taken action) and
   ``token_advantages`` (``beta * (delta + log_z)`` averaged over samples) for ``"ricl"``; the
   Monte-Carlo and RWR baselines fill ``advantage`` from the returns, GiGPO from the rewards of
   groups of episodes that share their reset seed.
"""

from __future__ import annotations

import json
from typing import Sequence

import datasets
import torch

from .advantages import ESTIMATORS, gigpo_advantages, monte_carlo_advantages, ricl_advantages, token_ricl_advantages
from .prompts import with_feedback
from .scoring import ActionScorer, uniform_logprobs, unusable_scores
from .trajectories import replace_columns

__all__ = ["score_with_feedback", "score_with_feedback_and_teacher", "add_advantages", "ESTIMATORS", "GIGPO_ANCHORS", "TEACHER_DTYPE"]

#: What identifies GiGPO's anchor states: the ``observation`` text (what the policy sees, GiGPO's
#: own choice), or the true ``state`` (the ``env_state`` column without its step counter).
GIGPO_ANCHORS = ("observation", "state")
#: Storage of the self-distillation teacher's vocabulary log-probs (:func:`score_with_feedback`'s
#: ``teacher_logprobs``): half of float32's memory, ample for values in [TEACHER_FLOOR, 0].
TEACHER_DTYPE = torch.float16
TEACHER_FLOOR = -1e4


def score_with_feedback(
    dataset: datasets.Dataset,
    scorer: ActionScorer,
    feedback_column: str = "feedback",
    feedback_position: str = "after_observation",
    token_level: bool = True,
    chunk_size: int = 64,
    progress: bool = True,
    base_column: str | None = None,
) -> datasets.Dataset:
    """Add pi and pi' log-probabilities (per action and per token) to ``dataset``.

    Args:
        dataset: trajectory rows with a ``feedback`` column (list of strings per row).
        scorer: the :class:`~ricol_trl.scoring.ActionScorer` of the current policy; the same
            scorer scores both prompts so pi and pi' differ only by the feedback text.
        feedback_column: the column holding the feedback samples.
        feedback_position: where feedback goes in the prompt (see :mod:`ricol_trl.prompts`).
        token_level: also compute the taken action's per-token delta and exact KL (needs the
            logits of that action's tokens; the other actions' logits are dropped at once).
        chunk_size: rows scored per call (bounds memory).
        progress: show a progress bar over rows.
        base_column: take log pi from this column instead of scoring the plain prompts again
            (the rollout's ``action_logprobs`` when the policy has not changed since it acted:
            a third less scoring). Only with ``token_level=False`` (the token terms need the
            base logits); ``token_logprobs_base`` is then left empty.

    Scores holding NaN (a broken forward) never reach the advantages: a row whose log pi is
    unusable keeps a uniform pi and pi' = pi, an unusable pi' sample counts as no feedback, and
    the boolean column ``nonfinite_scores`` marks such rows (the trainer gives them zero weight).
    :func:`score_with_feedback_and_teacher` also returns pi' over the vocabulary.
    """
    return _score(dataset, scorer, feedback_column, feedback_position, token_level, chunk_size, progress,
                  base_column, teacher=False)[0]


def score_with_feedback_and_teacher(
    dataset: datasets.Dataset,
    scorer: ActionScorer,
    feedback_column: str = "feedback",
    feedback_position: str = "after_observation",
    chunk_size: int = 64,
    progress: bool = True,
) -> tuple[datasets.Dataset, list[torch.Tensor]]:
    """:func:`score_with_feedback` (token level) and, per row, the taken action's per-token
    log-probs of pi' over the whole vocabulary, ``[n_tokens, vocab]`` in :data:`TEACHER_DTYPE`
    (the ``full_logits``/``top-k`` self-distillation teacher): ``log_softmax(mean_s log p'_s)``,
    the normalised geometric mean over the feedback samples, an empty or unusable sample counting
    as pi' = pi. The logits are the ones the token terms use, so this costs no forward, only the
    memory of the returned tensors."""
    return _score(dataset, scorer, feedback_column, feedback_position, True, chunk_size, progress, None, teacher=True)


def _score(dataset, scorer, feedback_column, feedback_position, token_level, chunk_size, progress, base_column,
           teacher: bool) -> tuple[datasets.Dataset, list[torch.Tensor]]:
    """Score every row's plain prompt and its prompts with feedback, chunk by chunk: the scored
    dataset and, with ``teacher``, the vocabulary teachers (:func:`_row_scores` per row)."""
    if base_column is not None and token_level:
        raise ValueError("base_column needs token_level=False: the per-token terms need the base logits")
    for column in ("prompt", "actions", "action_index", feedback_column):
        if column not in dataset.column_names:
            raise ValueError(f"score_with_feedback needs the column {column!r}; run the reflector first" if column == feedback_column else f"dataset has no column {column!r}")
    prompts, action_sets, taken = dataset["prompt"], dataset["actions"], dataset["action_index"]
    feedbacks = dataset[feedback_column]
    base_values = dataset[base_column] if base_column is not None else None
    if any(not actions for actions in action_sets):
        raise ValueError("score_with_feedback needs a finite action set on every row (free-text rows have none)")
    columns: dict[str, list] = {name: [] for name in ROW_SCORE_COLUMNS}
    teachers: list[torch.Tensor] = []
    bar = _progress_bar(len(dataset), "scoring with feedback") if progress else None
    try:
        for start in range(0, len(dataset), chunk_size):
            rows = range(start, min(start + chunk_size, len(dataset)))
            # the taken action (or action 0 for an unmatched free-text answer) carries token terms
            keep = [max(taken[i], 0) for i in rows]
            items = [(j, s, text) for j, i in enumerate(rows) for s, text in enumerate(feedbacks[i]) if text]
            icl_prompts = [with_feedback(prompts[rows[j]], text, feedback_position) for j, _, text in items]
            icl_actions = [action_sets[rows[j]] for j, _, _ in items]
            icl_keep = [keep[j] for j, _, _ in items]
            if base_column is None:
                # one call for both prompts of a state: the scorer runs the tokens they share once
                scored = scorer.score([prompts[i] for i in rows] + icl_prompts,
                                      [action_sets[i] for i in rows] + icl_actions,
                                      return_logits=keep + icl_keep if token_level else False)
                base, icl = scored.rows(0, len(rows)), scored.rows(len(rows), len(rows) + len(items))
            else:
                base = _recorded_scores(scorer, [base_values[i] for i in rows], [action_sets[i] for i in rows])
                icl = scorer.score(icl_prompts, icl_actions, return_logits=icl_keep if token_level else False) if items else None
            samples_of: dict[int, list[tuple[int, int]]] = {}   # row of the chunk -> (sample, its score's index)
            for n, (j, s, _) in enumerate(items):
                samples_of.setdefault(j, []).append((s, n))
            for j, i in enumerate(rows):
                values, row_teacher = _row_scores(base, icl, j, keep[j], len(action_sets[i]), max(len(feedbacks[i]), 1),
                                                  samples_of.get(j, []), token_level, teacher)
                for name, value in values.items():
                    columns[name].append(value)
                if teacher:
                    teachers.append(row_teacher)
            if bar is not None:
                bar.update(len(rows))
    finally:
        if bar is not None:
            bar.close()
    return replace_columns(dataset, columns), teachers


#: the columns :func:`score_with_feedback` adds (or replaces)
ROW_SCORE_COLUMNS = ("logprobs_base", "logprobs_icl", "completion_ids", "token_logprobs_base", "token_delta",
                     "token_log_z", "nonfinite_scores")


def _row_scores(base, icl, j: int, k: int, width: int, samples: int, sample_scores: list[tuple[int, int]],
                token_level: bool, teacher: bool) -> tuple[dict, torch.Tensor | None]:
    """One row's :data:`ROW_SCORE_COLUMNS` values from its scores in the chunk: ``base`` (row
    ``j``, taken action ``k``, ``width`` actions) and ``icl`` (its feedback samples, ``(sample,
    index in icl)``), and its vocabulary teacher when ``teacher``. An unusable log pi keeps a
    uniform pi and pi' = pi; an unusable pi' sample counts as no feedback; either marks the row."""
    base_lp = base.logprobs[j, :width]
    broken = unusable_scores(base_lp)
    if broken:   # no usable log pi: the row keeps a uniform pi and pi' = pi (zero advantage)
        base_lp = uniform_logprobs(width)
    icl_lp = [base_lp] * samples
    n_tokens = len(base.completion_ids[j][k])
    deltas = [torch.zeros(n_tokens)] * samples
    log_zs = [torch.zeros(n_tokens)] * samples
    teacher_logits = [base.token_logits[j][k]] * samples if teacher else []
    for s, n in sample_scores if not broken else []:
        if unusable_scores(icl.logprobs[n, :width]):
            broken = True   # this sample's pi' is unusable: it counts as no feedback
            continue
        icl_lp[s] = icl.logprobs[n, :width]
        if token_level:
            _, delta, log_z = token_ricl_advantages(base.token_logits[j][k], icl.token_logits[n][k],
                                                     torch.tensor(base.completion_ids[j][k]))
            if bool(torch.isfinite(delta).all()) and bool(torch.isfinite(log_z).all()):
                deltas[s], log_zs[s] = delta, log_z
                if teacher:
                    teacher_logits[s] = icl.token_logits[n][k]
            else:
                broken = True
    values = {
        "logprobs_base": base_lp.tolist(), "logprobs_icl": [lp.tolist() for lp in icl_lp],
        "completion_ids": base.completion_ids[j][k],
        "token_logprobs_base": base.token_logprobs[j][k].tolist() if base.token_logprobs else [],
        "token_delta": [d.tolist() for d in deltas] if token_level else [],
        "token_log_z": [z.tolist() for z in log_zs] if token_level else [],
        "nonfinite_scores": broken,
    }
    return values, (_teacher_logprobs(teacher_logits) if teacher else None)


def _progress_bar(total: int, desc: str):
    from tqdm.auto import tqdm

    return tqdm(total=total, desc=desc, unit="step")


def _teacher_logprobs(logits: Sequence[torch.Tensor]) -> torch.Tensor:
    """``log_softmax(mean_s log_softmax(logits_s))`` over the vocabulary, ``[n_tokens, vocab]`` in
    :data:`TEACHER_DTYPE`, floored at :data:`TEACHER_FLOOR` (float16 holds log-probs to about
    5e-4 of their value; a finite floor keeps ``exp(t) * (t - s)`` from meeting ``0 * inf``) and
    NaN-free (a row with unusable scores trains with weight 0, but must not carry NaN)."""
    logp = torch.stack([torch.log_softmax(x.float(), dim=-1) for x in logits]).mean(0)
    logp = torch.log_softmax(logp, dim=-1) if len(logits) > 1 else logp
    return torch.nan_to_num(logp, nan=0.0).clamp(min=TEACHER_FLOOR, max=0.0).to(TEACHER_DTYPE)


def _recorded_scores(scorer: ActionScorer, logprobs: Sequence[Sequence[float]], action_sets: Sequence[Sequence[str]]):
    """An :class:`~ricol_trl.scoring.ActionScores` stand-in holding recorded log pi."""
    from .scoring import ActionScores

    width = max(len(a) for a in action_sets)
    values = torch.full((len(action_sets), width), float("-inf"))
    for b, (lp, actions) in enumerate(zip(logprobs, action_sets)):
        if len(lp) != len(actions):
            raise ValueError(f"recorded log-probs have {len(lp)} entries for {len(actions)} actions")
        values[b, : len(lp)] = torch.tensor(lp)
    return ActionScores(logprobs=values, sequence_logprobs=values, token_logprobs=[],
                        completion_ids=[[scorer.completion_ids(a) for a in actions] for actions in action_sets],
                        actions=[list(a) for a in action_sets], token_logits=None)


def add_advantages(
    dataset: datasets.Dataset,
    estimator: str = "ricl",
    beta: float = 1.0,
    baseline: str | None = "batch",
    gigpo_gamma: float = 0.95,
    gigpo_step_weight: float = 1.0,
    gigpo_mode: str = "mean_std_norm",
    gigpo_anchor: str = "observation",
) -> datasets.Dataset:
    """Add advantage columns with one of :data:`ESTIMATORS` (all but ``"expert"``, which has none).

    * ``"ricl"`` (needs :func:`score_with_feedback`'s columns): per row
      ``advantages`` = beta (rho + log Z) over the action set averaged over feedback samples,
      ``log_z`` (averaged), ``advantage`` (the taken action's entry), ``token_advantages``
      = beta (delta_i + log Z_i) averaged over samples, and, with the token columns,
      ``token_logprobs_icl`` = log p(y_i) + mean_s delta_i,s, the mean over samples of the taken
      action's token log-probs with feedback (the self-distillation teacher's).
    * ``"monte_carlo"``: ``advantage`` = return-to-go minus a baseline (``"batch"`` mean or the
      mean over rows of the same ``observation`` text, ``"state"``; ``None`` for none).
    * ``"rwr"``: ``advantage`` = the return-to-go G it weighs by (reward-weighted regression has
      no baseline: :mod:`ricol_trl.targets` turns it into the weight exp(G / beta) / mean).
    * ``"gigpo"``: ``advantage`` = GiGPO's A_E + w A_S (:func:`ricol_trl.advantages.gigpo_advantages`,
      ``gigpo_gamma``, ``gigpo_step_weight`` = w, ``gigpo_mode``), with ``episode_advantage`` and
      ``step_advantage`` beside it. Episode groups are the episodes with the same ``env_id`` and
      ``seed`` (an episode without a seed, ``-1``, is a group of its own); anchor states are
      keyed by ``gigpo_anchor`` (:data:`GIGPO_ANCHORS`): the ``observation`` text, or the true
      state (``env_state`` without its ``"step"`` counter), which tells apart states that look
      the same (two cells with the same view) but needs an environment that reports its state.
    """
    if estimator == "expert":
        raise ValueError("the 'expert' estimator has no advantage columns: its target is read off the reflector's "
                         "optimal_actions (ricol_trl.targets.training_weights)")
    if estimator not in ESTIMATORS:
        raise ValueError(f"estimator must be one of {ESTIMATORS}, got {estimator!r}")
    if not beta > 0:
        raise ValueError(f"beta must be > 0, got {beta}")
    if estimator == "gigpo":
        return _add_gigpo(dataset, gigpo_gamma, gigpo_step_weight, gigpo_mode, gigpo_anchor)
    if estimator == "monte_carlo":
        state_ids = dataset["observation"] if baseline == "state" else None
        values = monte_carlo_advantages(dataset["return_to_go"], baseline=baseline, state_ids=state_ids)
        return replace_columns(dataset, {"advantage": values.tolist()})
    if estimator == "rwr":
        return replace_columns(dataset, {"advantage": [float(g) for g in dataset["return_to_go"]]})

    for column in ("logprobs_base", "logprobs_icl"):
        if column not in dataset.column_names:
            raise ValueError(f"the 'ricl' estimator needs the column {column!r}: run score_with_feedback first")
    advantages, log_zs, taken_values, token_values, token_icl = [], [], [], [], []
    column = lambda name: dataset[name] if name in dataset.column_names else [None] * len(dataset)  # noqa: E731
    for base, icl, index, deltas, token_log_z, token_base in zip(
        dataset["logprobs_base"], dataset["logprobs_icl"], dataset["action_index"],
        column("token_delta"), column("token_log_z"), column("token_logprobs_base"),
    ):
        base_t = torch.tensor([base])                    # [1, K]
        icl_t = torch.tensor(icl)[:, None, :]            # [S, 1, K]
        a, log_z = ricl_advantages(base_t, icl_t, beta=beta)
        advantages.append(a[0].tolist())
        log_zs.append(float(log_z[0]))
        taken_values.append(float(a[0, index]) if index >= 0 else 0.0)
        if deltas:
            token_a = beta * (torch.tensor(deltas) + torch.tensor(token_log_z))  # [S, T]
            token_values.append(token_a.mean(0).tolist())
        else:
            token_values.append([])
        if deltas and token_base:   # log p'(y_i) = log p(y_i) + delta_i, averaged over the samples
            token_icl.append((torch.tensor(token_base) + torch.tensor(deltas).mean(0)).tolist())
        else:
            token_icl.append([])
    return replace_columns(dataset, {"advantages": advantages, "log_z": log_zs, "advantage": taken_values,
                                     "token_advantages": token_values, "token_logprobs_icl": token_icl})


def _add_gigpo(dataset: datasets.Dataset, gamma: float, step_weight: float, mode: str, anchor: str) -> datasets.Dataset:
    """The ``"gigpo"`` branch of :func:`add_advantages`."""
    if anchor not in GIGPO_ANCHORS:
        raise ValueError(f"gigpo_anchor must be one of {GIGPO_ANCHORS}, got {anchor!r}")
    needed = ("episode_id", "step", "reward", "seed", "env_id", "observation" if anchor == "observation" else "env_state")
    missing = [c for c in needed if c not in dataset.column_names]
    if missing:
        raise ValueError(f"the 'gigpo' estimator needs the trajectory columns {missing}")
    episodes = dataset["episode_id"]
    groups = [(env, seed) if seed >= 0 else ("episode", episode)
              for env, seed, episode in zip(dataset["env_id"], dataset["seed"], episodes)]
    if anchor == "observation":
        anchors = dataset["observation"]
    else:
        if any(not state for state in dataset["env_state"]):
            raise ValueError("gigpo_anchor='state' needs an environment that reports its state (the env_state "
                             "column is empty on some rows): use gigpo_anchor='observation'")
        anchors = [{k: v for k, v in json.loads(state).items() if k != "step"} for state in dataset["env_state"]]
    advantages, episode_level, step_level = gigpo_advantages(
        dataset["reward"], episodes, dataset["step"], groups, anchors,
        gamma=gamma, step_weight=step_weight, mode=mode)
    return replace_columns(dataset, {"advantage": advantages.tolist(), "episode_advantage": episode_level.tolist(),
                                     "step_advantage": step_level.tolist()})

