"""What the trainer measures besides the loss: an iteration's metrics (and the record saved with
it), an evaluation's, the loss parts of a training log, how well an update fits pi*, the policy's
agreement with the reflector on held-out states, its KL to the base model, and how often the score
memo answered.

Each is a function of values handed in (rows, scorers, a reduction over processes) and returns a
dict of metrics; :class:`~ricol_trl.trainer.RICOLTrainer` calls them and logs what they return.
``reduce_sum`` is the sum over processes of a float64 tensor (``None``: one process).
"""

from __future__ import annotations

import contextlib
import math
import warnings
from typing import Any, Callable

import datasets
import torch

from ..losses import packed_action_logprobs
from ..prompts import WindowedPrompter
from ..reflectors import reflect_dataset
from ..rollout import RandomPolicy, RolloutSettings, collect_rollouts
from ..scoring import ActionScorer, ScoreMemo
from ..trajectories import summarize

__all__ = ["iteration_metrics", "iteration_record", "evaluation_metrics", "step_log", "policy_column", "fit_sample",
           "fit_kl", "fit_after", "agreement_states", "held_out_states", "agreement", "kl_to_base", "memo_counts",
           "memo_metrics", "KL_STATES", "AGREEMENT_SEED_OFFSET", "AGREEMENT_STATES_PER_EPISODE"]

KL_STATES = 32   # states per iteration on which the KL to the base policy and the fit are measured
AGREEMENT_SEED_OFFSET = 500_000   # held-out agreement states are reset from eval_seed + this
AGREEMENT_STATES_PER_EPISODE = 8

Reduce = Callable[[torch.Tensor], torch.Tensor] | None


def _summed(values: list[float], reduce_sum: Reduce) -> list[float]:
    totals = torch.tensor(values, dtype=torch.float64)
    return (reduce_sum(totals) if reduce_sum is not None else totals).tolist()


def iteration_metrics(data: datasets.Dataset, counts: dict[str, int], reduce_sum: Reduce = None) -> dict[str, float]:
    """Iteration metrics summed over processes: episodes, success, return, length, invalid
    actions, advantage mean/std, feedback coverage, reflector failures, KL(pi || pi'), and the
    fault ``counts`` (``env_failures``, ``nonfinite_fallbacks``, ``nonfinite_rows``)."""
    # the per-process episode summary, turned back into sums so processes can be added up
    summary = summarize(data)
    n_episodes, steps = summary["episodes"], len(data)
    has = lambda name: len(data) and name in data.column_names  # noqa: E731
    advantage = [a for a in data["advantage"] if math.isfinite(a)] if has("advantage") else []
    feedback = data["feedback"] if has("feedback") else []
    (n_ep, wins, ret, steps, invalid, a_sum, a_sq, a_n, fb, errors, lz, lz_n, env_failures, fallbacks,
     nonfinite_rows) = _summed([
        n_episodes,
        summary["success_rate"] * n_episodes,
        summary["mean_return"] * n_episodes,
        steps,
        summary["invalid_action_rate"] * steps,
        sum(advantage), sum(a * a for a in advantage), len(advantage),
        sum(1 for f in feedback if any(f)), sum(data["reflector_errors"]) if has("reflector_errors") else 0,
        sum(data["log_z"]) if has("log_z") else 0.0, len(data["log_z"]) if has("log_z") else 0,
        counts.get("env_failures", 0), counts.get("nonfinite_fallbacks", 0), counts.get("nonfinite_rows", 0),
    ], reduce_sum)
    a_mean = a_sum / a_n if a_n else 0.0
    return {
        "episodes": n_ep,
        "env_steps": steps,
        "success_rate": wins / n_ep if n_ep else 0.0,
        "mean_return": ret / n_ep if n_ep else 0.0,
        "mean_length": steps / n_ep if n_ep else 0.0,
        "invalid_action_rate": invalid / steps if steps else 0.0,
        "advantage/mean": a_mean,
        "advantage/std": math.sqrt(max(a_sq / a_n - a_mean ** 2, 0.0)) if a_n else 0.0,
        "feedback_fraction": fb / steps if steps else 0.0,
        "reflector_failures": errors,
        "kl_base_to_icl": lz / lz_n if lz_n else 0.0,
        "env_failures": env_failures,
        "nonfinite_fallbacks": fallbacks,
        "nonfinite_rows": nonfinite_rows,
    }


def iteration_record(iteration: int, update_steps: int, rows: int, metrics: dict[str, float],
                     kl: dict[str, float], times: dict[str, float], agreement: dict[str, float],
                     fit_rows: list[dict]) -> dict:
    """An iteration's record (its saved ``metrics.json``): its number, ``update_steps``, trainable
    ``rows``, the :func:`iteration_metrics`, :func:`kl_to_base`, times and :func:`agreement`
    metrics, and ``fit/kl_target_before`` (:func:`fit_kl` of pi_k on the ``fit_rows``, when any)."""
    record = {"iteration": iteration, "update_steps": update_steps, "rows": rows, **metrics, **kl, **times, **agreement}
    if fit_rows:
        record["fit/kl_target_before"] = fit_kl(fit_rows, [r["logp_before"] for r in fit_rows])
    return record


def evaluation_metrics(stats: dict[str, float], agreement: dict[str, float], prefix: str) -> dict[str, float]:
    """An evaluation's metrics, named ``<prefix>_<name>``: the episodes, environment steps, success
    rate, mean return and length and invalid-action rate of its :func:`iteration_metrics`
    ``stats``, then the ``agreement`` metrics (``/`` written ``_``)."""
    keep = ("episodes", "env_steps", "success_rate", "mean_return", "mean_length", "invalid_action_rate")
    metrics = {f"{prefix}_{k}": stats[k] for k in keep}
    for name, value in agreement.items():
        metrics[f"{prefix}_{name.replace('/', '_')}"] = value
    return metrics


def step_log(step_metrics: dict[str, list[float]], skipped_steps: int, skipped_updates: int) -> dict[str, float]:
    """What a training log adds to the Trainer's loss: the mean of each loss part recorded since
    the last log (``step_metrics``, parts without values left out), and the counts of micro-batches
    (``skipped_nonfinite_steps``) and optimizer steps (``skipped_nonfinite_updates``) skipped for
    NaN/inf so far, when not 0."""
    logs = {name: sum(values) / len(values) for name, values in step_metrics.items() if values}
    if skipped_steps:
        logs["skipped_nonfinite_steps"] = skipped_steps
    if skipped_updates:
        logs["skipped_nonfinite_updates"] = skipped_updates
    return logs


def policy_column(data: datasets.Dataset) -> str | None:
    """The column holding pi_k's log-probs over the action set: ``logprobs_policy`` when a
    separate critic scored ``logprobs_base`` (``icl_scorer="reference"``), else ``logprobs_base``."""
    for column in ("logprobs_policy", "logprobs_base"):
        if column in data.column_names:
            return column
    return None


# ------------------------------------------------------------------ how well the update fits pi*
def fit_sample(buffer: list[dict], data: datasets.Dataset, loss_type: str, n: int = KL_STATES) -> list[dict]:
    """Up to ``n`` trained rows of ``buffer`` (the trainer's rows of ``data``; evenly spaced,
    target loss only) with pi_k's log-probs as ``logp_before``: the rows on which KL(pi* ||
    pi_theta) is measured before and after the update."""
    column = policy_column(data)
    if loss_type != "target" or not buffer or column is None:
        return []
    candidates = [i for i, row in enumerate(buffer) if sum(row["weights"]) > 0]
    picked = [candidates[int(j * len(candidates) / n)] for j in range(min(n, len(candidates)))]
    before = data.select(picked)[column] if picked else []
    return [dict(buffer[i], logp_before=b) for i, b in zip(picked, before)]


def fit_kl(rows: list[dict], logps: list[list[float]]) -> float:
    """Mean KL(pi* || pi) over ``rows`` (:func:`fit_sample`), pi given by ``logps`` (one row each)."""
    total = 0.0
    for row, logp in zip(rows, logps, strict=True):
        target = torch.tensor(row["weights"], dtype=torch.float64)
        logp = torch.tensor(logp[: len(target)], dtype=torch.float64)
        support = target > 0
        total += float((target[support] * (target[support].log() - logp[support])).sum())
    return total / len(rows)


def fit_after(model: Any, rows: list[dict], scorer: ActionScorer, temperature: float) -> dict[str, float]:
    """``fit/kl_target_after``: KL(pi* || pi_{k+1}) on ``rows`` once the update is done, in the
    precision of ``scorer`` (the one pi_k's log-probs were scored in). Below
    ``fit/kl_target_before`` the update moved toward pi*; near 0 it reached it."""
    if not rows:
        return {}
    was_training = model.training
    model.eval()
    logps = []
    with torch.no_grad(), scorer.autocast():
        for start in range(0, len(rows), 8):
            chunk = rows[start : start + 8]
            logp, _ = packed_action_logprobs(model, [r["prompt_ids"] for r in chunk], [r["action_ids"] for r in chunk],
                                             temperature)
            logps += logp.float().cpu().tolist()
    model.train(was_training)
    return {"fit/kl_target_after": fit_kl(rows, logps)}


# ------------------------------------------------------------------ held-out agreement
def agreement_states(args, reflector: Any, env: Any) -> datasets.Dataset:
    """The held-out state set of ``args.agreement_states``: states spread evenly over
    uniform-random episodes on seeds no training or evaluation episode uses (from ``eval_seed +``
    :data:`AGREEMENT_SEED_OFFSET`), with the reflector's optimal actions; columns ``prompt``,
    ``actions``, ``optimal_actions``. Empty when the reflector reports no optimal actions."""
    n = args.agreement_states
    episodes = math.ceil(n / AGREEMENT_STATES_PER_EPISODE)
    seeds = [args.eval_seed + AGREEMENT_SEED_OFFSET + i for i in range(episodes)]
    data = collect_rollouts(
        RandomPolicy(seed=args.seed), env, num_episodes=episodes, num_envs=min(episodes, 16), seeds=seeds,
        env_kwargs=args.env_kwargs, prompter=WindowedPrompter(args.history_window),
        settings=RolloutSettings(max_episode_steps=args.max_episode_steps, max_env_failures=args.max_env_failures,
                                 progress=False),
    )
    data = reflect_dataset(data, reflector, progress=False)
    by_episode: dict[str, list[int]] = {}
    for i, (episode, optimal) in enumerate(zip(data["episode_id"], data["optimal_actions"])):
        if optimal:
            by_episode.setdefault(episode, []).append(i)
    picked = []
    for rows in by_episode.values():   # evenly spread over each episode
        k = min(len(rows), AGREEMENT_STATES_PER_EPISODE)
        picked += [rows[int(j * len(rows) / k)] for j in range(k)]
    return data.select(picked[:n]).select_columns(["prompt", "actions", "optimal_actions"])


def held_out_states(args, reflector: Any, env: Any) -> datasets.Dataset:
    """:func:`agreement_states`, or an empty dataset with a warning when there is no
    ``reflector`` or ``env`` to build it from, or the reflector reports no optimal actions."""
    if reflector is None or env is None:
        warnings.warn("agreement_states needs a reflector that reports optimal_actions and an environment; skipped")
        return datasets.Dataset.from_dict({})
    states = agreement_states(args, reflector, env)
    if not len(states):
        warnings.warn("agreement_states: the reflector reports no optimal_actions on the held-out states; skipped")
    return states


def agreement(scorer: ActionScorer, states: datasets.Dataset) -> dict[str, float]:
    """The policy of ``scorer`` on ``states`` (:func:`agreement_states`): ``agreement/p_optimal``
    (mean pi(optimal set)), ``agreement/argmax`` (fraction of states whose greedy action is
    optimal) and ``agreement/states``."""
    logprobs = scorer.score(states["prompt"], states["actions"]).logprobs
    p_optimal, hits = [], []
    for b, (actions, optimal) in enumerate(zip(states["actions"], states["optimal_actions"])):
        logp = logprobs[b, : len(actions)].float()
        mask = torch.tensor([a in optimal for a in actions])
        p_optimal.append(float(logp.exp()[mask].sum()))
        hits.append(float(mask[int(logp.argmax())]))
    return {"agreement/p_optimal": sum(p_optimal) / len(p_optimal), "agreement/argmax": sum(hits) / len(hits),
            "agreement/states": float(len(hits))}


# ------------------------------------------------------------------ distance from the base model
def kl_to_base(scorer: ActionScorer, data: datasets.Dataset, reduce_sum: Reduce = None,
               n: int = KL_STATES, forwards: Callable[[], Any] = contextlib.nullcontext) -> dict[str, float]:
    """``kl_to_base``: mean KL(pi_k || pi_base) over the action set on up to ``n`` of the
    iteration's states (evenly spaced), pi_k read from the rows (:func:`policy_column`) and
    pi_base scored with the adapter disabled (:meth:`ActionScorer.reference`), in the context
    ``forwards()`` gives (the trainer's synchronised forwards). Empty without adapters. A
    process without rows adds nothing but still joins the sum over processes."""
    column = policy_column(data)
    if not hasattr(scorer.model, "disable_adapter") or column is None:
        return {}
    rows = sorted({int(i * len(data) / n) for i in range(min(n, len(data)))})
    subset = data.select(rows)
    with forwards():
        with scorer.reference():
            reference = scorer.score(subset["prompt"], subset["actions"]).logprobs if rows else None
    total = 0.0
    for b, current in enumerate(subset[column]):
        p = torch.tensor(current)
        total += float((p.exp() * (p - reference[b, : len(current)])).sum())
    total, count = _summed([total, float(len(rows))], reduce_sum)
    return {"kl_to_base": total / count} if count else {}


# ------------------------------------------------------------------ the score memo
def memo_counts(memo: ScoreMemo | None) -> tuple[int, int]:
    """``(hits, misses)`` of ``memo``'s lookups so far (``(0, 0)`` without a memo)."""
    return (memo.hits, memo.misses) if memo is not None else (0, 0)


def memo_metrics(memo: ScoreMemo | None, before: tuple[int, int]) -> dict[str, float]:
    """``score_memo/hits``, ``/misses`` and ``/hit_rate`` of ``memo``'s lookups since ``before``
    (:func:`memo_counts`): how many states were read back instead of scored. Empty without a memo."""
    if memo is None:
        return {}
    hits, misses = (now - then for now, then in zip(memo_counts(memo), before))
    return {"score_memo/hits": float(hits), "score_memo/misses": float(misses),
            "score_memo/hit_rate": hits / (hits + misses) if hits + misses else 0.0}
