"""The update in fp32 against the update autocast to bf16, side by side on the same states.

On N real BabyAI goto states (a uniformly random policy's rollout), the default model
(SmolLM2-135M-Instruct, fp32 weights) with a LoRA (r=8, all linear layers), each micro-batch runs
forward + backward of the target loss with the shared-prefix forward (the trainer's update,
:func:`ricol_trl.losses.packed_action_logprobs`) once in fp32 and once under
``torch.autocast(dtype=torch.bfloat16)`` -- what ``RICOLConfig.bf16=True`` (the default where the
policy acts in bf16) does -- alternating which goes first, over ``--rounds`` rounds, so both see
the same machine load. Reported: seconds per state per precision and round, the ratio fp32 / bf16
of each round and their median (the figure to read on a noisy machine), and how far the bf16
gradient of the LoRA weights lies from the fp32 one (cosine, relative norm of the difference).

Whether bf16 is faster depends on the CPU: with AVX512-BF16 or AMX it runs natively, elsewhere it
is emulated and several times slower (``ricol_trl.scoring.preferred_precision`` reads which).

    python benchmarks/cost/update_precision.py                  # default model, 8 states, 3 rounds: ~3 minutes
    python benchmarks/cost/update_precision.py --model tiny --rounds 1 --output /tmp/p.json   # smoke
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import platform
import statistics
import sys
import time

import torch

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from update_cost import collect_states, lora_model, update_step  # noqa: E402  (a sibling script, not a package)

from ricol_trl.scoring import ActionScorer, preferred_precision  # noqa: E402

PRECISIONS = ("fp32", "bf16")


def precision_context(precision: str):
    """The update's autocast for ``precision`` on the CPU (none for fp32)."""
    if precision == "bf16":
        return torch.autocast("cpu", dtype=torch.bfloat16)
    return contextlib.nullcontext()


def one_round(model, prompt_ids, action_ids, batch_size: int, order: tuple[str, ...]) -> dict:
    """Seconds per state of each precision over all micro-batches, and the first micro-batch's
    LoRA gradients per precision."""
    seconds = dict.fromkeys(order, 0.0)
    grads = {}
    for start in range(0, len(prompt_ids), batch_size):
        ids, acts = prompt_ids[start : start + batch_size], action_ids[start : start + batch_size]
        for precision in order:
            with precision_context(precision):
                elapsed, _, g = update_step(model, ids, acts, share_prefix=True)
            seconds[precision] += elapsed
            grads.setdefault(precision, g)
    return {"seconds_per_state": {p: s / len(prompt_ids) for p, s in seconds.items()}, "grads": grads}


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--model", default="default")
    parser.add_argument("--states", type=int, default=8, help="BabyAI goto states (default 8)")
    parser.add_argument("--batch-size", type=int, default=8, help="states per micro-batch (default 8, the README recipe's)")
    parser.add_argument("--rounds", type=int, default=3, help="rounds, alternating which precision goes first (default 3)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=1, help="torch intra-op threads (default 1, 0: torch's)")
    parser.add_argument("--output", default="docs/benchmarks/update_precision.json")
    args = parser.parse_args(argv)
    if args.rounds < 1 or args.states < 1 or args.batch_size < 1:
        parser.error("--rounds, --states and --batch-size must be >= 1")
    if args.threads:
        torch.set_num_threads(args.threads)
    started = time.perf_counter()
    model, tokenizer = lora_model(args.model, moved_seed=args.seed)   # a LoRA that is not zero
    _, _, prompt_ids, action_ids = collect_states(tokenizer, ActionScorer(model, tokenizer), args.states, 0, args.seed)
    model.train()
    rounds = []
    for r in range(args.rounds):
        order = PRECISIONS if r % 2 == 0 else PRECISIONS[::-1]
        result = one_round(model, prompt_ids, action_ids, args.batch_size, order)
        fp32, bf16 = result["grads"]["fp32"], result["grads"]["bf16"]
        per_state = result["seconds_per_state"]
        rounds.append({
            "first": order[0],
            "seconds_per_state": per_state,
            "fp32_over_bf16": per_state["fp32"] / per_state["bf16"],
            "gradient_cosine": float(torch.nn.functional.cosine_similarity(fp32, bf16, dim=0)),
            "gradient_relative_difference": float((bf16 - fp32).norm() / fp32.norm()),
        })
        print(json.dumps(rounds[-1]), flush=True)

    summary = {
        "model": args.model,
        "lora": "r=8, alpha=16, all-linear",
        "states": len(prompt_ids),
        "micro_batch": args.batch_size,
        "prompt_tokens_mean": sum(map(len, prompt_ids)) / len(prompt_ids),
        "auto_precision_here": preferred_precision("cpu"),
        "torch_threads": torch.get_num_threads(),
        "machine": f"{platform.machine()}, {os.cpu_count()} cpus, {platform.processor() or 'cpu'}, torch {torch.__version__}",
        "command": " ".join(["python benchmarks/cost/update_precision.py", *(argv if argv is not None else sys.argv[1:])]),
        "rounds": rounds,
        "median_fp32_over_bf16": statistics.median(r["fp32_over_bf16"] for r in rounds),
        "wall_seconds": time.perf_counter() - started,
    }
    os.makedirs(os.path.dirname(args.output) or ".", exist_ok=True)
    with open(args.output, "w") as handle:
        json.dump(summary, handle, indent=2)
    print(f"\nupdate per state, fp32 / bf16: median {summary['median_fp32_over_bf16']:.2f}x over {len(rounds)} "
          f"rounds (auto here: {summary['auto_precision_here']})")
    return summary


if __name__ == "__main__":
    main()
