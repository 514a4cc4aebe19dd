"""How long the shortest solution of each BALROG BabyAI task is, from its reset states.

The privileged planner (:func:`ricol_trl.experts.babyai.plan_babyai`, a search on the true state)
gives the fewest actions that complete each episode's mission from its reset. This rules in or
out "the training cap is too short for the task" as the reason a task does not learn: if the
optimal agent finishes within the cap, a training episode that does not is the policy's doing.
No model runs; the seeds are a block of their own (default from 300,000).

    python benchmarks/signal/babyai_solution_lengths.py --episodes 200 --output docs/benchmarks/babyai_solution_lengths.json
"""

from __future__ import annotations

import argparse
import json
import sys

from ricol_trl.envs import make_env, step_cap
from ricol_trl.envs.babyai import MAX_STEPS
from ricol_trl.experts.babyai import plan_babyai


def solution_lengths(task: str, episodes: int, seed: int) -> list[int | None]:
    """The planner's distance from the reset state of ``episodes`` episodes of ``task``."""
    env = make_env(f"babyai/{task}")
    lengths = []
    for i in range(episodes):
        _, info = env.reset(seed=seed + i)
        lengths.append(plan_babyai(info["state"]).distance)
    return lengths


def summary(lengths: list[int | None], caps: dict[str, int]) -> dict:
    """Quantiles of the solved lengths and the share of episodes solvable within each cap."""
    solved = sorted(d for d in lengths if d is not None)
    quantile = lambda q: solved[min(len(solved) - 1, int(q * len(solved)))]  # noqa: E731
    return {"episodes": len(lengths), "unsolved_by_planner": len(lengths) - len(solved),
            "median": quantile(0.5), "p90": quantile(0.9), "max": solved[-1],
            **{f"within_{name}": sum(d <= cap for d in solved) / len(lengths) for name, cap in caps.items()}}


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=200)
    parser.add_argument("--seed", type=int, default=300_000)
    parser.add_argument("--training-cap", type=int, default=20, help="the recipes' training cap (max_episode_steps)")
    parser.add_argument("--output", default="")
    args = parser.parse_args(argv)
    report = {"command": "python benchmarks/signal/babyai_solution_lengths.py " + " ".join(argv if argv is not None else sys.argv[1:]),
              "seeds": [args.seed, args.seed + args.episodes - 1], "tasks": {}}
    for task in MAX_STEPS:
        env_cap = step_cap(f"babyai/{task}")
        row = summary(solution_lengths(task, args.episodes, args.seed), {"training_cap": args.training_cap, "env_cap": env_cap})
        report["tasks"][task] = {"env_cap": env_cap, "training_cap": args.training_cap, **row}
        print(f"{task:>18}: median {row['median']:>2}, 90 % {row['p90']:>2}, max {row['max']:>2}; within the training cap "
              f"{row['within_training_cap']:.0%}, within the env's cap ({env_cap}) {row['within_env_cap']:.0%}", flush=True)
    if args.output:
        with open(args.output, "w") as handle:
            json.dump(report, handle, indent=1)
    return report


if __name__ == "__main__":
    main()
