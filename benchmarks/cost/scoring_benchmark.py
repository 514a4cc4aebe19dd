"""Benchmark: action-set scoring methods and whole rollouts, side by side in one run.

Measures, on the same real BabyAI goto states and the same model (default SmolLM2-135M-Instruct):

* states scored per second by ``naive`` (K padded full sequences per state), ``cache_copy``
  (prompt once, its KV cache copied to the K actions) and ``packed`` (shared-prefix KV cache +
  packed continuations under a 4D mask, the default);
* the **floor**: one forward over only the tokens each state does not share with the batch (its
  prompt suffix, after the same cached prefix), with the vocabulary projection at one position --
  the least work any method that reads every new prompt token can do;
* env steps per second of a whole greedy rollout with the default scorer, and of the
  environments alone (random policy) for reference.

Methods run in interleaved rounds and the median per method is reported, so the ratios come from
one run under the same machine load. Results go to ``docs/benchmarks/scoring.json`` and a
markdown table printed at the end (copied into ``docs/scoring.md``).

    python benchmarks/cost/scoring_benchmark.py              # default model, ~5 minutes on 2 cores
    python benchmarks/cost/scoring_benchmark.py --model tiny # smoke run
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import time

import torch

from ricol_trl.models import load_model
from ricol_trl.prompts import WindowedPrompter
from ricol_trl.rollout import RandomPolicy, ScoringPolicy, RolloutSettings, collect_rollouts
from ricol_trl.scoring import ActionScorer, _decoder_and_head, encode_prompt


def floor_forward(scorer: ActionScorer, prompts) -> None:
    """One forward over each prompt's uncached tokens after the shared cached prefix."""
    prompt_ids = [encode_prompt(scorer.tokenizer, p) for p in prompts]
    with torch.no_grad(), scorer.autocast():
        for start in range(0, len(prompt_ids), scorer.batch_size):
            chunk = prompt_ids[start : start + scorer.batch_size]
            shared, layers = scorer._prefix(chunk)
            suffixes = [ids[shared:] for ids in chunk]
            length = max(map(len, suffixes))
            input_ids = torch.zeros(len(chunk), length, dtype=torch.long)
            mask = torch.zeros(len(chunk), shared + length, dtype=torch.long)
            mask[:, :shared] = 1
            for b, suffix in enumerate(suffixes):
                input_ids[b, : len(suffix)] = torch.tensor(suffix)
                mask[b, shared : shared + len(suffix)] = 1
            positions = (torch.arange(length) + shared)[None].expand(len(chunk), -1)
            cache = scorer._expanded_cache(layers, len(chunk)) if layers is not None else None
            decoder, head = _decoder_and_head(scorer.model)
            hidden = scorer._call(
                decoder, input_ids.to(scorer.device), attention_mask=mask.to(scorer.device),
                position_ids=positions.to(scorer.device), cache=cache, use_cache=cache is not None,
            ).last_hidden_state
            last = torch.tensor([len(s) - 1 for s in suffixes], device=scorer.device)
            head(hidden[torch.arange(len(chunk), device=scorer.device), last])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--model", default="default")
    parser.add_argument("--states", type=int, default=12, help="BabyAI states scored per round")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--batch-size", type=int, default=16)
    parser.add_argument("--precision", default="fp32", choices=["fp32", "bf16"])
    parser.add_argument("--rollout-episodes", type=int, default=4)
    parser.add_argument("--rollout-steps", type=int, default=16, help="step cap per rollout episode")
    parser.add_argument("--threads", type=int, default=None, help="torch intra-op threads (default: torch's)")
    parser.add_argument("--output", default="docs/benchmarks/scoring.json")
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)

    model, tokenizer = load_model(None if args.model == "default" else args.model)
    # Real states: a random-policy rollout of BabyAI goto (diverse observations and histories).
    states = collect_rollouts(RandomPolicy(seed=0), "babyai/goto", num_episodes=4, num_envs=4, seed=100, prompter=WindowedPrompter(history_window=2),
                              settings=RolloutSettings(progress=False))
    picked = states.shuffle(seed=0).select(range(args.states))
    prompts, actions = picked["prompt"], picked["actions"][0]
    lengths = [len(encode_prompt(tokenizer, p)) for p in prompts]

    scorers = {
        method: ActionScorer(model, tokenizer, method=method, batch_size=args.batch_size, precision=args.precision)
        for method in ("naive", "cache_copy", "packed")
    }
    floor_scorer = ActionScorer(model, tokenizer, batch_size=args.batch_size, precision=args.precision)
    # warm-up (first calls build the prefix caches and allocate); prefix caches stay warm, as in a
    # rollout where the instruction prefix is computed once per task
    scorers["packed"].score(prompts[:2], actions)
    floor_forward(floor_scorer, prompts[:2])
    reference = scorers["naive"].score(prompts[:4], actions).sequence_logprobs
    max_diff = (scorers["packed"].score(prompts[:4], actions).sequence_logprobs - reference).abs().max().item()

    timings: dict[str, list[float]] = {name: [] for name in ("naive", "cache_copy", "packed", "floor")}
    for _ in range(args.rounds):
        for name in timings:
            start = time.perf_counter()
            if name == "floor":
                floor_forward(floor_scorer, prompts)
            else:
                scorers[name].score(prompts, actions)
            timings[name].append(time.perf_counter() - start)
    per_second = {name: args.states / statistics.median(values) for name, values in timings.items()}

    def rollout_rate(policy) -> tuple[float, int]:
        start = time.perf_counter()
        ds = collect_rollouts(policy, "babyai/goto", num_episodes=args.rollout_episodes, num_envs=args.rollout_episodes,
                              seed=200, prompter=WindowedPrompter(history_window=2),
                              settings=RolloutSettings(greedy=True, max_episode_steps=args.rollout_steps, progress=False))
        return len(ds) / (time.perf_counter() - start), len(ds)

    policy_rate, policy_steps = rollout_rate(ScoringPolicy(scorers["packed"]))
    env_rate, env_steps = rollout_rate(RandomPolicy(seed=1))

    result = {
        "model": args.model,
        "precision": args.precision,
        "states": args.states,
        "rounds": args.rounds,
        "batch_size": args.batch_size,
        "prompt_tokens_mean": sum(lengths) / len(lengths),
        "prompt_tokens_min": min(lengths),
        "prompt_tokens_max": max(lengths),
        "torch_threads": torch.get_num_threads(),
        "machine": f"{platform.machine()}, {os.cpu_count()} cpus, torch {torch.__version__}",
        "seconds_per_round": {name: statistics.median(v) for name, v in timings.items()},
        "states_per_second": per_second,
        "speedup_vs_naive": {name: per_second[name] / per_second["naive"] for name in per_second},
        "packed_time_over_floor": per_second["floor"] / per_second["packed"],
        "packed_vs_naive_max_abs_diff_nats": max_diff,
        "rollout_env_steps_per_second": policy_rate,
        "rollout_steps": policy_steps,
        "env_only_steps_per_second": env_rate,
        "env_only_steps": env_steps,
    }
    os.makedirs(os.path.dirname(args.output) or ".", exist_ok=True)
    with open(args.output, "w") as handle:
        json.dump(result, handle, indent=2)
    print(json.dumps(result, indent=2))
    print()
    print("| method | states/s | x naive | time / floor |")
    print("|---|---|---|---|")
    for name in ("naive", "cache_copy", "packed", "floor"):
        print(f"| {name} | {per_second[name]:.2f} | {per_second[name] / per_second['naive']:.1f} | "
              f"{per_second['floor'] / per_second[name]:.2f} |")
    print(f"\nrollout (greedy, packed scorer, {args.rollout_episodes} envs): {policy_rate:.2f} env steps/s; "
          f"environments alone: {env_rate:.0f} steps/s")


if __name__ == "__main__":
    main()
