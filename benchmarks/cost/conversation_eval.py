"""Cost of playing growing conversations (multi-turn GRPO's policy): in-place, copied and no kept KV caches.

Plays the same greedy episodes of the default model with three scorers in one process, alternating
their order over ``--repeats``:

* ``in_place``: each live conversation's KV cache is kept and grows in place
  (``conversation_cache="in_place"``, what :func:`ricol_trl.grpo.play_conversations` does by default);
* ``copy``: kept too, but copied into a new cache every turn (``conversation_cache="copy"``);
* ``plain``: nothing kept: every step re-runs its conversation from the shared instruction prefix.

Each mode first plays two untimed steps (the first run in a process is otherwise slower). It
reports the median and the best seconds per environment step (and the CPU's user and system
seconds), the speedups of ``in_place`` over the others (of medians and of bests), and checks that
every mode chose the same actions with the same log-probabilities (to float rounding).

    python benchmarks/cost/conversation_eval.py --threads 1 --episodes 2 --max-steps 24 --repeats 2
    python benchmarks/cost/conversation_eval.py --threads 1 --modes in_place,copy --episodes 4 --max-steps 64
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time

MODES = ("plain", "copy", "in_place")


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--model", default="default", help="'default' (SmolLM2-135M-Instruct) or 'tiny'")
    parser.add_argument("--env", default="babyai/goto")
    parser.add_argument("--episodes", type=int, default=4, help="episodes, all live at once")
    parser.add_argument("--max-steps", type=int, default=32)
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--modes", default=",".join(MODES), help=f"comma-separated, of {', '.join(MODES)}")
    parser.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    parser.add_argument("--output", default="")
    args = parser.parse_args(argv)
    modes = args.modes.split(",")
    if not set(modes) <= set(MODES) or "in_place" not in modes or len(modes) < 2:
        parser.error(f"--modes: in_place and at least one other of {MODES}")

    import torch

    from ricol_trl.grpo import play_conversations
    from ricol_trl.models import load_default_model, make_tiny_model
    from ricol_trl.scoring import ActionScorer

    if args.threads:
        torch.set_num_threads(args.threads)
    model, tokenizer = load_default_model() if args.model == "default" else make_tiny_model()
    seeds = [100_000 + i for i in range(args.episodes)]
    times: dict[str, list[float]] = {m: [] for m in modes}
    cpu: dict[str, list[tuple[float, float]]] = {m: [] for m in modes}
    tokens: dict[str, int] = {}
    played = {}

    def play(mode: str, max_steps: int):
        kept = {} if mode == "plain" else {"prompt_cache_size": args.episodes, "conversation_cache": mode}
        scorer = ActionScorer(model, tokenizer, **kept)
        with torch.no_grad():
            episodes = play_conversations(model, tokenizer, args.env, seeds, max_steps, greedy=True, scorer=scorer,
                                          num_envs=args.episodes)
        return episodes, scorer

    for mode in modes:      # warm-up, untimed
        play(mode, 2)
    for repeat in range(args.repeats):
        for mode in (modes if repeat % 2 == 0 else modes[::-1]):
            started, before = time.perf_counter(), os.times()
            played[mode], scorer = play(mode, args.max_steps)
            times[mode].append(time.perf_counter() - started)
            after = os.times()
            cpu[mode].append((after.user - before.user, after.system - before.system))
            tokens[mode] = scorer.stats["tokens_forwarded"]
            print(f"{mode}: {times[mode][-1]:.1f} s, {tokens[mode]} tokens forwarded", flush=True)

    reference = played["in_place"]
    same_actions = all(all(a["completion_ids"] == b["completion_ids"] for a, b in zip(played[m], reference)) for m in modes)
    logprob_gap = max(abs(x - y) for m in modes for a, b in zip(played[m], reference)
                      for x, y in zip(a["logprobs"], b["logprobs"]))
    steps = sum(e["length"] for e in reference)
    seconds = {m: statistics.median(t) for m, t in times.items()}
    best = {m: min(t) for m, t in times.items()}
    result = {
        "command": "python benchmarks/cost/conversation_eval.py " + " ".join(argv if argv is not None else sys.argv[1:]),
        "args": vars(args), "torch_threads": torch.get_num_threads(), "env_steps": steps,
        "same_actions": same_actions, "max_logprob_difference": logprob_gap,
        "seconds": seconds, "best_seconds": best, "all_seconds": times,
        "seconds_per_step": {m: s / steps for m, s in seconds.items()},
        "best_seconds_per_step": {m: s / steps for m, s in best.items()},
        "cpu_user_system_seconds": cpu,
        "system_time_share": {m: sum(s for _, s in c) / sum(u + s for u, s in c) for m, c in cpu.items()},
        "tokens_forwarded": tokens,
        "speedup_of_in_place": {f"over_{m}": seconds[m] / seconds["in_place"] for m in modes if m != "in_place"},
        "speedup_of_in_place_best": {f"over_{m}": best[m] / best["in_place"] for m in modes if m != "in_place"},
    }
    print(json.dumps({k: v for k, v in result.items() if k not in ("all_seconds", "cpu_user_system_seconds")}, indent=2))
    if args.output:
        with open(args.output, "w") as handle:
            json.dump(result, handle, indent=2)
    return result


if __name__ == "__main__":
    main()
