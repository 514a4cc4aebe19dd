"""Folded rows against one row per state: the update's time and memory, and scoring's time.

On N real BabyAI goto states (a uniformly random policy's rollout), the default model
(SmolLM2-135M-Instruct, fp32 weights) with the README recipe's LoRA (r=8, all linear layers), in
``--precision`` (``bf16``: under ``torch.autocast``, what the trainer does where the policy acts in
bf16; ``fp32``: no autocast):

* **update**: forward + backward of the target loss per micro-batch
  (:func:`ricol_trl.losses.packed_action_logprobs` with the shared prefix), with the states folded
  into rows of up to ``FOLD_TOKENS`` tokens (``fold``: what ``RICOLConfig.update_fold_tokens=None`` gives an
  fp32 update) and with one row per state (``rows``, ``fold_tokens=0``: a bf16 update's), alternating which goes first over
  ``--rounds``, so both see the same machine load; and how far the folded log-probs and LoRA
  gradients lie from the per-row ones;
* **scoring**: :meth:`ActionScorer.score` of the N states with a warm prefix cache, the same two
  layouts, alternating;
* **memory**: the growth of the peak resident set (``VmHWM`` over ``VmRSS`` before) over one
  micro-batch's forward + backward, each layout in a fresh process of its own (in one process the
  allocator's kept blocks of the first would hide the second's), the model's weights paged in
  before by one no-grad forward.

Reported: seconds per state per layout and round, the ratio fold / rows of each round and their
median (the figure to read on a noisy machine), and the memory growth per layout.

    python benchmarks/cost/folded_rows.py --output docs/benchmarks/folded_rows.json        # ~6 minutes
    python benchmarks/cost/folded_rows.py --model tiny --states 4 --rounds 1 --output /tmp/f.json   # smoke
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import platform
import statistics
import subprocess
import sys
import time

import torch

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from memory_profile import peak_growth_gb  # noqa: E402  (sibling scripts, not a package)
from update_cost import collect_states, lora_model  # noqa: E402

from ricol_trl.losses import packed_action_logprobs, target_loss  # noqa: E402
from ricol_trl.scoring import FOLD_TOKENS, ActionScorer  # noqa: E402

LAYOUTS = {"fold": FOLD_TOKENS, "rows": 0}


def precision_context(precision: str):
    return torch.autocast("cpu", dtype=torch.bfloat16) if precision == "bf16" else contextlib.nullcontext()


def update_step(model, prompt_ids, action_ids, fold_tokens: int, precision: str):
    """One micro-batch's forward + backward of the target loss (pi* uniform over the actions:
    the cost does not depend on it): ``(seconds, log-probs, LoRA gradients)``."""
    model.zero_grad(set_to_none=True)
    start = time.perf_counter()
    with precision_context(precision):
        logp, valid = packed_action_logprobs(model, prompt_ids, action_ids, fold_tokens=fold_tokens)
        loss = target_loss(logp, valid.float() / valid.sum(-1, keepdim=True), valid)
    loss.backward()
    seconds = time.perf_counter() - start
    return seconds, logp.detach(), torch.cat([p.grad.flatten() for p in model.parameters() if p.grad is not None])


def prepared(args):
    """The LoRA model (a non-zero adapter, as after a first update) and the N states' token ids."""
    model, tokenizer = lora_model(args.model, moved_seed=args.seed)
    scorer = ActionScorer(model, tokenizer, precision=args.precision)
    prompts, actions, prompt_ids, action_ids = collect_states(tokenizer, scorer, args.states, args.history_window, args.seed)
    return model, tokenizer, prompts, actions, prompt_ids, action_ids


def memory_child(args) -> dict:
    """Peak resident growth (GB) of one micro-batch's forward + backward in this fresh process."""
    model, _, _, _, prompt_ids, action_ids = prepared(args)
    ids, acts = prompt_ids[: args.batch_size], action_ids[: args.batch_size]

    def page_in():   # the weights, outside the measure
        with torch.no_grad(), precision_context(args.precision):
            packed_action_logprobs(model, ids, acts)

    growth = peak_growth_gb(page_in, lambda: update_step(model, ids, acts, LAYOUTS[args.memory_child], args.precision))
    return {"peak_growth_gb": growth}


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--model", default="default")
    parser.add_argument("--states", type=int, default=16, help="BabyAI goto states (default 16)")
    parser.add_argument("--batch-size", type=int, default=8, help="states per micro-batch (default 8, the README recipe's)")
    parser.add_argument("--history-window", type=int, default=0, help="past steps in the prompt (default 0, the README recipe's)")
    parser.add_argument("--precision", choices=("bf16", "fp32"), default="bf16")
    parser.add_argument("--rounds", type=int, default=3, help="rounds, alternating which layout goes first (default 3)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=1, help="torch intra-op threads (default 1, 0: torch's)")
    parser.add_argument("--output", default="docs/benchmarks/folded_rows.json")
    parser.add_argument("--memory-child", choices=tuple(LAYOUTS), help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.rounds < 1 or args.states < 1 or args.batch_size < 1:
        parser.error("--rounds, --states and --batch-size must be >= 1")
    if args.threads:
        torch.set_num_threads(args.threads)
    if args.memory_child:
        result = memory_child(args)
        print(json.dumps(result))
        return result

    started = time.perf_counter()
    model, tokenizer, prompts, actions, prompt_ids, action_ids = prepared(args)
    n = len(prompt_ids)
    update = {layout: [] for layout in LAYOUTS}
    scoring = {layout: [] for layout in LAYOUTS}
    check = {}
    scorers = {layout: ActionScorer(model, tokenizer, precision=args.precision, fold_tokens=tokens)
               for layout, tokens in LAYOUTS.items()}
    with torch.no_grad():
        for scorer in scorers.values():   # fills each prefix cache
            scorer.score(prompts, actions)
    for round_ in range(args.rounds):
        order = list(LAYOUTS) if round_ % 2 == 0 else list(LAYOUTS)[::-1]
        seconds = dict.fromkeys(order, 0.0)
        for start in range(0, n, args.batch_size):
            ids, acts = prompt_ids[start : start + args.batch_size], action_ids[start : start + args.batch_size]
            runs = {}
            for layout in order:
                elapsed, logp, grads = update_step(model, ids, acts, LAYOUTS[layout], args.precision)
                seconds[layout] += elapsed
                runs[layout] = (logp, grads)
            if not check:
                finite = torch.isfinite(runs["rows"][0])
                difference = runs["fold"][1] - runs["rows"][1]
                check = {"max_abs_diff_logprobs": float((runs["fold"][0] - runs["rows"][0])[finite].abs().max()),
                         "lora_grad_relative_difference": float(difference.norm() / runs["rows"][1].norm())}
        for layout in order:
            update[layout].append(seconds[layout] / n)
        for layout in order:
            begun = time.perf_counter()
            with torch.no_grad():
                scorers[layout].score(prompts, actions)
            scoring[layout].append((time.perf_counter() - begun) / n)
        print(f"round {round_}: update s/state " + ", ".join(f"{k} {v[-1]:.3f}" for k, v in update.items())
              + "; scoring s/state " + ", ".join(f"{k} {v[-1]:.4f}" for k, v in scoring.items()), flush=True)

    memory = {}
    for layout in LAYOUTS:
        command = [sys.executable, os.path.abspath(__file__), "--memory-child", layout, "--model", args.model,
                   "--states", str(args.states), "--batch-size", str(args.batch_size), "--history-window",
                   str(args.history_window), "--precision", args.precision, "--seed", str(args.seed),
                   "--threads", str(args.threads)]
        out = subprocess.run(command, check=True, capture_output=True, text=True).stdout
        memory[layout] = json.loads(out.strip().splitlines()[-1])["peak_growth_gb"]

    def ratios(values):
        per_round = [f / r for f, r in zip(values["fold"], values["rows"])]
        return {"per_round": per_round, "median": statistics.median(per_round)}

    segment = [len(p) + sum(map(len, a)) for p, a in zip(prompt_ids, action_ids)]
    result = {
        "command": "python benchmarks/cost/folded_rows.py " + " ".join(sys.argv[1:] if argv is None else argv),
        "machine": platform.processor() or platform.machine(), "torch_threads": torch.get_num_threads(),
        "precision": args.precision, "states": n, "batch_size": args.batch_size, "history_window": args.history_window,
        "fold_tokens": FOLD_TOKENS, "tokens_per_state_with_prompt": statistics.mean(segment),
        "update_seconds_per_state": update, "update_ratio_fold_over_rows": ratios(update),
        "scoring_seconds_per_state": scoring, "scoring_ratio_fold_over_rows": ratios(scoring),
        "update_peak_resident_growth_gb": memory,
        "first_micro_batch_check": check, "seconds": time.perf_counter() - started,
    }
    print(json.dumps({k: v for k, v in result.items() if "seconds_per_state" not in k}, indent=2))
    if args.output:
        with open(args.output, "w") as handle:
            json.dump(result, handle, indent=2)
    return result


if __name__ == "__main__":
    main()
