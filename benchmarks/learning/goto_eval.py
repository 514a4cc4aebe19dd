"""Greedy and sampled evaluation of a trained adapter (or the untrained model) on BabyAI goto.

The same 50 held-out episodes (seeds 100000-100049, never trained on) as the learning benchmark,
played to goto's own 64-step cap with the observation-only prompt (``history_window=0``):

* greedy (BALROG's decoding, temperature 0), with ``stop_on_repeat`` (a greedy cycle ends with
  the outcome playing it out would give);
* sampled at temperature 1 over the action set, as the training rollouts act.

    python benchmarks/learning/goto_eval.py outputs/train_babyai_goto --output docs/benchmarks/goto_eval_readme_recipe.json
    python benchmarks/learning/goto_eval.py none --output docs/benchmarks/goto_eval_untrained.json

Prints and writes both summaries with their 95 % Wilson intervals.
"""

from __future__ import annotations

import argparse
import json
import time


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("adapter", help="a saved adapter folder (a run's output_dir), or 'none' for the untrained model")
    parser.add_argument("--model", default="default", help="'default' (SmolLM2-135M-Instruct) or 'tiny'")
    parser.add_argument("--episodes", type=int, default=50)
    parser.add_argument("--history-window", type=int, default=0)
    parser.add_argument("--output", default=None)
    args = parser.parse_args(argv)

    import torch

    from ricol_trl.models import load_model
    from ricol_trl.prompts import WindowedPrompter
    from ricol_trl.rollout import ScoringPolicy, RolloutSettings, collect_rollouts
    from ricol_trl.trajectories import success_interval, summarize

    model, tokenizer = load_model(None if args.model == "default" else args.model)
    if args.adapter != "none":
        from peft import PeftModel

        model = PeftModel.from_pretrained(model, args.adapter)
    results = {"adapter": args.adapter, "episodes": args.episodes, "history_window": args.history_window}
    for mode in ("greedy", "sampled"):
        started = time.perf_counter()
        policy = ScoringPolicy(model, tokenizer, temperature=1.0, seed=0)
        with torch.no_grad():
            data = collect_rollouts(policy, "babyai/goto", num_episodes=args.episodes, num_envs=min(args.episodes, 25),
                                    seeds=[100_000 + i for i in range(args.episodes)],
                                    prompter=WindowedPrompter(args.history_window),
                                    settings=RolloutSettings(greedy=mode == "greedy", stop_on_repeat=mode == "greedy",
                                                             progress=False))
        summary = summarize(data)
        summary["interval"] = list(success_interval(summary["success_rate"], summary["episodes"]))
        summary["seconds"] = time.perf_counter() - started
        results[mode] = summary
        low, high = summary["interval"]
        print(f"{mode:8s} success {summary['success_rate']:.0%} ({low:.0%}-{high:.0%}) over {summary['episodes']} "
              f"episodes, mean length {summary['mean_length']:.1f}")
    if args.output:
        with open(args.output, "w") as handle:
            json.dump(results, handle, indent=2)
    return results


if __name__ == "__main__":
    main()
