"""Greedy play against greedy play with loop escape, on trained adapters and the untrained model.

A policy of the observation alone, acting greedily, repeats forever any view it meets twice and
acts on the same way (a 2-cycle between the turns, "pick up" where nothing is in reach). With
``ricol-trl eval --loop-escape`` (``RolloutSettings(loop_escape=True)``) the agent remembers how
often it took each action at each observation text of the episode and takes the most likely
action among those it took least often there: a first sight gets the argmax, a repeated view the
best action not yet tried. Still deterministic; it remembers only what the agent saw and did.

For each training seed's run (``<runs>/seed<s>``, the adapters of
:mod:`fresh_block`), this evaluates the adapter on the test block both ways (plain greedy is kept
from an earlier ``fresh_block`` evaluation where it exists), and the untrained model both ways as
the baseline; then reports every seed's two figures, the means with their seed-level 95 %
t-intervals and the paired difference. Resumable: a finished evaluation is kept.

    python benchmarks/learning/loop_escape.py --env babyai/pickup --runs outputs/fb_pickup_traj_search_6it/bf16_update_bf16 --seeds 0,1,2 --output docs/benchmarks/pickup_loop_escape.json
    python benchmarks/learning/loop_escape.py --model tiny --env babyai/goto --runs /tmp/fb/fp32 --seeds 0,1 --episodes 2 --output /tmp/le.json   # smoke
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from fresh_block import _run, eval_on_test_block_command  # noqa: E402  (sibling scripts, not a package)

MODES = {"greedy": [], "loop_escape": ["--loop-escape"]}


def evaluate(args, out: Path, mode: str, adapter: Path | None) -> dict:
    """The summary of ``ricol-trl eval`` on the test block in ``mode`` (run unless already saved)."""
    if not (out / "summary.json").exists():
        out.parent.mkdir(parents=True, exist_ok=True)
        _run(eval_on_test_block_command(args, out, args.precision, adapter, *MODES[mode]), {}, out.parent / f"{out.name}.log")
    summary = json.loads((out / "summary.json").read_text())
    return {"success": summary["success_rate"], "mean_length": summary.get("mean_length"),
            "rollout_seconds": summary.get("rollout_seconds")}


def main(argv=None) -> dict:
    from ricol_trl.trajectories import paired_seed_difference, seed_interval

    argv = list(sys.argv[1:] if argv is None else argv)
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--runs", required=True, help="folder holding seed<s>/ run folders (fresh_block's <workdir>/<condition>)")
    parser.add_argument("--seeds", default="0,1,2")
    parser.add_argument("--env", default="babyai/goto")
    parser.add_argument("--model", default="default")
    parser.add_argument("--episodes", type=int, default=100)
    parser.add_argument("--test-seed", type=int, default=1_000_000)
    parser.add_argument("--precision", default="bf16", choices=["fp32", "bf16"])
    parser.add_argument("--untrained-dir", default=None,
                        help="where the untrained model's evaluations go (default: <runs>/untrained_<env>)")
    parser.add_argument("--output", required=True)
    parser.add_argument("--note", default="")
    args = parser.parse_args(argv)
    seeds = [int(s) for s in args.seeds.split(",") if s]
    runs = Path(args.runs)
    untrained_dir = Path(args.untrained_dir or runs / f"untrained_{args.env.replace('/', '_')}")
    untrained = {mode: evaluate(args, untrained_dir / f"eval_test_{args.precision}_{mode}", mode, None) for mode in MODES}
    per_seed = []
    for seed in seeds:
        run_dir = runs / f"seed{seed}"
        if not (run_dir / "adapter_config.json").exists():
            raise SystemExit(f"{run_dir}: no adapter (train it first with benchmarks/learning/fresh_block.py)")
        figures = {}
        for mode in MODES:
            name = f"eval_test_{args.precision}" + ("" if mode == "greedy" else f"_{mode}")   # fresh_block's name for plain
            figures[mode] = evaluate(args, run_dir / name, mode, run_dir)
        per_seed.append({"seed": seed, **figures})
        print(f"seed {seed}: greedy {figures['greedy']['success']:.0%}, loop escape {figures['loop_escape']['success']:.0%}",
              flush=True)
    table = {}
    for mode in MODES:
        rates = [s[mode]["success"] for s in per_seed]
        entry = {"rates": rates, "mean": sum(rates) / len(rates)}
        if len(rates) >= 2:
            entry["t_interval"] = list(seed_interval(rates)[1:])
        table[mode] = entry
    result = {
        "env": args.env, "runs": str(runs), "precision": args.precision,
        "test_block": [args.test_seed, args.test_seed + args.episodes - 1], "episodes_per_point": args.episodes,
        "command": "python benchmarks/learning/loop_escape.py " + " ".join(argv), "note": args.note,
        "untrained": untrained, "seeds": per_seed, "summary": table,
    }
    if len(per_seed) >= 2:
        mean, low, high = paired_seed_difference([s["loop_escape"]["success"] for s in per_seed],
                                                 [s["greedy"]["success"] for s in per_seed])
        result["paired_loop_escape_minus_greedy"] = {"mean": mean, "t_interval": [low, high]}
    Path(args.output).parent.mkdir(parents=True, exist_ok=True)
    Path(args.output).write_text(json.dumps(result, indent=2))
    print(json.dumps({k: result[k] for k in ("untrained", "summary")}, indent=2))
    return result


if __name__ == "__main__":
    main()
