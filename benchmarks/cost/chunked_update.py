"""The chunked backward against one pass: the update's time and memory per micro-batch.

On N real BabyAI goto states (a uniformly random policy's rollout) with the default model
(SmolLM2-135M-Instruct) and the README recipe's LoRA (r=8, all linear layers), fp32 (no autocast),
the states folded into rows of ``FOLD_TOKENS`` tokens as an fp32 update does
(``RICOLConfig.update_fold_tokens=None``), each micro-batch's target loss and gradient:

* ``one_pass``: ``target_loss(packed_action_logprobs(...)).backward()`` (``update_chunk_size=0``);
* ``chunks_C``: :func:`ricol_trl.losses.target_loss_backward` with ``chunk_size=C``
  (``update_chunk_size=C``): the prefix once, the states C at a time.

Timed in one process over ``--rounds``, the order of the layouts rotating each round so every one
sees the same machine load; reported: seconds per state per layout and round, each layout's ratio
to ``one_pass`` per round and their median (the figure to read on a noisy machine), the largest
relative difference of the LoRA gradient to one pass, and the growth of the peak resident set over
one micro-batch, each layout in a fresh process (in one process the allocator's kept blocks of the
first would hide the next).

    python benchmarks/cost/chunked_update.py --output docs/benchmarks/chunked_update.json     # ~5 minutes
    python benchmarks/cost/chunked_update.py --model tiny --states 4 --batch-size 4 --chunks 2 --rounds 1 --output /tmp/c.json
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import time

import torch

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from folded_rows import prepared  # noqa: E402  (sibling scripts, not a package)
from memory_profile import peak_growth_gb  # noqa: E402

from ricol_trl.losses import packed_action_logprobs, target_loss, target_loss_backward  # noqa: E402
from ricol_trl.scoring import FOLD_TOKENS  # noqa: E402


def update_step(model, prompt_ids, action_ids, chunk: int) -> tuple[float, torch.Tensor]:
    """One micro-batch's target loss and gradient (pi* uniform over the actions: the cost does not
    depend on it), in one pass (``chunk=0``) or in chunks: ``(seconds, LoRA gradient)``."""
    model.zero_grad(set_to_none=True)
    target = [[1.0 / len(a)] * len(a) for a in action_ids]
    start = time.perf_counter()
    if chunk:
        target_loss_backward(model, prompt_ids, action_ids, target, chunk_size=chunk, fold_tokens=FOLD_TOKENS)
    else:
        logp, valid = packed_action_logprobs(model, prompt_ids, action_ids, fold_tokens=FOLD_TOKENS)
        weights = torch.zeros_like(logp)
        for b, row in enumerate(target):
            weights[b, : len(row)] = torch.tensor(row)
        target_loss(logp, weights, valid).backward()
    seconds = time.perf_counter() - start
    return seconds, torch.cat([p.grad.flatten() for p in model.parameters() if p.grad is not None])


def layout_name(chunk: int) -> str:
    return f"chunks_{chunk}" if chunk else "one_pass"


def memory_child(args) -> dict:
    """Peak resident growth (GB) of one micro-batch's update in this fresh process."""
    model, _, _, _, prompt_ids, action_ids = prepared(args)
    ids, acts = prompt_ids[: args.batch_size], action_ids[: args.batch_size]

    def page_in():   # the weights, outside the measure
        with torch.no_grad():
            packed_action_logprobs(model, ids, acts)

    return {"peak_growth_gb": peak_growth_gb(page_in, lambda: update_step(model, ids, acts, args.memory_child))}


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--model", default="default")
    parser.add_argument("--states", type=int, default=16, help="BabyAI goto states (default 16)")
    parser.add_argument("--batch-size", type=int, default=8, help="states per micro-batch (default 8, the README recipe's)")
    parser.add_argument("--chunks", default="1,2,4", help="chunk sizes beside one pass (default 1,2,4)")
    parser.add_argument("--history-window", type=int, default=0, help="past steps in the prompt (default 0, the README recipe's)")
    parser.add_argument("--rounds", type=int, default=3, help="rounds, rotating the layouts' order (default 3)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=1, help="torch intra-op threads (default 1, 0: torch's)")
    parser.add_argument("--output", default="docs/benchmarks/chunked_update.json")
    parser.add_argument("--memory-child", type=int, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    args.precision = "fp32"   # what prepared() reads
    chunks = [0] + [int(c) for c in args.chunks.split(",") if c.strip()]
    if args.rounds < 1 or args.states < 1 or args.batch_size < 1 or min(chunks[1:], default=1) < 1:
        parser.error("--rounds, --states, --batch-size and every chunk size must be >= 1")
    if args.threads:
        torch.set_num_threads(args.threads)
    if args.memory_child is not None:
        result = memory_child(args)
        print(json.dumps(result))
        return result

    started = time.perf_counter()
    model, _, _, _, prompt_ids, action_ids = prepared(args)
    n = len(prompt_ids)
    seconds = {layout_name(c): [] for c in chunks}
    gradient_difference = {layout_name(c): 0.0 for c in chunks[1:]}
    for round_ in range(args.rounds):
        order = chunks[round_ % len(chunks):] + chunks[: round_ % len(chunks)]
        spent = dict.fromkeys(order, 0.0)
        for start in range(0, n, args.batch_size):
            ids, acts = prompt_ids[start : start + args.batch_size], action_ids[start : start + args.batch_size]
            grads = {}
            for chunk in order:
                elapsed, grads[chunk] = update_step(model, ids, acts, chunk)
                spent[chunk] += elapsed
            for chunk in chunks[1:]:
                relative = float((grads[chunk] - grads[0]).norm() / grads[0].norm())
                gradient_difference[layout_name(chunk)] = max(gradient_difference[layout_name(chunk)], relative)
        for chunk in chunks:
            seconds[layout_name(chunk)].append(spent[chunk] / n)
        print(f"round {round_}: s/state " + ", ".join(f"{k} {v[-1]:.3f}" for k, v in seconds.items()), flush=True)

    memory = {}
    for chunk in chunks:
        command = [sys.executable, os.path.abspath(__file__), "--memory-child", str(chunk), "--model", args.model,
                   "--states", str(args.states), "--batch-size", str(args.batch_size), "--history-window",
                   str(args.history_window), "--seed", str(args.seed), "--threads", str(args.threads)]
        out = subprocess.run(command, check=True, capture_output=True, text=True).stdout
        memory[layout_name(chunk)] = json.loads(out.strip().splitlines()[-1])["peak_growth_gb"]

    ratios = {}
    for chunk in chunks[1:]:
        per_round = [c / o for c, o in zip(seconds[layout_name(chunk)], seconds["one_pass"])]
        ratios[layout_name(chunk)] = {"per_round": per_round, "median": statistics.median(per_round)}
    result = {
        "command": "python benchmarks/cost/chunked_update.py " + " ".join(sys.argv[1:] if argv is None else argv),
        "machine": platform.processor() or platform.machine(), "torch_threads": torch.get_num_threads(),
        "precision": "fp32", "fold_tokens": FOLD_TOKENS, "states": n, "batch_size": args.batch_size,
        "history_window": args.history_window, "seconds_per_state": seconds, "ratio_to_one_pass": ratios,
        "lora_gradient_relative_difference_max": gradient_difference, "update_peak_resident_growth_gb": memory,
        "seconds": time.perf_counter() - started,
    }
    print(json.dumps({k: v for k, v in result.items() if k != "seconds_per_state"}, indent=2))
    if args.output:
        with open(args.output, "w") as handle:
            json.dump(result, handle, indent=2)
    return result


if __name__ == "__main__":
    main()
