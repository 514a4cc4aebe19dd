"""Cost of playing growing conversations (multi-turn GRPO's policy): kept KV caches vs none.

Plays the same greedy episodes of the default model twice in one run -- with the scorer keeping
each live conversation's KV cache (``prompt_cache_size``, what :func:`ricol_trl.grpo.play_conversations`
does by default) and with the plain scorer, which re-runs every conversation from its start at each
step -- alternating the order over ``--repeats``, and checks that both chose the same actions.

    python benchmarks/conversation_eval.py                       # a few minutes on 2 cores
    python benchmarks/conversation_eval.py --episodes 4 --max-steps 64 --output docs/benchmarks/conversation_eval.json
"""

from __future__ import annotations

import argparse
import json
import sys
import statistics
import time


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--model", default="default", help="'default' (SmolLM2-135M-Instruct) or 'tiny'")
    parser.add_argument("--env", default="babyai/goto")
    parser.add_argument("--episodes", type=int, default=4)
    parser.add_argument("--max-steps", type=int, default=32)
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--output", default="")
    args = parser.parse_args(argv)

    import torch

    from ricol_trl.grpo import play_conversations
    from ricol_trl.models import load_default_model, make_tiny_model
    from ricol_trl.scoring import ActionScorer

    model, tokenizer = load_default_model() if args.model == "default" else make_tiny_model()
    seeds = [100_000 + i for i in range(args.episodes)]
    times: dict[str, list[float]] = {"kept": [], "plain": []}
    tokens: dict[str, int] = {}
    played = {}
    for repeat in range(args.repeats):
        for mode in (("kept", "plain") if repeat % 2 == 0 else ("plain", "kept")):
            scorer = ActionScorer(model, tokenizer, prompt_cache_size=args.episodes if mode == "kept" else 0)
            started = time.perf_counter()
            with torch.no_grad():
                played[mode] = play_conversations(model, tokenizer, args.env, seeds, args.max_steps, greedy=True,
                                                  scorer=scorer, num_envs=args.episodes)
            times[mode].append(time.perf_counter() - started)
            tokens[mode] = scorer.stats["tokens_forwarded"]
            print(mode, f"{times[mode][-1]:.1f} s", tokens[mode], "tokens", flush=True)
    same = all(a["completion_ids"] == b["completion_ids"] for a, b in zip(played["kept"], played["plain"]))
    steps = sum(e["length"] for e in played["kept"])
    result = {
        "command": "python benchmarks/conversation_eval.py " + " ".join(argv if argv is not None else sys.argv[1:]),
        "args": vars(args), "env_steps": steps, "same_actions": same,
        "seconds": {m: statistics.median(t) for m, t in times.items()}, "all_seconds": times,
        "tokens_forwarded": tokens,
        "speedup": statistics.median(times["plain"]) / statistics.median(times["kept"]),
        "seconds_per_step": {m: statistics.median(t) / steps for m, t in times.items()},
    }
    print(json.dumps({k: v for k, v in result.items() if k != "all_seconds"}, indent=2))
    if args.output:
        with open(args.output, "w") as handle:
            json.dump(result, handle, indent=2)
    return result


if __name__ == "__main__":
    main()
