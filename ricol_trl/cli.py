"""The ``ricol-trl`` command line.

``ricol-trl eval`` plays episodes with a model (the offline default SmolLM2-135M-Instruct unless
told otherwise), prints the success rate, mean return and length, and saves the trajectory
dataset and a summary under ``--output-dir``. Every flag can also come from a YAML file given
with ``--config`` (keys are the flag names with underscores); flags on the command line win.

    ricol-trl eval --env babyai/goto --episodes 10
    ricol-trl eval --config examples/eval_babyai_goto.yaml --episodes 4
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from typing import Sequence

__all__ = ["main", "build_parser"]


def _add_eval_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", help="YAML file with any of these options (flags override it)")
    parser.add_argument("--env", default="babyai/goto", help="environment id, or several separated by commas")
    parser.add_argument("--model", default="default", help="'default' (SmolLM2-135M-Instruct, offline), 'tiny', a folder or a Hub id")
    parser.add_argument("--policy", default="scoring", choices=["scoring", "generation", "random"],
                        help="scoring: action-set scoring (default); generation: free text parsed to an action")
    parser.add_argument("--episodes", type=int, default=10, help="episodes to play (default 10)")
    parser.add_argument("--num-envs", type=int, default=10, help="environments played side by side (default 10)")
    parser.add_argument("--seed", type=int, default=0, help="episode i is reset with seed + i (default 0)")
    parser.add_argument("--history-window", type=int, default=2, help="past (observation, action) pairs in the prompt (default 2)")
    parser.add_argument("--temperature", type=float, default=1.0, help="sampling temperature (default 1.0)")
    parser.add_argument("--sample", action="store_true", help="sample actions instead of acting greedily")
    parser.add_argument("--precision", default="fp32", choices=["fp32", "bf16"], help="scoring precision (default fp32)")
    parser.add_argument("--batch-size", type=int, default=16, help="states per forward pass (default 16)")
    parser.add_argument("--max-episode-steps", type=int, default=None, help="optional cap on episode length")
    parser.add_argument("--output-dir", default="outputs/eval", help="where trajectories and summary.json go")
    parser.add_argument("--no-progress", action="store_true", help="hide the progress bar")


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of ``ricol-trl``."""
    parser = argparse.ArgumentParser(prog="ricol-trl", description="RICOL for LLM agents on Hugging Face TRL")
    commands = parser.add_subparsers(dest="command", required=True)
    _add_eval_arguments(commands.add_parser("eval", help="evaluate a policy on text environments"))
    return parser


def _apply_config(parser: argparse.ArgumentParser, argv: Sequence[str]) -> argparse.Namespace:
    args = parser.parse_args(argv)
    if getattr(args, "config", None):
        import yaml

        with open(args.config) as handle:
            values = yaml.safe_load(handle) or {}
        if not isinstance(values, dict):
            parser.error(f"{args.config} must hold a mapping of option names to values")
        subparser = parser._subparsers._group_actions[0].choices[args.command]
        known = {action.dest for action in subparser._actions}
        unknown = sorted(set(k.replace("-", "_") for k in values) - known)
        if unknown:
            parser.error(f"unknown option(s) in {args.config}: {', '.join(unknown)}")
        subparser.set_defaults(**{k.replace("-", "_"): v for k, v in values.items()})
        args = parser.parse_args(argv)
    return args


def run_eval(args: argparse.Namespace) -> dict:
    """Play the episodes ``args`` describe; save and return the summary."""
    import torch

    from .models import load_model
    from .rollout import GenerationPolicy, RandomPolicy, ScoringPolicy, collect_rollouts
    from .trajectories import summarize

    envs = [e.strip() for e in str(args.env).split(",") if e.strip()]
    started = time.perf_counter()
    if args.policy == "random":
        policy = RandomPolicy(seed=args.seed)
        model_name = "random"
    else:
        model, tokenizer = load_model(None if args.model == "default" else args.model)
        model_name = getattr(model.config, "name_or_path", args.model) or args.model
        if args.policy == "generation":
            policy = GenerationPolicy(model, tokenizer, temperature=args.temperature, seed=args.seed)
        else:
            policy = ScoringPolicy(
                model, tokenizer, temperature=args.temperature, seed=args.seed,
                precision=args.precision, batch_size=args.batch_size,
            )
    loaded = time.perf_counter()
    dataset = collect_rollouts(
        policy,
        envs,
        num_episodes=args.episodes,
        num_envs=args.num_envs,
        seed=args.seed,
        history_window=args.history_window,
        greedy=not args.sample,
        max_episode_steps=args.max_episode_steps,
        progress=not args.no_progress,
    )
    finished = time.perf_counter()
    summary = summarize(dataset)
    summary.update(
        model=model_name,
        envs=envs,
        policy=args.policy,
        greedy=not args.sample,
        steps=len(dataset),
        load_seconds=round(loaded - started, 2),
        rollout_seconds=round(finished - loaded, 2),
        env_steps_per_second=round(len(dataset) / max(finished - loaded, 1e-9), 3),
        torch_threads=torch.get_num_threads(),
    )
    os.makedirs(args.output_dir, exist_ok=True)
    dataset.save_to_disk(os.path.join(args.output_dir, "trajectories"))
    with open(os.path.join(args.output_dir, "summary.json"), "w") as handle:
        json.dump(summary, handle, indent=2)
    return summary


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``ricol-trl`` command."""
    parser = build_parser()
    args = _apply_config(parser, list(sys.argv[1:] if argv is None else argv))
    if args.command == "eval":
        if args.episodes < 1 or args.num_envs < 1:
            parser.error("--episodes and --num-envs must be >= 1")
        summary = run_eval(args)
        print(
            f"{', '.join(summary['envs'])}: {summary['episodes']} episodes, "
            f"success rate {summary['success_rate']:.1%}, mean return {summary['mean_return']:.3f}, "
            f"mean length {summary['mean_length']:.1f}, invalid actions {summary['invalid_action_rate']:.1%} "
            f"({summary['policy']}{', greedy' if summary['greedy'] else ', sampled'}; "
            f"{summary['env_steps_per_second']:.2f} env steps/s)"
        )
        print(f"trajectories and summary saved to {args.output_dir}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
