"""In-context signal: how far feedback in the prompt moves the default model toward the expert.

On a fixed set of held-out BabyAI goto states (reset seeds from 200_000 up: the trainer trains
from seed 0 and evaluates from 100_000), for every cell (state source, history_window, reflector
style, feedback position), this compares

* pi: the model on the plain prompt (the rollout's own prompt, no feedback);
* pi': the same prompt with the scripted expert's per-step hindsight feedback
  (:class:`~ricol_trl.reflectors.BabyAIHindsightReflector` in that style, inserted by
  :func:`~ricol_trl.prompts.with_feedback` at that position);
* pi*: the RICOL trust-region target pi* ∝ pi^(1-alpha) pi'^alpha
  (:func:`~ricol_trl.advantages.ricl_target`) for alpha in 0.25, 0.5, 1.0,

against the planner's optimal action set O (``Reflection.optimal_actions``): the mean pi(O), the
rate at which the argmax lies in O, the mean log-prob shift log pi'(a) - log pi(a) of the
recommended action and of every other action (and of "pick up" alone), each with a 95 % interval
(normal approximation, 1.96 s.e.; Wilson for rates).

States come from two sources, each with history_window 0 and 2 (the prompt shows the last H
steps): uniform-random-policy episodes (``random``) and episodes of the model itself, sampled at
temperature 1 (``model``). At most ``--per-episode`` states per episode, evenly spread over the
episode's usable steps; a state is usable when it comes at step ``--min-step`` or later (default:
the largest H, so every prompt shows its full history), the planner finds a plan with an optimal
set smaller than the action set, and it is new to this (source, H) (by mission and observation).
Random episodes are the same for every H (same seeds, same action draws), so their states are
paired across H; the model's episodes depend on the prompt it acts on, so its states are not.

Primary and secondary cells. Scoring is the cost (about 0.5 s per prompt on one shared CPU core),
so the cells differ in state count: the **primary** cells (the first history window, styles
``--primary-styles``, position ``--primary-position``) use ``--states`` states per source; every
other cell uses the first ``--grid-states`` of them (the same states in every secondary cell, so
secondary cells are paired with each other and with the primary ones on that subset). The
history windows after the first are scored at ``--positions-other-h`` only (default: the primary
position; ``all`` gives the full cartesian grid at about 1.5x the time). Every
figure records its own ``n``. Scores are cached by prompt text (no prompt is scored twice); the
plain prompts of the model's own episodes are not scored again at all: their pi is the
``action_logprobs`` the policy sampled from (same scorer, temperature 1).

    python benchmarks/signal/icl_signal.py                          # default model, ~8 min on 2 shared cores
    python benchmarks/signal/icl_signal.py --model tiny --states 4 --grid-states 2 --episode-steps 4   # smoke

Writes ``--output`` (JSON: every figure, the command line, state counts, seconds, per-state
probabilities) and prints the markdown tables of ``docs/icl_signal.md``.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import math
import os
import platform
import sys
import time
from typing import Any, Sequence

import numpy as np
import torch

from ricol_trl.advantages import ricl_target
from ricol_trl.models import load_default_model, make_tiny_model
from ricol_trl.prompts import FEEDBACK_POSITIONS, WindowedPrompter, with_feedback
from ricol_trl.reflectors import BabyAIHindsightReflector
from ricol_trl.rollout import RandomPolicy, ScoringPolicy, RolloutSettings, collect_rollouts
from ricol_trl.scoring import ActionScorer

ENV = "babyai/goto"
SOURCES = ("random", "model")
STYLES = ("brief", "action", "recommend")
ALPHAS = (0.25, 0.5, 1.0)
Z = 1.96
MIN_SEED = 200_000  # trainer: seeds 0.. (train) and 100_000.. (eval)
MODEL_SEED_OFFSET = 50_000  # the model's episodes use other seeds than the random ones


# ----------------------------------------------------------------------------------------------
# Scoring, cached by prompt text
# ----------------------------------------------------------------------------------------------


class CachedScorer:
    """``ActionScorer`` behind a cache keyed by (prompt messages, action set). ``scored`` counts
    the prompts actually scored, ``seeded`` those whose scores came from the rollouts."""

    def __init__(self, scorer: ActionScorer):
        self.scorer = scorer
        self.cache: dict[str, np.ndarray] = {}
        self.scored = self.requested = self.seeded = 0
        self.seconds = 0.0

    @staticmethod
    def key(prompt, actions: Sequence[str]) -> str:
        return json.dumps([prompt, list(actions)], ensure_ascii=False)

    def seed(self, prompt, actions: Sequence[str], logprobs: Sequence[float]) -> None:
        """Record known log-probs (the policy's own, from a rollout) for a prompt."""
        key = self.key(prompt, actions)
        if key not in self.cache:
            lp = torch.tensor(list(logprobs), dtype=torch.float64)
            self.cache[key] = (lp - torch.logsumexp(lp, 0)).numpy()
            self.seeded += 1

    def logprobs(self, prompts: Sequence, actions: Sequence[str]) -> list[np.ndarray]:
        """log pi(a|x) over the action set (float64, renormalised), one array per prompt."""
        keys = [self.key(p, actions) for p in prompts]
        todo: dict[str, int] = {}
        for i, key in enumerate(keys):
            if key not in self.cache and key not in todo:
                todo[key] = i
        self.requested += len(keys)
        if todo:
            index = list(todo.values())
            start = time.perf_counter()
            scores = self.scorer.score([prompts[i] for i in index], list(actions))
            self.seconds += time.perf_counter() - start
            self.scored += len(index)
            for row, i in enumerate(index):
                lp = scores.logprobs[row, : len(actions)].double()
                self.cache[keys[i]] = (lp - torch.logsumexp(lp, 0)).numpy()
        return [self.cache[key] for key in keys]


# ----------------------------------------------------------------------------------------------
# Intervals
# ----------------------------------------------------------------------------------------------


def mean_ci(values: Sequence[float]) -> dict[str, float]:
    """Mean with a 95 % normal-approximation interval (mean ± 1.96 s.e., s.e. from the sample
    standard deviation); no interval (NaN) below 2 values."""
    a = np.asarray(list(values), dtype=float)
    n = int(a.size)
    if n == 0:
        return {"mean": float("nan"), "low": float("nan"), "high": float("nan"), "n": 0}
    mean = float(a.mean())
    half = Z * float(a.std(ddof=1)) / math.sqrt(n) if n > 1 else float("nan")
    return {"mean": mean, "low": mean - half, "high": mean + half, "n": n}


def wilson(hits: int, n: int) -> dict[str, float]:
    """Rate with its 95 % Wilson score interval."""
    from ricol_trl.trajectories import success_interval

    if n == 0:
        return {"rate": float("nan"), "low": float("nan"), "high": float("nan"), "hits": 0, "n": 0}
    low, high = success_interval(hits / n, n, Z)
    return {"rate": hits / n, "low": low, "high": high, "hits": int(hits), "n": int(n)}


# ----------------------------------------------------------------------------------------------
# States
# ----------------------------------------------------------------------------------------------


def _quiet_rollouts(policy, seeds: list[int], history_window: int, max_steps: int):
    with contextlib.redirect_stdout(io.StringIO()):  # minigrid prints while sampling levels
        ds = collect_rollouts(policy, ENV, num_episodes=len(seeds), num_envs=len(seeds), seeds=seeds,
                              prompter=WindowedPrompter(history_window),
                              settings=RolloutSettings(max_episode_steps=max_steps, progress=False))
    grouped: dict[int, list] = {}
    for row in ds.to_list():
        grouped.setdefault(int(row["seed"]), []).append(row)
    return [sorted(grouped[s], key=lambda r: r["step"]) for s in seeds if s in grouped]


def pick_states(episodes: list[list[dict]], want: int, per_episode: int, expert: BabyAIHindsightReflector,
                seen: set, out: list, min_step: int = 0) -> None:
    """Append to ``out`` up to ``per_episode`` usable states of each episode (steps >= ``min_step``),
    evenly spread over its usable steps, until ``want`` are chosen; ``seen`` holds the (mission,
    observation) keys already chosen."""
    for rows in episodes:
        if len(out) >= want:
            return
        usable, local = [], set()
        for row in rows:
            key = (row["mission"], row["observation"])
            if row["step"] < min_step or key in seen or key in local:
                continue
            refl = expert.reflect_row(row)
            if refl.feedback is None or not refl.optimal_actions or len(refl.optimal_actions) >= len(row["actions"]):
                continue
            local.add(key)
            usable.append((row, refl))
        if len(usable) > per_episode:
            usable = [usable[i] for i in sorted(set(np.linspace(0, len(usable) - 1, per_episode).round().astype(int)))]
        for row, refl in usable[: want - len(out)]:
            seen.add((row["mission"], row["observation"]))
            out.append({"row": row, "optimal": list(refl.optimal_actions), "recommended": refl.recommended_action})


def collect_states(source: str, history_window: int, want: int, args, cs: CachedScorer, expert,
                   log=print) -> dict[str, Any]:
    """``want`` usable states of one source at one history window, with the episodes' bookkeeping."""
    per = args.per_episode
    states: list[dict] = []
    seen: set = set()
    seeds_used: list[int] = []
    steps = 0
    if source == "random":
        # A fixed episode set for every H (the random draws do not depend on the prompt), sized
        # for the largest request, so the states of H = 0 and H = 2 are the same.
        n = 2 * math.ceil(args.states / per) + 2
        seeds = [args.seed + i for i in range(n)]
        episodes = _quiet_rollouts(RandomPolicy(seed=args.seed), seeds, history_window, args.episode_steps)
        seeds_used, steps = seeds, sum(map(len, episodes))
        pick_states(episodes, want, per, expert, seen, states, args.min_step)
    else:
        policy = ScoringPolicy(cs.scorer, seed=args.seed + history_window)
        next_seed = args.seed + MODEL_SEED_OFFSET
        for _ in range(args.max_rounds):
            if len(states) >= want:
                break
            n = math.ceil((want - len(states)) / per) + 1
            seeds = list(range(next_seed, next_seed + n))
            next_seed += n
            start = time.perf_counter()
            episodes = _quiet_rollouts(policy, seeds, history_window, args.episode_steps)
            for rows in episodes:
                for row in rows:  # pi of these prompts is what the policy sampled from
                    cs.seed(row["prompt"], row["actions"], row["action_logprobs"])
            seeds_used += seeds
            steps += sum(map(len, episodes))
            pick_states(episodes, want, per, expert, seen, states, args.min_step)
            log(f"    model rollouts H={history_window}: {n} episodes, {sum(map(len, episodes))} steps in "
                f"{time.perf_counter() - start:.0f} s -> {len(states)} states")
    return {"states": states, "episode_seeds": seeds_used, "episodes": len(seeds_used), "steps": steps}


# ----------------------------------------------------------------------------------------------
# Figures of one cell
# ----------------------------------------------------------------------------------------------


def cell_figures(actions: Sequence[str], states: Sequence[dict], base: Sequence[np.ndarray],
                 icl: Sequence[np.ndarray]) -> dict[str, Any]:
    """Every figure of one (source, H, style, position) cell over its states."""
    actions = list(actions)
    n = len(states)
    opt_masks = np.zeros((n, len(actions)), dtype=bool)
    for i, s in enumerate(states):
        opt_masks[i, [actions.index(a) for a in s["optimal"]]] = True
    lp0 = np.stack(base) if n else np.zeros((0, len(actions)))
    lp1 = np.stack(icl) if n else np.zeros((0, len(actions)))
    rec = np.array([actions.index(s["recommended"]) for s in states], dtype=int)

    def mass(lp):
        return (np.exp(lp) * opt_masks).sum(1)

    def agree(lp):
        hits = int(opt_masks[np.arange(n), lp.argmax(1)].sum()) if n else 0
        return wilson(hits, n)

    delta = lp1 - lp0
    other = ~np.eye(len(actions), dtype=bool)[rec] if n else np.zeros((0, len(actions)), dtype=bool)
    out: dict[str, Any] = {
        "n_states": n,
        "optimal_mass_pi": mean_ci(mass(lp0)),
        "optimal_mass_pi_prime": mean_ci(mass(lp1)),
        "optimal_mass_gain": mean_ci(mass(lp1) - mass(lp0)),
        "agreement_pi": agree(lp0),
        "agreement_pi_prime": agree(lp1),
        "delta_logp_recommended": mean_ci(delta[np.arange(n), rec]),
        "delta_logp_others": mean_ci([delta[i, other[i]].mean() for i in range(n)]),
        "delta_logp_per_action_not_recommended": {a: mean_ci(delta[other[:, k], k]) for k, a in enumerate(actions)},
        "argmax_counts_pi": _counts(actions, lp0),
        "argmax_counts_pi_prime": _counts(actions, lp1),
        "pi_star": {},
    }
    out["delta_logp_pick_up"] = out["delta_logp_per_action_not_recommended"].get("pick up", mean_ci([]))
    for alpha in ALPHAS:
        if n:
            star = ricl_target(torch.tensor(lp0), torch.tensor(lp1)[None], alpha, return_log=True, renormalise=True).numpy()
        else:
            star = lp0
        out["pi_star"][str(alpha)] = {"optimal_mass": mean_ci(mass(star)), "agreement": agree(star)}
    return out


def _counts(actions, lp) -> dict[str, int]:
    counts = {a: 0 for a in actions}
    for k in lp.argmax(1) if len(lp) else []:
        counts[actions[int(k)]] += 1
    return counts


# ----------------------------------------------------------------------------------------------
# Summary
# ----------------------------------------------------------------------------------------------


def _ci(x: dict[str, float], digits: int = 2, signed: bool = False) -> str:
    value = x.get("mean", x.get("rate"))
    if value is None or not np.isfinite(value):
        return "-"
    fmt = f"{{:+.{digits}f}}" if signed else f"{{:.{digits}f}}"
    if not np.isfinite(x["low"]):
        return fmt.format(value)
    return f"{fmt.format(value)} [{fmt.format(x['low'])}, {fmt.format(x['high'])}]"


def _paired_table(results: dict[str, Any]) -> list[str]:
    """pi(O) and agreement under pi' of every cell on the same (secondary) states: the primary
    cells restricted to the first --grid-states states, so every entry of a row is paired."""
    cells = results["cells"]
    if not cells:
        return []
    columns = sorted({(c["history_window"], c["position"]) for c in cells},
                     key=lambda hp: (results["settings"]["histories"].index(hp[0]), FEEDBACK_POSITIONS.index(hp[1])))
    lines = ["", "### Paired: the same states in every column", "",
             "pi(O) under pi', then argmax agreement under pi', on the states every cell shares (the first "
             "`--grid-states` of each source; for the random source they are also the same states at every H). "
             "'pi' columns: no feedback.", "",
             "| source | style | n | " + " | ".join(f"pi H={h}" for h in results["settings"]["histories"]) + " | "
             + " | ".join(f"H={h} {p}" for h, p in columns) + " |",
             "|---|---|---|" + "---|" * (len(results["settings"]["histories"]) + len(columns))]
    for source in results["sources"]:
        for style in results["settings"]["styles"]:
            row = {}
            for c in cells:
                if c["source"] == source and c["style"] == style:
                    row[c["history_window"], c["position"]] = c.get("on_grid_states", c)
            if not row:
                continue
            n = min(f["n_states"] for f in row.values())
            base = []
            for h in results["settings"]["histories"]:
                f = next((f for (hh, _), f in row.items() if hh == h), None)
                base.append(f"{f['optimal_mass_pi']['mean']:.2f} / {f['agreement_pi']['rate']:.2f}" if f else "-")
            entries = [f"{row[hp]['optimal_mass_pi_prime']['mean']:.2f} / {row[hp]['agreement_pi_prime']['rate']:.2f}"
                       if hp in row else "-" for hp in columns]
            lines.append(f"| {source} | {style} | {n} | " + " | ".join(base) + " | " + " | ".join(entries) + " |")
    return lines


def summary_markdown(results: dict[str, Any]) -> str:
    lines = ["### Signal: pi (no feedback) vs pi' (feedback in the prompt)", "",
             "pi(O) = probability on the expert's optimal set; agree = argmax in O; Δ log pi: log pi' - log pi "
             "(nats, renormalised over the 6 actions) of the recommended action, the mean over the other five, "
             "and of 'pick up' where it is not recommended. 95 % intervals in brackets (Wilson for agree). "
             "Primary cells in bold.", "",
             "| source | H | style | position | n | pi(O) under pi | pi(O) under pi' | agree pi | agree pi' | "
             "Δ log pi(rec) | Δ log pi(others) | Δ log pi(pick up) |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for c in results["cells"]:
        b = "**" if c["primary"] else ""
        lines.append(f"| {c['source']} | {c['history_window']} | {b}{c['style']}{b} | {c['position']} | {c['n_states']} | "
                     f"{_ci(c['optimal_mass_pi'])} | {b}{_ci(c['optimal_mass_pi_prime'])}{b} | {_ci(c['agreement_pi'])} | "
                     f"{b}{_ci(c['agreement_pi_prime'])}{b} | {_ci(c['delta_logp_recommended'], signed=True)} | "
                     f"{_ci(c['delta_logp_others'], signed=True)} | {_ci(c['delta_logp_pick_up'], signed=True)} |")
    lines += ["", "### The RICOL target pi* ∝ pi^(1-alpha) pi'^alpha", "",
              "| source | H | style | position | n | " + " | ".join(f"pi*(O) α={a}" for a in ALPHAS) + " | "
              + " | ".join(f"agree α={a}" for a in ALPHAS) + " |",
              "|---|---|---|---|---|" + "---|" * (2 * len(ALPHAS))]
    for c in results["cells"]:
        star = c["pi_star"]
        lines.append(f"| {c['source']} | {c['history_window']} | {c['style']} | {c['position']} | {c['n_states']} | "
                     + " | ".join(_ci(star[str(a)]["optimal_mass"]) for a in ALPHAS) + " | "
                     + " | ".join(_ci(star[str(a)]["agreement"]) for a in ALPHAS) + " |")
    lines += _paired_table(results)
    lines += ["", "States per (source, H): " + "; ".join(
        f"{s} H={h}: {g['n_states']} ({g['episodes']} episodes, chance agreement {g['chance_agreement']:.2f})"
        for s, per_h in results["sources"].items() for h, g in per_h.items())]
    t = results["elapsed_seconds"]
    lines.append("Elapsed: " + ", ".join(f"{k} {v:.0f} s" for k, v in t.items())
                 + f"; prompts scored {results['prompts_scored']}, taken from the rollouts {results['prompts_from_rollouts']}")
    return "\n".join(lines)


# ----------------------------------------------------------------------------------------------
# CLI
# ----------------------------------------------------------------------------------------------


def _list(text: str) -> list[str]:
    return [t.strip() for t in text.split(",") if t.strip()]


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--model", default="default", choices=("default", "tiny"),
                        help="default: SmolLM2-135M-Instruct; tiny: a random tiny model (smoke tests)")
    parser.add_argument("--states", type=int, default=50, help="states per source for the primary cells")
    parser.add_argument("--grid-states", type=int, default=12,
                        help="states per source for every other cell (the first of the primary ones; "
                             "0 or >= --states: all of them)")
    parser.add_argument("--histories", default="0,2", help="history windows (the first is the primary one)")
    parser.add_argument("--styles", default=",".join(STYLES), help=f"reflector styles, of {STYLES}")
    parser.add_argument("--positions", default=",".join(FEEDBACK_POSITIONS), help=f"feedback positions, of {FEEDBACK_POSITIONS}")
    parser.add_argument("--sources", default=",".join(SOURCES), help=f"state sources, of {SOURCES}")
    parser.add_argument("--positions-other-h", default="primary",
                        help="positions scored at the history windows after the first: 'primary' (default: only "
                             "--primary-position, to fit the run in ~8 min), 'all' (every --positions) or a list")
    parser.add_argument("--primary-styles", default="action,brief", help="styles of the primary cells")
    parser.add_argument("--primary-position", default="after_observation", help="position of the primary cells")
    parser.add_argument("--per-episode", type=int, default=3, help="at most this many states per episode")
    parser.add_argument("--episode-steps", type=int, default=8, help="step cap of the episodes")
    parser.add_argument("--min-step", type=int, default=None,
                        help="only states at this step or later (default: the largest history window, so every "
                             "prompt shows its full history and the states are the same for every H)")
    parser.add_argument("--max-rounds", type=int, default=4, help="rounds of model rollouts to find enough states")
    parser.add_argument("--seed", type=int, default=MIN_SEED,
                        help=f"first reset seed (>= {MIN_SEED}); the model's episodes start at seed + {MODEL_SEED_OFFSET}")
    parser.add_argument("--output", default="docs/benchmarks/icl_signal.json")
    parser.add_argument("--batch-size", type=int, default=16)
    parser.add_argument("--threads", type=int, default=1,
                        help="torch threads (default 1: a second thread spins against other jobs on shared "
                             "cores; 0 leaves torch's default)")
    args = parser.parse_args(argv)
    for name, allowed in (("histories", None), ("styles", STYLES), ("positions", FEEDBACK_POSITIONS), ("sources", SOURCES)):
        values = _list(getattr(args, name))
        if not values:
            parser.error(f"--{name} is empty")
        if allowed is not None and any(v not in allowed for v in values):
            parser.error(f"--{name} {values}: choose from {allowed}")
        setattr(args, name, [int(v) for v in values] if name == "histories" else values)
    if any(h < 0 for h in args.histories):
        parser.error("history windows must be >= 0")
    args.primary_styles = _list(args.primary_styles)
    if args.positions_other_h == "primary":
        args.positions_other_h = [p for p in args.positions if p == args.primary_position] or args.positions[:1]
    elif args.positions_other_h == "all":
        args.positions_other_h = list(args.positions)
    else:
        args.positions_other_h = _list(args.positions_other_h)
        if any(p not in args.positions for p in args.positions_other_h):
            parser.error("--positions-other-h must be a subset of --positions")
    if args.seed < MIN_SEED:
        parser.error(f"--seed must be >= {MIN_SEED}: lower seeds are training (0..) or evaluation (100_000..) seeds")
    if args.states < 1 or args.per_episode < 1 or args.episode_steps < 1:
        parser.error("--states, --per-episode and --episode-steps must be >= 1")
    if args.min_step is None:
        args.min_step = max(args.histories)
    if args.min_step >= args.episode_steps:
        parser.error("--min-step must be below --episode-steps")
    if args.grid_states <= 0 or args.grid_states > args.states:
        args.grid_states = args.states
    return args


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    args = parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    log = lambda msg: print(msg, flush=True)  # noqa: E731
    t0 = time.perf_counter()
    model, tokenizer = load_default_model(device="cpu") if args.model == "default" else make_tiny_model()
    cs = CachedScorer(ActionScorer(model, tokenizer, batch_size=args.batch_size))
    elapsed = {"load_model": time.perf_counter() - t0}
    experts = {style: BabyAIHindsightReflector(style=style) for style in args.styles}
    planner = BabyAIHindsightReflector(style="brief")  # recommended/optimal actions do not depend on the style
    primary_h = args.histories[0]

    def is_primary(h, style, position):
        return h == primary_h and style in args.primary_styles and position == args.primary_position

    cells, sources, examples = [], {}, {}
    for source in args.sources:
        sources[source] = {}
        for h in args.histories:
            start = time.perf_counter()
            any_primary = any(is_primary(h, s, p) for s in args.styles for p in args.positions)
            want = args.states if any_primary else args.grid_states
            got = collect_states(source, h, want, args, cs, planner, log)
            states = got["states"]
            rollout_s = time.perf_counter() - start
            actions = list(states[0]["row"]["actions"]) if states else []
            n_all = len(states)
            n_grid = min(args.grid_states, n_all)
            base_all = cs.logprobs([s["row"]["prompt"] for s in states], actions) if states else []
            per_state = [{"seed": int(s["row"]["seed"]), "step": int(s["row"]["step"]), "mission": s["row"]["mission"],
                          "action_taken": s["row"]["action_played"], "optimal": s["optimal"],
                          "recommended": s["recommended"], "pi": np.exp(lp).round(4).tolist(), "pi_prime": {}}
                         for s, lp in zip(states, base_all)]
            for style in args.styles:
                texts = [experts[style].reflect_row(s["row"]).feedback for s in states]
                if texts:
                    examples.setdefault(style, texts[0])
                for position in args.positions if h == primary_h else args.positions_other_h:
                    n = n_all if is_primary(h, style, position) else n_grid
                    prompts = [with_feedback(s["row"]["prompt"], t, position) for s, t in zip(states[:n], texts[:n])]
                    icl = cs.logprobs(prompts, actions) if prompts else []
                    figures = cell_figures(actions, states[:n], base_all[:n], icl)
                    if n > n_grid:  # the same figures on the secondary cells' states, for paired comparisons
                        figures["on_grid_states"] = cell_figures(actions, states[:n_grid], base_all[:n_grid], icl[:n_grid])
                    cells.append({"source": source, "history_window": h, "style": style, "position": position,
                                  "primary": is_primary(h, style, position), **figures})
                    for record, lp in zip(per_state, icl):
                        record["pi_prime"][f"{style}/{position}"] = np.exp(lp).round(4).tolist()
            sources[source][str(h)] = {
                "n_states": n_all, "n_states_secondary_cells": n_grid, "episodes": got["episodes"], "steps": got["steps"],
                "episode_seeds": [min(got["episode_seeds"]), max(got["episode_seeds"])] if got["episode_seeds"] else [],
                "chance_agreement": float(np.mean([len(s["optimal"]) / len(actions) for s in states])) if states else float("nan"),
                "optimal_set_size": mean_ci([len(s["optimal"]) for s in states]),
                "recommended_counts": {a: sum(s["recommended"] == a for s in states) for a in actions},
                "states": per_state,
            }
            elapsed[f"{source}_h{h}"] = time.perf_counter() - start
            log(f"  {source} H={h}: {n_all} states ({n_grid} in secondary cells), {elapsed[f'{source}_h{h}']:.0f} s "
                f"(states {rollout_s:.0f} s); scored so far {cs.scored}")
    # pairing of the random source's states across history windows
    pairing = {}
    if "random" in sources and len(args.histories) > 1:
        ref = sources["random"][str(primary_h)]["states"]
        for h in args.histories[1:]:
            other = sources["random"][str(h)]["states"]
            same = sum((a["seed"], a["step"]) == (b["seed"], b["step"]) for a, b in zip(ref, other))
            pairing[str(h)] = {"same_states_as_primary": same, "of": len(other)}
    elapsed["total"] = time.perf_counter() - t0
    results: dict[str, Any] = {
        "command": " ".join(["python benchmarks/signal/icl_signal.py", *(argv if argv is not None else sys.argv[1:])]),
        "model": args.model, "env": ENV,
        "settings": {k: v for k, v in vars(args).items() if k != "output"},
        "alphas": list(ALPHAS),
        "machine": f"{platform.machine()}, {os.cpu_count()} cpus, torch {torch.__version__}, {torch.get_num_threads()} threads",
        "state_count": {s: {h: g["n_states"] for h, g in per_h.items()} for s, per_h in sources.items()},
        "states_total": sum(g["n_states"] for per_h in sources.values() for g in per_h.values()),
        "random_states_paired_across_h": pairing,
        "feedback_examples": examples,
        "cells": cells,
        "sources": sources,
        "elapsed_seconds": elapsed,
        "seconds": elapsed["total"],
        "prompts_scored": cs.scored, "prompts_requested": cs.requested, "prompts_from_rollouts": cs.seeded,
        "scoring_seconds": cs.seconds,
    }
    results["summary_markdown"] = summary_markdown(results)
    os.makedirs(os.path.dirname(args.output) or ".", exist_ok=True)
    with open(args.output, "w") as handle:
        json.dump(results, handle, indent=1, allow_nan=True)
    print()
    print(results["summary_markdown"])
    return results


if __name__ == "__main__":
    main()
