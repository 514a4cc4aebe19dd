"""Evidence for RICL with the default model: key-door advantages, BabyAI agreement, priming control.

Three parts, each runnable alone (``--parts``), all sharing one scorer whose results are cached by
prompt text (no prompt is ever scored twice, across parts, corridor sizes, N or seeds):

1. ``keydoor`` -- the paper's section 6.2 on the 1-D key-door corridor. The policy is the default
   model itself, made Markov in the DP state: ``history_window=0`` and the state-only observation
   ``KeyDoorEnv.describe()`` per ``(pos, has_key)``, so pi is a table pi(a | pos, has_key) read off
   one scoring pass. ``exact_values`` gives its exact (time-indexed) advantages. For N = 1 .. 1000
   trajectories sampled from that table (several seeds) it compares, against the exact advantage:
   RICL with the scripted :class:`~ricol_trl.reflectors.KeyDoorHindsightReflector` (its default
   phrasing, feedback after the observation), RICL with a positive-only rewording of the same
   reflector's text, Monte-Carlo per ``(t, s, a)`` and Monte-Carlo pooled over ``t``. Error metrics
   (see ``docs/ricl_evidence.md``): argmax agreement weighted by the policy's exact state
   distribution (no estimate = chance), and the normalised squared error after the best
   non-negative least-squares scale (no estimate = 0).
2. ``babyai`` -- BabyAI goto (section 6.3): on states of random-policy episodes, how often the
   argmax of pi (no feedback), of pi' with per-step scripted feedback (``recommend`` and ``brief``
   styles) and of pi' with one trajectory-level (Reflexion-style) summary in every step's prompt
   lies in the expert's optimal action set.
3. ``priming`` -- separates understanding from lexical priming: on BabyAI states, for every prompt
   placement and phrasing (a positive recommendation of the optimal action, "'Y' was a mistake
   here", a recommendation of the same wrong action Y, a neutral sentence, the reflector's own two
   styles), the change of log pi of the named actions against the plain prompt.

    python benchmarks/signal/ricl_evidence.py                      # default model, ~12 min on 2 shared cores
    python benchmarks/signal/ricl_evidence.py --model tiny --seeds 2 --trajectories 1,10 \\
        --babyai-episodes 2 --babyai-steps 4 --priming-states 3   # smoke run

Writes ``--output`` (JSON with every figure) and ``--plot`` (PNG of part 1) and prints a summary
in markdown (the tables of ``docs/ricl_evidence.md``).
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import math
import os
import platform
import random
import sys
import time
from collections import Counter
from typing import Any, Sequence

import numpy as np
import torch

from ricol_trl.advantages import ricl_advantages
from ricol_trl.envs.keydoor import KeyDoorEnv, success_reward_at, transition
from ricol_trl.experts.keydoor import exact_values, state_distribution, uniform_policy
from ricol_trl.models import load_model
from ricol_trl.prompts import FEEDBACK_POSITIONS, WindowedPrompter, build_messages, with_feedback
from ricol_trl.reflectors import BabyAIHindsightReflector, KeyDoorHindsightReflector
from ricol_trl.experts.babyai import BABYAI_ACTIONS
from ricol_trl.reflectors.babyai import PREFERENCE
from ricol_trl.rollout import RandomPolicy, RolloutSettings, collect_rollouts
from ricol_trl.scoring import ActionScorer

PARTS = ("keydoor", "babyai", "priming")
DEFAULT_TRAJECTORIES = "1,3,10,30,100,300,1000"
NEUTRAL_FEEDBACK = "Think about your goal before you choose your next action."
PHRASINGS = ("positive", "negative", "wrong_positive", "neutral", "reflector_recommend", "reflector_brief")


# ----------------------------------------------------------------------------------------------
# Scoring, cached by prompt text
# ----------------------------------------------------------------------------------------------


class CachedScorer:
    """``ActionScorer`` behind a cache keyed by (prompt messages, action set): every distinct prompt
    is scored once for the whole benchmark. ``scored`` counts the prompts actually scored."""

    def __init__(self, scorer: ActionScorer):
        self.scorer = scorer
        self.cache: dict[str, np.ndarray] = {}
        self.scored = 0
        self.requested = 0
        self.seconds = 0.0

    def logprobs(self, prompts: Sequence, actions: Sequence[str] | Sequence[Sequence[str]]) -> list[np.ndarray]:
        """log pi(a|x) over the action set (float64, renormalised) for each prompt."""
        prompts = list(prompts)
        action_sets = [list(actions)] * len(prompts) if actions and isinstance(actions[0], str) else [list(a) for a in actions]
        keys = [json.dumps([p, a], ensure_ascii=False) for p, a in zip(prompts, action_sets)]
        todo: dict[str, int] = {}
        for i, key in enumerate(keys):
            if key not in self.cache and key not in todo:
                todo[key] = i
        self.requested += len(keys)
        if todo:
            index = list(todo.values())
            start = time.perf_counter()
            scores = self.scorer.score([prompts[i] for i in index], [action_sets[i] for i in index])
            self.seconds += time.perf_counter() - start
            self.scored += len(index)
            for row, i in enumerate(index):
                lp = scores.logprobs[row, : len(action_sets[i])].double()
                self.cache[keys[i]] = (lp - torch.logsumexp(lp, 0)).numpy()
        return [self.cache[key] for key in keys]


def _stats(values: Sequence[float]) -> dict[str, float]:
    a = np.asarray(list(values), dtype=float)
    if a.size == 0:
        return {"mean": float("nan"), "std": float("nan"), "min": float("nan"), "max": float("nan"), "n": 0}
    return {"mean": float(a.mean()), "std": float(a.std()), "min": float(a.min()), "max": float(a.max()), "n": int(a.size)}


# ----------------------------------------------------------------------------------------------
# Part 1: key-door, RICL vs Monte-Carlo vs exact
# ----------------------------------------------------------------------------------------------


def _keydoor_row(env: KeyDoorEnv, pos: int, key: int, action: str) -> dict[str, Any]:
    env.pos, env.has_key = pos, bool(key)
    return {
        "env_state": json.dumps({"pos": pos, "has_key": bool(key), "t": 0}),
        "actions": list(env.actions),
        "action": action,
        "action_played": action,
        "valid_action": True,
        "observation": env.describe(),
    }


def positive_only(feedback: str, action: str) -> str:
    """The reflector's "'X' was right: ..." sentence reworded as a recommendation that names only
    ``X``: "'X' is the best action here: ..."."""
    return feedback.replace(f"'{action}' was right: ", f"'{action}' is the best action here: ", 1)


def sample_keydoor(table: np.ndarray, n: int, rng: np.random.Generator, length: int, max_steps: int, start: int,
                   time_penalty: float, success_reward: float) -> dict[str, np.ndarray]:
    """``n`` episodes of the stationary table policy ``table[pos, key, a]``: one entry per step with
    the episode index, t, pos, key, action and the (undiscounted) return-to-go."""
    cols: dict[str, list] = {name: [] for name in ("episode", "t", "pos", "key", "a", "g")}
    n_actions = table.shape[-1]
    for episode in range(n):
        pos, key = start, 0
        steps = []
        reward = 0.0
        for t in range(max_steps):
            a = int(rng.choice(n_actions, p=table[pos, key]))
            steps.append((t, pos, key, a))
            pos, has_key, success, _ = transition(pos, bool(key), a, length=length)
            key = int(has_key)
            if success:
                reward = success_reward_at(t + 1, max_steps=max_steps, success_reward=success_reward, time_penalty=time_penalty)
                break
        for t, p, k, a in steps:
            cols["episode"].append(episode)
            cols["t"].append(t)
            cols["pos"].append(p)
            cols["key"].append(k)
            cols["a"].append(a)
            cols["g"].append(reward)  # the only reward comes at the last step (gamma = 1)
    return {name: np.asarray(values, dtype=float if name == "g" else int) for name, values in cols.items()}


def keydoor_estimates(steps: dict[str, np.ndarray], n: int, shape: tuple[int, int, int, int],
                      ricl_by_taken: np.ndarray, ricl_positive: np.ndarray) -> dict[str, np.ndarray]:
    """Every estimator's advantage table ``[T, L, 2, A]`` from the first ``n`` episodes (NaN: no
    estimate)."""
    T, L, _, A = shape
    m = steps["episode"] < n
    t, pos, key, a, g = (steps[c][m] for c in ("t", "pos", "key", "a", "g"))
    out = {}
    # Monte-Carlo per (t, s, a): Q_hat = mean return-to-go after (t, s, a), V_hat = mean at (t, s)
    cnt = np.zeros(shape)
    tot = np.zeros(shape)
    np.add.at(cnt, (t, pos, key, a), 1.0)
    np.add.at(tot, (t, pos, key, a), g)
    with np.errstate(invalid="ignore", divide="ignore"):
        q = tot / cnt
        v = tot.sum(-1) / cnt.sum(-1)
        out["monte_carlo"] = np.where(cnt > 0, q - v[..., None], np.nan)
        # Monte-Carlo pooled over t (stationary): lower variance, biased by the horizon
        cnt_s = cnt.sum(0)
        tot_s = tot.sum(0)
        q_s = tot_s / cnt_s
        v_s = tot_s.sum(-1) / cnt_s.sum(-1)
        pooled = np.where(cnt_s > 0, q_s - v_s[..., None], np.nan)
    out["monte_carlo_pooled"] = np.broadcast_to(pooled, shape).copy()
    # RICL: the average over visits of the advantage computed with that visit's feedback (which
    # depends on the state and on the action taken there); not time-indexed.
    visits = cnt.sum(0)  # [L, 2, A] visits of (s, taken a)
    n_s = visits.sum(-1)
    with np.errstate(invalid="ignore", divide="ignore"):
        ricl = np.einsum("lka,lkab->lkb", visits, np.nan_to_num(ricl_by_taken)) / n_s[..., None]
    ricl = np.where(n_s[..., None] > 0, ricl, np.nan)
    out["ricl"] = np.broadcast_to(ricl, shape).copy()
    positive = np.where(n_s[..., None] > 0, ricl_positive, np.nan)
    out["ricl_positive"] = np.broadcast_to(positive, shape).copy()
    out["_visits_ts"] = cnt.sum(-1)
    return out


def advantage_errors(estimate: np.ndarray, exact: np.ndarray, d: np.ndarray, visits_ts: np.ndarray) -> dict[str, float]:
    """The error metrics of one advantage table against the exact one.

    * ``agreement``: over the decision states (t, s) the policy reaches (weight: its exact state
      distribution d[t, s]) where the exact advantage separates the actions, the fraction where the
      estimate's argmax is the exact argmax; a state with no estimate for some action, or a tie,
      counts 1/K (chance).
    * ``agreement_visited``: the same over the (t, s) visited in the sample, weighted by visits.
    * ``nmse``: sum_w (c * A_hat - A)^2 / sum_w A^2 over the same (t, s) and every action, with the
      best scale c >= 0 (least squares; RICL's beta * (rho + log Z) is not in reward units) and
      A_hat = 0 where there is no estimate; 1 = no information, 0 = exact up to scale.
    * ``nmse_unscaled``: the same with c = 1 (meaningful for Monte-Carlo only).
    """
    n_actions = exact.shape[-1]
    gap = exact.max(-1) - exact.min(-1)
    live = (d > 0) & (gap > 1e-9)
    w = np.where(live, d, 0.0)
    finite = np.isfinite(estimate).all(-1)
    est0 = np.where(np.isfinite(estimate), estimate, 0.0)
    top = est0.max(-1, keepdims=True)
    unique = (np.abs(est0 - top) < 1e-12).sum(-1) == 1
    decided = finite & unique
    correct = np.where(decided, (est0.argmax(-1) == exact.argmax(-1)).astype(float), 1.0 / n_actions)
    agreement = float((w * correct).sum() / w.sum()) if w.sum() > 0 else float("nan")
    wv = np.where(live & (visits_ts > 0), visits_ts, 0.0)
    agreement_visited = float((wv * correct).sum() / wv.sum()) if wv.sum() > 0 else float("nan")
    we = np.broadcast_to(w[..., None], exact.shape)
    denominator = float((we * exact**2).sum())
    cross = float((we * est0 * exact).sum())
    power = float((we * est0**2).sum())
    c = max(0.0, cross / power) if power > 0 else 0.0
    nmse = float((we * (c * est0 - exact) ** 2).sum() / denominator) if denominator > 0 else float("nan")
    unscaled = float((we * (est0 - exact) ** 2).sum() / denominator) if denominator > 0 else float("nan")
    return {"agreement": agreement, "agreement_visited": agreement_visited, "nmse": nmse,
            "nmse_unscaled": unscaled, "scale": c}


def run_keydoor(cs: CachedScorer, length: int, seeds: Sequence[int], ns: Sequence[int], beta: float,
                position: str, log=print) -> dict[str, Any]:
    env = KeyDoorEnv(length=length)
    env.reset(seed=0)
    L, T, A = env.length, env.max_steps, len(env.actions)
    start = int(env.start)
    reflector = KeyDoorHindsightReflector(length=L, style="recommend")  # the measured 'reflector's phrasing'
    # states the dynamics can reach from the start (any full-support policy reaches the same ones)
    reach = state_distribution(uniform_policy(L, T), L, T, start=start).sum(0) > 0  # [L, 2]
    states = [(pos, key) for key in (0, 1) for pos in range(L - 1) if reach[pos, key]]
    plain = {}
    for pos, key in states:
        row = _keydoor_row(env, pos, key, env.actions[0])
        plain[pos, key] = build_messages(env.instruction, row["observation"], (), history_window=0)
    base = dict(zip(states, cs.logprobs([plain[s] for s in states], env.actions)))
    table = np.full((L, 2, A), 1.0 / A)
    for s, lp in base.items():
        p = np.exp(lp)
        table[s] = p / p.sum()
    values = exact_values(table, length=L, max_steps=T, time_penalty=env.time_penalty, success_reward=env.success_reward)
    success = exact_values(table, length=L, max_steps=T, time_penalty=0.0, success_reward=1.0).V[0, start, 0]
    d = state_distribution(table, L, T, start=start)

    # RICL per (state, taken action): the reflector's feedback in the prompt -> pi' -> A_hat.
    feedback: dict[tuple[int, int, str], str] = {}
    prompts, keys = [], []
    for pos, key in states:
        for action in env.actions:
            text = reflector.reflect_row(_keydoor_row(env, pos, key, action)).feedback
            feedback[pos, key, action] = text
            prompts.append(with_feedback(plain[pos, key], text, position))
            keys.append((pos, key, action))
        recommended = reflector.recommend(_keydoor_row(env, pos, key, env.actions[0]))
        text = positive_only(reflector.feedback_for(_keydoor_row(env, pos, key, recommended), recommended), recommended)
        feedback[pos, key, "positive_only"] = text
        prompts.append(with_feedback(plain[pos, key], text, position))
        keys.append((pos, key, "positive_only"))
    icl = dict(zip(keys, cs.logprobs(prompts, env.actions)))
    ricl_by_taken = np.full((L, 2, A, A), np.nan)  # [pos, key, taken a, A_hat over actions]
    ricl_positive = np.full((L, 2, A), np.nan)
    for (pos, key, which), lp in icl.items():
        adv, _ = ricl_advantages(torch.tensor(base[pos, key])[None], torch.tensor(lp)[None], beta=beta)
        if which == "positive_only":
            ricl_positive[pos, key] = adv[0].numpy()
        else:
            ricl_by_taken[pos, key, env.actions.index(which)] = adv[0].numpy()

    estimators = ("ricl", "ricl_positive", "monte_carlo", "monte_carlo_pooled")
    per_seed: dict[str, dict[str, list[list[float]]]] = {e: {} for e in estimators}
    n_max = max(ns)
    successes = []
    for seed in seeds:
        rng = np.random.default_rng(seed)
        steps = sample_keydoor(table, n_max, rng, L, T, start, env.time_penalty, env.success_reward)
        last = np.r_[np.diff(steps["episode"]) != 0, True]
        successes.append(float((steps["g"][last] > 0).mean()))
        for n in ns:
            est = keydoor_estimates(steps, n, (T, L, 2, A), ricl_by_taken, ricl_positive)
            for name in estimators:
                errors = advantage_errors(est[name], values.A, d, est["_visits_ts"])
                for metric, value in errors.items():
                    per_seed[name].setdefault(metric, []).append(value)
    curves = {}
    for name in estimators:
        curves[name] = {"n": list(ns)}
        for metric, flat in per_seed[name].items():
            grid = np.asarray(flat).reshape(len(seeds), len(ns))  # seeds outer, n inner
            curves[name][metric] = {k: [_stats(grid[:, j])[k] for j in range(len(ns))] for k in ("mean", "std", "min", "max")}

    # RICL's limit as N grows: the pi-weighted mix of the per-taken-action estimates.
    limit = np.einsum("lka,lkab->lkb", table, np.nan_to_num(ricl_by_taken))
    weights = d.sum(0)
    state_rows = []
    for pos, key in states:
        exact_mean = (d[:, pos, key, None] * values.A[:, pos, key]).sum(0) / max(weights[pos, key], 1e-300)
        state_rows.append({
            "pos": pos, "has_key": bool(key), "observation": _keydoor_row(env, pos, key, env.actions[0])["observation"],
            "pi": table[pos, key].tolist(),
            "expected_visits": float(weights[pos, key]),
            "exact_advantage_t0": values.A[0, pos, key].tolist(),
            "exact_advantage_visit_weighted": exact_mean.tolist(),
            "ricl_given_taken": {a: ricl_by_taken[pos, key, i].tolist() for i, a in enumerate(env.actions)},
            "pi_prime_given_taken": {a: np.exp(icl[pos, key, a]).tolist() for a in env.actions},
            "ricl_limit": limit[pos, key].tolist(),
            "ricl_positive": ricl_positive[pos, key].tolist(),
            "pi_prime_positive": np.exp(icl[pos, key, "positive_only"]).tolist(),
            "feedback": {a: feedback[pos, key, a] for a in (*env.actions, "positive_only")},
        })
    limit_table = np.broadcast_to(np.where(reach[..., None], limit, np.nan), values.A.shape)
    pos_table = np.broadcast_to(ricl_positive, values.A.shape)
    all_visited = np.ones((T, L, 2))
    result = {
        "length": L, "max_steps": T, "start_cell": start, "time_penalty": env.time_penalty, "actions": list(env.actions),
        "feedback_position": position, "beta": beta, "seeds": list(seeds),
        "reflector": "KeyDoorHindsightReflector (scripted; default phrasing: \"'X' was right: ...\" / "
                     "\"'X' was a mistake here: ...; 'Y' ...\"), plus ricl_positive: the same text reworded "
                     "\"'Y' is the best action here: ...\" naming only the optimal action",
        "success_probability_exact": float(success),
        "success_rate_sampled": _stats(successes),
        "expected_return_exact": float(values.V[0, start, 0]),
        "states": state_rows,
        "curves": curves,
        "ricl_limit_errors": advantage_errors(limit_table, values.A, d, all_visited),
        "ricl_positive_limit_errors": advantage_errors(pos_table, values.A, d, all_visited),
    }
    log(f"  key-door L={L}: P(success)={success:.4f}, RICL limit agreement "
        f"{result['ricl_limit_errors']['agreement']:.2f}, positive-only {result['ricl_positive_limit_errors']['agreement']:.2f}")
    return result


# ----------------------------------------------------------------------------------------------
# Part 2: BabyAI goto, agreement with the expert
# ----------------------------------------------------------------------------------------------


def babyai_episodes(episodes: int, steps: int, seed: int, history_window: int) -> list[list[dict[str, Any]]]:
    """Random-policy episodes of BabyAI goto (capped at ``steps``), rows grouped by episode."""
    with contextlib.redirect_stdout(io.StringIO()):  # minigrid prints while sampling levels
        ds = collect_rollouts(RandomPolicy(seed=seed), "babyai/goto", num_episodes=episodes, num_envs=episodes,
                              seed=seed, prompter=WindowedPrompter(history_window),
                              settings=RolloutSettings(max_episode_steps=steps, progress=False))
    grouped: dict[str, list] = {}
    for row in ds.to_list():
        grouped.setdefault(row["episode_id"], []).append(row)
    return [sorted(rows, key=lambda r: r["step"]) for _, rows in sorted(grouped.items())]


def select_states(episodes: list[list[dict[str, Any]]], max_states: int) -> list[tuple[int, dict[str, Any], Any]]:
    """Distinct states (by prompt text) that the expert can plan from, as ``(episode index, row,
    recommend-style reflection)``; at most ``max_states``, evenly spaced over the episodes."""
    recommend = BabyAIHindsightReflector(style="recommend")
    out, seen = [], set()
    for e, rows in enumerate(episodes):
        for row in rows:
            key = json.dumps(row["prompt"])
            if key in seen:
                continue
            refl = recommend.reflect_row(row)
            if refl.feedback is None or not refl.optimal_actions:
                continue
            seen.add(key)
            out.append((e, row, refl))
    if len(out) > max_states:
        picks = np.linspace(0, len(out) - 1, max_states).round().astype(int)
        out = [out[i] for i in picks]
    return out


def trajectory_feedback(rows: Sequence[dict[str, Any]], reflections: Sequence[Any]) -> str:
    """One Reflexion-style summary of a whole episode, from its outcome, the expert's judgement of
    each step and the expert's plan from the first state (the same text goes in every step)."""
    mission = rows[0]["mission"]
    n = len(rows)
    success = bool(rows[-1]["episode_success"])
    judged = [(r["action_played"], refl.optimal_actions or []) for r, refl in zip(rows, reflections)]
    on_path = sum(a in opt for a, opt in judged)
    mistakes = Counter(a for a, opt in judged if opt and a not in opt)
    plan = json.loads(reflections[0].raw or "{}")
    text = [f"Looking back at your whole last attempt: you {'completed' if success else 'did not complete'} "
            f"the mission ({mission}) in {n} steps, and {on_path} of your {n} actions {'was' if on_path == 1 else 'were'} on a shortest path."]
    if mistakes:
        action, count = mistakes.most_common(1)[0]
        text.append(f"Your most frequent mistake was '{action}' ({count} times).")
    if plan.get("distance"):
        text.append(f"From the start the mission needed only {plan['distance']} steps: {plan.get('subgoal', 'reach the target')}. "
                    "Look for the target, turn to face it and walk toward it until it is right in front of you.")
    return " ".join(text)


def _agreement(logprobs: Sequence[np.ndarray], optimal: Sequence[list[str]], actions: Sequence[str]) -> dict[str, Any]:
    hits = [float(actions[int(np.argmax(lp))] in opt) for lp, opt in zip(logprobs, optimal)]
    mass = [float(sum(np.exp(lp[actions.index(a)]) for a in opt)) for lp, opt in zip(logprobs, optimal)]
    n = len(hits)
    p = float(np.mean(hits)) if n else float("nan")
    argmax = Counter(actions[int(np.argmax(lp))] for lp in logprobs)
    return {"agreement": p, "agreement_stderr": float(math.sqrt(p * (1 - p) / n)) if n else float("nan"),
            "optimal_mass": _stats(mass), "n_states": n, "argmax_counts": dict(argmax)}


def run_babyai(cs: CachedScorer, episodes: list[list[dict[str, Any]]], states: list, position: str,
               log=print) -> dict[str, Any]:
    recommend = BabyAIHindsightReflector(style="recommend")
    brief = BabyAIHindsightReflector(style="brief")
    conditions: dict[str, list] = {"base": [], "per_step_recommend": [], "per_step_brief": [], "trajectory": []}
    optimal, taken, examples = [], [], {}
    traj_texts = [trajectory_feedback(rows, [recommend.reflect_row(r) for r in rows]) for rows in episodes]
    for e, row, refl in states:
        short = brief.reflect_row(row).feedback
        conditions["base"].append(row["prompt"])
        conditions["per_step_recommend"].append(with_feedback(row["prompt"], refl.feedback, position))
        conditions["per_step_brief"].append(with_feedback(row["prompt"], short, position))
        conditions["trajectory"].append(with_feedback(row["prompt"], traj_texts[e], position))
        optimal.append(list(refl.optimal_actions))
        taken.append(row["action_played"])
        examples.setdefault("per_step_recommend", refl.feedback)
        examples.setdefault("per_step_brief", short)
    actions = list(BABYAI_ACTIONS)
    results, probs = {}, {}
    for name, prompts in conditions.items():
        logprobs = cs.logprobs(prompts, actions)
        results[name] = _agreement(logprobs, optimal, actions)
        probs[name] = [np.exp(lp).round(4).tolist() for lp in logprobs]
    per_state = [{"optimal": o, "taken": a, **{name: probs[name][i] for name in conditions}}
                 for i, (o, a) in enumerate(zip(optimal, taken))]
    chance = float(np.mean([len(o) / len(actions) for o in optimal])) if optimal else float("nan")
    examples["trajectory"] = traj_texts[0] if traj_texts else ""
    log("  BabyAI agreement: " + ", ".join(f"{k} {v['agreement']:.2f}" for k, v in results.items()) + f", chance {chance:.2f}")
    return {"episodes": len(episodes), "steps": sum(map(len, episodes)), "states": len(optimal), "feedback_position": position,
            "conditions": results, "random_policy_agreement": chance,
            "optimal_set_size": _stats([len(o) for o in optimal]),
            "success_rate_of_rollouts": float(np.mean([bool(r[-1]["episode_success"]) for r in episodes])) if episodes else 0.0,
            "feedback_examples": examples, "trajectory_feedback": traj_texts, "actions": actions, "per_state": per_state}


# ----------------------------------------------------------------------------------------------
# Part 3: priming control
# ----------------------------------------------------------------------------------------------


def run_priming(cs: CachedScorer, states: list, n_states: int, seed: int, log=print) -> dict[str, Any]:
    recommend = BabyAIHindsightReflector(style="recommend")
    brief = BabyAIHindsightReflector(style="brief")
    actions = list(BABYAI_ACTIONS)
    candidates = [(row, list(refl.optimal_actions)) for _, row, refl in states if len(refl.optimal_actions) < len(actions)]
    # spread the chosen states over the episodes (evenly spaced in the list)
    if len(candidates) > n_states:
        picks = np.linspace(0, len(candidates) - 1, n_states).round().astype(int)
        candidates = [candidates[i] for i in picks]
    rng = random.Random(seed)
    items = []
    for row, opt in candidates:
        x = next(a for a in PREFERENCE if a in opt)
        y = rng.choice([a for a in actions if a not in opt])
        wrong_row = {**row, "action": y, "action_played": y, "valid_action": True}
        texts = {
            "positive": f"'{x}' is the best action here.",
            "negative": f"'{y}' was a mistake here.",
            "wrong_positive": f"'{y}' is the best action here.",
            "neutral": NEUTRAL_FEEDBACK,
            "reflector_recommend": recommend.feedback_for(wrong_row, x),
            "reflector_brief": brief.feedback_for(row, x),
        }
        items.append({"row": row, "optimal": opt, "x": x, "y": y, "texts": texts})
    base = cs.logprobs([it["row"]["prompt"] for it in items], actions)
    prompts = [with_feedback(it["row"]["prompt"], it["texts"][ph], pos)
               for pos in FEEDBACK_POSITIONS for ph in PHRASINGS for it in items]
    scored = iter(cs.logprobs(prompts, actions))
    table: dict[str, dict[str, Any]] = {}
    for pos in FEEDBACK_POSITIONS:
        table[pos] = {}
        for ph in PHRASINGS:
            dx, dy, agree, picks_y = [], [], [], []
            for it, lp0 in zip(items, base):
                lp = next(scored)
                ix, iy = actions.index(it["x"]), actions.index(it["y"])
                dx.append(float(lp[ix] - lp0[ix]))
                dy.append(float(lp[iy] - lp0[iy]))
                agree.append(float(actions[int(np.argmax(lp))] in it["optimal"]))
                picks_y.append(float(int(np.argmax(lp)) == iy))
            table[pos][ph] = {
                "delta_logp_optimal_x": _stats(dx), "delta_logp_wrong_y": _stats(dy),
                "frac_wrong_y_raised": float(np.mean([v > 0 for v in dy])) if dy else float("nan"),
                "argmax_in_optimal": float(np.mean(agree)) if agree else float("nan"),
                "argmax_is_y": float(np.mean(picks_y)) if picks_y else float("nan"),
            }
    base_agree = float(np.mean([actions[int(np.argmax(lp))] in it["optimal"] for lp, it in zip(base, items)])) if items else float("nan")
    base_y = float(np.mean([int(np.argmax(lp)) == actions.index(it["y"]) for lp, it in zip(base, items)])) if items else float("nan")
    # Understanding vs priming: "Y is the best action" minus "Y was a mistake" on log pi(Y); a model
    # that reads the words should move Y up for the first and down for the second.
    contrast = {}
    for pos in FEEDBACK_POSITIONS:
        wp = table[pos]["wrong_positive"]["delta_logp_wrong_y"]["mean"]
        ng = table[pos]["negative"]["delta_logp_wrong_y"]["mean"]
        contrast[pos] = {"wrong_positive_minus_negative_on_y": wp - ng, "negative_on_y": ng,
                         "neutral_on_y": table[pos]["neutral"]["delta_logp_wrong_y"]["mean"]}
    example = items[0]["texts"] if items else {}
    log("  priming (after_observation): " + ", ".join(
        f"{ph} dX {table['after_observation'][ph]['delta_logp_optimal_x']['mean']:+.2f} "
        f"dY {table['after_observation'][ph]['delta_logp_wrong_y']['mean']:+.2f}" for ph in PHRASINGS) if items else "  priming: no states")
    return {"states": len(items), "positions": list(FEEDBACK_POSITIONS), "phrasings": list(PHRASINGS),
            "table": table, "contrast": contrast, "base_argmax_in_optimal": base_agree, "base_argmax_is_y": base_y,
            "example_texts": example, "named": [{"x": it["x"], "y": it["y"], "optimal": it["optimal"]} for it in items]}


def recommendation(results: dict[str, Any], position: str) -> dict[str, Any]:
    """Which phrasing of the scripted reflector the measurements support (and why)."""
    out: dict[str, Any] = {}
    priming = results.get("priming")
    babyai = results.get("babyai")
    if priming and priming["states"]:
        row = priming["table"][position]
        neg = row["negative"]["delta_logp_wrong_y"]["mean"]
        rec_y = row["reflector_recommend"]["delta_logp_wrong_y"]["mean"]
        out["negative_raises_named_action"] = bool(neg > 0)
        out["recommend_style_raises_taken_mistake"] = bool(rec_y > 0)
        out["delta_logp_y_negative"] = neg
        out["delta_logp_y_reflector_recommend"] = rec_y
        out["delta_logp_x_reflector_recommend"] = row["reflector_recommend"]["delta_logp_optimal_x"]["mean"]
        out["delta_logp_x_reflector_brief"] = row["reflector_brief"]["delta_logp_optimal_x"]["mean"]
        best_position = max(FEEDBACK_POSITIONS, key=lambda p: priming["table"][p]["reflector_brief"]["delta_logp_optimal_x"]["mean"]
                            - priming["table"][p]["reflector_brief"]["delta_logp_wrong_y"]["mean"])
        out["position_with_largest_x_over_y_shift_brief"] = best_position
    if babyai:
        out["agreement_per_step_recommend"] = babyai["conditions"]["per_step_recommend"]["agreement"]
        out["agreement_per_step_brief"] = babyai["conditions"]["per_step_brief"]["agreement"]
    keydoor = results.get("keydoor")
    if keydoor:
        out["keydoor_limit_agreement"] = {str(kd["length"]): {"reflector_phrasing": kd["ricl_limit_errors"]["agreement"],
                                                               "positive_only": kd["ricl_positive_limit_errors"]["agreement"]}
                                          for kd in keydoor}
    if "recommend_style_raises_taken_mistake" in out:
        # "brief" names only the recommended action; prefer it when naming the taken (mistaken)
        # action raises that action, unless per-step agreement says otherwise.
        brief = out["recommend_style_raises_taken_mistake"]
        if babyai:
            brief = brief and out["agreement_per_step_brief"] >= out["agreement_per_step_recommend"]
        out["supported_style"] = "brief" if brief else "recommend"
    return out


# ----------------------------------------------------------------------------------------------
# Output: plot and summary
# ----------------------------------------------------------------------------------------------

LABELS = {"ricl": "RICL (reflector's phrasing)", "ricl_positive": "RICL (positive-only phrasing)",
          "monte_carlo": "Monte-Carlo per (t, s, a)", "monte_carlo_pooled": "Monte-Carlo pooled over t"}


def plot_keydoor(keydoor: list[dict[str, Any]], path: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(len(keydoor), 2, figsize=(11, 3.8 * len(keydoor)), squeeze=False)
    styles = {"ricl": ("C0", "-o"), "ricl_positive": ("C2", "-^"), "monte_carlo": ("C3", "-s"), "monte_carlo_pooled": ("C1", "--d")}
    for r, result in enumerate(keydoor):
        for c, (metric, title) in enumerate((("agreement", "argmax agreement with the exact advantage"),
                                             ("nmse", "normalised squared error (best scale)"))):
            ax = axes[r][c]
            for name, curve in result["curves"].items():
                color, style = styles[name]
                n = np.asarray(curve["n"])
                mean = np.asarray(curve[metric]["mean"])
                ax.plot(n, mean, style, color=color, label=LABELS[name], markersize=4)
                ax.fill_between(n, curve[metric]["min"], curve[metric]["max"], color=color, alpha=0.15)
            ax.set_xscale("log")
            ax.set_xlabel("trajectories N")
            ax.set_title(f"key-door, {result['length']} cells, model policy: {title}", fontsize=9)
            if metric == "agreement":
                ax.axhline(0.5, color="grey", lw=0.8, ls=":")
                ax.set_ylim(0, 1.02)
            else:
                ax.set_ylim(0, 1.05)
            ax.grid(alpha=0.3)
            if r == 0 and c == 0:
                ax.legend(fontsize=8, loc="lower right")
    fig.suptitle("mean over seeds, band = min..max; grey: chance", fontsize=9)
    fig.tight_layout()
    os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _f(x: float, digits: int = 2) -> str:
    return "nan" if x is None or not np.isfinite(x) else f"{x:.{digits}f}"


def summary_markdown(results: dict[str, Any]) -> str:
    lines = []
    for kd in results.get("keydoor", []):
        lines.append(f"### Key-door, {kd['length']} cells (max {kd['max_steps']} steps, start cell {kd['start_cell'] + 1}), "
                     f"P(success) of the model's policy = {kd['success_probability_exact']:.4f}")
        lines.append("")
        ns = kd["curves"]["ricl"]["n"]
        for metric, title in (("agreement", "argmax agreement (d-weighted; 0.5 = chance)"), ("nmse", "normalised squared error after the best scale (1 = no information)")):
            lines.append(f"{title}, mean ± std over {len(kd['seeds'])} seeds:")
            lines.append("")
            lines.append("| estimator | " + " | ".join(f"N={n}" for n in ns) + " |")
            lines.append("|---|" + "---|" * len(ns))
            for name, curve in kd["curves"].items():
                cells = [f"{_f(m)} ± {_f(s)}" for m, s in zip(curve[metric]["mean"], curve[metric]["std"])]
                lines.append(f"| {LABELS[name]} | " + " | ".join(cells) + " |")
            lines.append("")
        lim, pos = kd["ricl_limit_errors"], kd["ricl_positive_limit_errors"]
        lines.append(f"RICL as N grows (every reachable state visited, pi-weighted mix of feedback): agreement "
                     f"{_f(lim['agreement'])}, nmse {_f(lim['nmse'])}; positive-only phrasing: agreement {_f(pos['agreement'])}, "
                     f"nmse {_f(pos['nmse'])}.")
        lines.append("")
        lines.append("| state | pi(go left) | exact A(go left) (visit-weighted) | RICL A(go left) if 'go left' taken | if 'go right' taken | RICL limit | positive-only |")
        lines.append("|---|---|---|---|---|---|---|")
        for s in kd["states"]:
            name = f"cell {s['pos'] + 1}{', key' if s['has_key'] else ''}"
            lines.append(f"| {name} | {_f(s['pi'][0])} | {_f(s['exact_advantage_visit_weighted'][0], 4)} | "
                         f"{_f(s['ricl_given_taken']['go left'][0])} | {_f(s['ricl_given_taken']['go right'][0])} | "
                         f"{_f(s['ricl_limit'][0])} | {_f(s['ricl_positive'][0])} |")
        lines.append("")
    if results.get("babyai"):
        b = results["babyai"]
        lines.append(f"### BabyAI goto: argmax in the expert's optimal set ({b['states']} distinct states of {b['episodes']} "
                     f"random-policy episodes, history_window {b.get('history_window')}, feedback {b['feedback_position']})")
        lines.append("")
        lines.append("| policy | argmax agreement | ± s.e. | mean pi(optimal set) | most frequent argmax |")
        lines.append("|---|---|---|---|---|")
        names = {"base": "pi (no feedback)", "per_step_recommend": "pi' per-step feedback, `recommend` (default)",
                 "per_step_brief": "pi' per-step feedback, `brief`", "trajectory": "pi' trajectory-level (Reflexion-style)"}
        for key, label in names.items():
            c = b["conditions"][key]
            top = max(c["argmax_counts"].items(), key=lambda kv: kv[1]) if c["argmax_counts"] else ("-", 0)
            lines.append(f"| {label} | {_f(c['agreement'])} | {_f(c['agreement_stderr'])} | {_f(c['optimal_mass']['mean'])} | "
                         f"{top[0]} ({top[1]}/{c['n_states']}) |")
        lines.append(f"| uniform random choice | {_f(b['random_policy_agreement'])} | | | |")
        lines.append("")
    if results.get("priming") and results["priming"]["states"]:
        p = results["priming"]
        lines.append(f"### Priming control: mean change of log pi (nats) vs the plain prompt, {p['states']} BabyAI states "
                     "(X = optimal action, Y = a non-optimal action)")
        lines.append("")
        lines.append("| placement | phrasing | Δ log pi(X) | Δ log pi(Y) | Y raised in | argmax optimal | argmax = Y |")
        lines.append("|---|---|---|---|---|---|---|")
        for pos in p["positions"]:
            for ph in p["phrasings"]:
                c = p["table"][pos][ph]
                dx, dy = c["delta_logp_optimal_x"], c["delta_logp_wrong_y"]
                lines.append(f"| {pos} | {ph} | {dx['mean']:+.2f} ± {dx['std']:.2f} | {dy['mean']:+.2f} ± {dy['std']:.2f} | "
                             f"{_f(c['frac_wrong_y_raised'])} | {_f(c['argmax_in_optimal'])} | {_f(c['argmax_is_y'])} |")
        lines.append(f"| (plain prompt) | - | 0 | 0 | - | {_f(p['base_argmax_in_optimal'])} | {_f(p['base_argmax_is_y'])} |")
        lines.append("")
        lines.append("Understanding contrast, Δ log pi(Y) for \"'Y' is the best action\" minus for \"'Y' was a mistake\" "
                     "(a model that reads the words: clearly > 0; pure priming: about 0): " + ", ".join(
                         f"{pos} {c['wrong_positive_minus_negative_on_y']:+.2f}" for pos, c in p["contrast"].items()))
        lines.append("")
    rec = results.get("recommendation") or {}
    if rec.get("supported_style"):
        lines.append(f"Supported default phrasing of the scripted BabyAI reflector: **{rec['supported_style']}** "
                     f"(Δ log pi(Y) under \"'Y' was a mistake\": {rec['delta_logp_y_negative']:+.2f}; "
                     f"the recommend style raises the mistaken action it names by {rec['delta_logp_y_reflector_recommend']:+.2f}).")
        lines.append("")
    t = results.get("elapsed_seconds", {})
    lines.append("Elapsed: " + ", ".join(f"{k} {v:.0f} s" for k, v in t.items()) + f"; prompts scored: {results.get('prompts_scored')}")
    return "\n".join(lines)


# ----------------------------------------------------------------------------------------------
# CLI
# ----------------------------------------------------------------------------------------------


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--model", default="default", help="default (SmolLM2-135M-Instruct), tiny, or a path/id")
    parser.add_argument("--seeds", type=int, default=5, help="seeds of the key-door trajectory samples")
    parser.add_argument("--parts", default=",".join(PARTS), help=f"comma-separated subset of {PARTS}")
    parser.add_argument("--output", default="docs/benchmarks/ricl_evidence.json")
    parser.add_argument("--plot", default="docs/benchmarks/ricl_keydoor.png", help="PNG of part 1 ('' for none)")
    parser.add_argument("--trajectories", default=DEFAULT_TRAJECTORIES, help="key-door N values")
    parser.add_argument("--keydoor-lengths", default="7,5", help="corridor lengths (the first is the main one)")
    parser.add_argument("--babyai-episodes", type=int, default=8, help="random-policy BabyAI goto episodes")
    parser.add_argument("--babyai-steps", type=int, default=15, help="step cap per BabyAI episode")
    parser.add_argument("--babyai-states", type=int, default=48, help="distinct BabyAI states scored in part 2")
    parser.add_argument("--babyai-history", type=int, default=0,
                        help="history_window of the BabyAI prompts (0: the state only, as in part 1; 2: the paper's)")
    parser.add_argument("--babyai-seed", type=int, default=1000)
    parser.add_argument("--priming-states", type=int, default=16, help="BabyAI states of part 3 (a subset of part 2's)")
    parser.add_argument("--feedback-position", default="after_observation", choices=FEEDBACK_POSITIONS,
                        help="placement for parts 1 and 2 (part 3 measures all)")
    parser.add_argument("--beta", type=float, default=1.0)
    parser.add_argument("--batch-size", type=int, default=16)
    parser.add_argument("--threads", type=int, default=1,
                        help="torch threads (default 1: on shared cores a second thread spins against other jobs; "
                             "0 leaves torch's default)")
    return parser.parse_args(argv)


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    args = parse_args(argv)
    parts = [p.strip() for p in args.parts.split(",") if p.strip()]
    unknown = [p for p in parts if p not in PARTS]
    if unknown:
        raise SystemExit(f"unknown parts {unknown}; choose from {PARTS}")
    if args.threads:
        torch.set_num_threads(args.threads)
    ns = sorted({int(n) for n in args.trajectories.split(",")})
    seeds = list(range(args.seeds))
    log = lambda msg: print(msg, flush=True)  # noqa: E731
    t0 = time.perf_counter()
    model, tokenizer = load_model(None if args.model == "default" else args.model)
    cs = CachedScorer(ActionScorer(model, tokenizer, batch_size=args.batch_size))
    elapsed = {"load_model": time.perf_counter() - t0}
    results: dict[str, Any] = {
        "command": "python benchmarks/signal/ricl_evidence.py " + " ".join(argv if argv is not None else sys.argv[1:]),
        "model": args.model, "parts": parts,
        "machine": f"{platform.machine()}, {os.cpu_count()} cpus, torch {torch.__version__}, {torch.get_num_threads()} threads",
    }
    if "keydoor" in parts:
        start = time.perf_counter()
        log("part 1: key-door")
        results["keydoor"] = [run_keydoor(cs, int(L), seeds, ns, args.beta, args.feedback_position, log)
                              for L in args.keydoor_lengths.split(",")]
        elapsed["keydoor"] = time.perf_counter() - start
        log(f"  elapsed {elapsed['keydoor']:.0f} s")
    episodes, states = [], []
    if "babyai" in parts or "priming" in parts:
        episodes = babyai_episodes(args.babyai_episodes, args.babyai_steps, args.babyai_seed, args.babyai_history)
        states = select_states(episodes, args.babyai_states)
    if "babyai" in parts:
        start = time.perf_counter()
        log("part 2: BabyAI goto agreement")
        results["babyai"] = run_babyai(cs, episodes, states, args.feedback_position, log)
        results["babyai"]["history_window"] = args.babyai_history
        elapsed["babyai"] = time.perf_counter() - start
        log(f"  elapsed {elapsed['babyai']:.0f} s")
    if "priming" in parts:
        start = time.perf_counter()
        log("part 3: priming control")
        results["priming"] = run_priming(cs, states, args.priming_states, args.babyai_seed, log)
        elapsed["priming"] = time.perf_counter() - start
        log(f"  elapsed {elapsed['priming']:.0f} s")
    results["recommendation"] = recommendation(results, args.feedback_position)
    elapsed["total"] = time.perf_counter() - t0
    results["elapsed_seconds"] = elapsed
    results["prompts_scored"] = cs.scored
    results["prompts_requested"] = cs.requested
    results["scoring_seconds"] = cs.seconds
    if args.plot and results.get("keydoor"):
        plot_keydoor(results["keydoor"], args.plot)
    results["summary_markdown"] = summary_markdown(results)
    os.makedirs(os.path.dirname(args.output) or ".", exist_ok=True)
    with open(args.output, "w") as handle:
        json.dump(results, handle, indent=1, allow_nan=True)
    print()
    print(results["summary_markdown"])
    return results


if __name__ == "__main__":
    main()
