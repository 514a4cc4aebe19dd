"""Zero-shot BabaIsAI: the default model (action-set scoring) vs a uniform policy, per family.

Every one of BALROG's 40 level ids is played with the rollout engine and scorer of ricol-trl:

* the default model (SmolLM2-135M-Instruct), greedy, ``--episodes-per-id`` episodes per id,
  capped at ``--max-steps`` steps (BALROG allows 100; the cap keeps a CPU run short, and an
  episode the expert solves in a few steps that is not won by then is rarely won later);
* a uniformly random policy on the same seeds, with the full 100 steps.

Success rates are reported per family (the rows of docs/envs_babaisai.md) and written to
``docs/benchmarks/babaisai_zero_shot.json``.

    python benchmarks/learning/babaisai_zero_shot.py                  # ~10 minutes on 2 cores
    python benchmarks/learning/babaisai_zero_shot.py --model tiny     # smoke run
"""

from __future__ import annotations

import argparse
import json
import os
import time
from collections import defaultdict

from ricol_trl.envs.babaisai import ENV_IDS
from ricol_trl.models import load_model
from ricol_trl.prompts import WindowedPrompter
from ricol_trl.rollout import RandomPolicy, ScoringPolicy, RolloutSettings, collect_rollouts
from ricol_trl.trajectories import episodes


def family(level_id: str) -> str:
    """The family of a level id: its name without the distractor suffixes."""
    for suffix in ("-distr_obj-irrelevant_rule", "-distr_obj_rule", "-distr_win_rule", "-distr_obj", "-distr_rule"):
        if level_id.endswith(suffix):
            return level_id[: -len(suffix)]
    return level_id


def success_by_family(dataset) -> dict[str, dict[str, float]]:
    wins, counts = defaultdict(int), defaultdict(int)
    for rows in episodes(dataset).values():
        row = dataset[rows[0]]
        name = family(row["env_id"].split("/", 1)[1])
        counts[name] += 1
        wins[name] += int(row["episode_success"])
    return {name: {"episodes": counts[name], "success_rate": wins[name] / counts[name]} for name in sorted(counts)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--model", default="default")
    parser.add_argument("--episodes-per-id", type=int, default=1)
    parser.add_argument("--max-steps", type=int, default=25)
    parser.add_argument("--random-episodes-per-id", type=int, default=10)
    parser.add_argument("--num-envs", type=int, default=20)
    parser.add_argument("--output", default="docs/benchmarks/babaisai_zero_shot.json")
    args = parser.parse_args()

    ids = [f"babaisai/{name}" for name in ENV_IDS]
    model, tokenizer = load_model(None if args.model == "default" else args.model)
    start = time.perf_counter()
    n = len(ids) * args.episodes_per_id
    model_run = collect_rollouts(
        ScoringPolicy(model, tokenizer), ids, num_episodes=n, num_envs=args.num_envs, seed=0, prompter=WindowedPrompter(history_window=2),
        settings=RolloutSettings(greedy=True, max_episode_steps=args.max_steps),
    )
    model_seconds = time.perf_counter() - start
    random_run = collect_rollouts(
        RandomPolicy(seed=0), ids, num_episodes=len(ids) * args.random_episodes_per_id, num_envs=len(ids), seed=0,
        prompter=WindowedPrompter(history_window=2), settings=RolloutSettings(progress=False),
    )
    model_families = success_by_family(model_run)
    random_families = success_by_family(random_run)
    invalid = 1 - sum(model_run["valid_action"]) / len(model_run)
    result = {
        "model": args.model,
        "model_episodes_per_id": args.episodes_per_id,
        "model_max_steps": args.max_steps,
        "random_episodes_per_id": args.random_episodes_per_id,
        "model_seconds": model_seconds,
        "model_steps": len(model_run),
        "model_invalid_action_rate": invalid,
        "model_action_histogram": {a: model_run["action_played"].count(a) for a in sorted(set(model_run["action_played"]))},
        "families": {
            name: {"model": model_families[name], "random": random_families[name]} for name in model_families
        },
    }
    os.makedirs(os.path.dirname(args.output) or ".", exist_ok=True)
    with open(args.output, "w") as handle:
        json.dump(result, handle, indent=2)
    print(f"| family | {args.model} greedy ({args.episodes_per_id}/id, <= {args.max_steps} steps) | random ({args.random_episodes_per_id}/id, 100 steps) |")
    print("|---|---|---|")
    for name, values in result["families"].items():
        m, r = values["model"], values["random"]
        print(f"| {name} | {m['success_rate']:.0%} of {m['episodes']} | {r['success_rate']:.0%} of {r['episodes']} |")
    print(f"\nmodel: {len(model_run)} steps in {model_seconds:.0f} s; actions played: {result['model_action_histogram']}")


if __name__ == "__main__":
    main()
