"""Both prompts of a state in one pass: RICL's scoring with and without shared trunks, side by side.

On real BabyAI goto rows with feedback -- a uniformly random policy's rollout reflected by the
privileged expert (the README recipe's reflector and phrasing) -- the default model
(SmolLM2-135M-Instruct) scores every row's plain prompt and its prompt with feedback
(:func:`ricol_trl.ricl.score_with_feedback`, one scorer call per chunk of rows) with
``ActionScorer(share_trunks=True)`` (the default: the observation, which both prompts share after
the instruction, runs once) and ``share_trunks=False`` (each prompt its own row, as before),
alternating which goes first over ``--rounds``, with no score memo, in ``--precision``. Reported:
seconds per row per mode and round, the ratio shared / apart of each round and their median (the
figure to read on a noisy machine), the tokens each mode forwarded, and the largest difference of
their log pi and log pi' (float rounding).

    python benchmarks/cost/one_pass_scoring.py --output docs/benchmarks/one_pass_scoring.json   # ~5 minutes
    python benchmarks/cost/one_pass_scoring.py --model tiny --episodes 2 --rounds 1 --output /tmp/o.json   # smoke
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import sys
import time

import torch

from ricol_trl.models import load_model
from ricol_trl.prompts import WindowedPrompter
from ricol_trl.reflectors import make_reflector, reflect_dataset
from ricol_trl.ricl import score_with_feedback
from ricol_trl.rollout import RandomPolicy, RolloutSettings, collect_rollouts
from ricol_trl.scoring import ActionScorer

MODES = {"shared": True, "apart": False}


def rows_with_feedback(episodes: int, max_steps: int, seed: int):
    """A random policy's goto rows, reflected by the README recipe's expert."""
    data = collect_rollouts(RandomPolicy(seed=seed), "babyai/goto", num_episodes=episodes, num_envs=episodes,
                            seed=seed, prompter=WindowedPrompter(0),
                            settings=RolloutSettings(max_episode_steps=max_steps, progress=False))
    reflector = make_reflector("expert", "babyai/goto", style="action", unseen="search")
    return reflect_dataset(data, reflector, num_samples=1, progress=False)


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--model", default="default")
    parser.add_argument("--episodes", type=int, default=4)
    parser.add_argument("--max-steps", type=int, default=12)
    parser.add_argument("--precision", choices=("bf16", "fp32"), default="bf16")
    parser.add_argument("--rounds", type=int, default=3, help="rounds, alternating which mode goes first (default 3)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=1, help="torch intra-op threads (default 1, 0: torch's)")
    parser.add_argument("--output", default="docs/benchmarks/one_pass_scoring.json")
    args = parser.parse_args(argv)
    if args.rounds < 1 or args.episodes < 1 or args.max_steps < 1:
        parser.error("--rounds, --episodes and --max-steps must be >= 1")
    if args.threads:
        torch.set_num_threads(args.threads)
    started = time.perf_counter()
    model, tokenizer = load_model(None if args.model == "default" else args.model, dtype=torch.float32)
    data = rows_with_feedback(args.episodes, args.max_steps, args.seed)
    scorers = {mode: ActionScorer(model, tokenizer, precision=args.precision, share_trunks=share)
               for mode, share in MODES.items()}
    seconds = {mode: [] for mode in MODES}
    scored = {}
    with torch.no_grad():
        for mode, scorer in scorers.items():   # fills each prefix cache, untimed
            score_with_feedback(data.select(range(2)), scorer, token_level=False, progress=False)
        tokens_before = {mode: scorer.stats["tokens_forwarded"] for mode, scorer in scorers.items()}
        for round_ in range(args.rounds):
            for mode in (list(MODES) if round_ % 2 == 0 else list(MODES)[::-1]):
                begun = time.perf_counter()
                scored[mode] = score_with_feedback(data, scorers[mode], token_level=False, progress=False)
                seconds[mode].append((time.perf_counter() - begun) / len(data))
            print(f"round {round_}: s/row " + ", ".join(f"{m} {v[-1]:.4f}" for m, v in seconds.items()), flush=True)
    tokens = {mode: (scorer.stats["tokens_forwarded"] - tokens_before[mode]) / args.rounds / len(data)
              for mode, scorer in scorers.items()}

    def largest_gap(column):
        gaps = [abs(x - y) for a, b in zip(scored["shared"][column], scored["apart"][column])
                for x, y in zip(_flat(a), _flat(b)) if abs(x) != float("inf")]
        return max(gaps) if gaps else 0.0

    per_round = [s / a for s, a in zip(seconds["shared"], seconds["apart"])]
    result = {
        "command": "python benchmarks/cost/one_pass_scoring.py " + " ".join(sys.argv[1:] if argv is None else argv),
        "machine": platform.processor() or platform.machine(), "torch_threads": torch.get_num_threads(),
        "precision": args.precision, "rows": len(data),
        "rows_with_feedback": sum(1 for f in data["feedback"] if any(f)),
        "seconds_per_row": seconds, "ratio_shared_over_apart": {"per_round": per_round, "median": statistics.median(per_round)},
        "tokens_forwarded_per_row": tokens,
        "max_abs_difference": {"logprobs_base": largest_gap("logprobs_base"), "logprobs_icl": largest_gap("logprobs_icl")},
        "seconds": time.perf_counter() - started,
    }
    print(json.dumps({k: v for k, v in result.items() if k != "seconds_per_row"}, indent=2))
    if args.output:
        with open(args.output, "w") as handle:
            json.dump(result, handle, indent=2)
    return result


def _flat(values):
    for value in values:
        if isinstance(value, list):
            yield from _flat(value)
        else:
            yield value


if __name__ == "__main__":
    main()
