"""Update cost per state, shared-prefix vs whole-prompt training forwards, in units of a scoring forward.

On N real BabyAI goto states (a uniformly random policy's rollout, no model needed to collect
them), the default model (SmolLM2-135M-Instruct, fp32) with a LoRA (r=8, all linear layers), for
history windows 0 and 2 and micro-batch sizes 4 and 8, one run measures side by side:

* **F**, the scoring forward: what :meth:`ActionScorer.score` costs per state with a warm prefix
  cache (one fp32 no-grad forward over each state's uncached tokens -- its prompt tail after the
  shared prefix plus its K packed actions): ``scorer.score(prompts, actions)`` on the N states,
  after a first call that fills the cache, divided by N;
* the **update cost per state**: forward + backward of
  ``target_loss(packed_action_logprobs(...))`` per micro-batch, divided by its size, with
  ``share_prefix=True`` (the micro-batch's common prefix runs once through a KV cache) and
  ``share_prefix=False`` (every packed row holds its whole prompt). The two run one after the
  other on each micro-batch, so they see the same machine load, and their log-probs and LoRA
  gradients on the first micro-batch are compared.

Reported in seconds and in units of F (the figure to read on a noisy machine), with the tokens
each variant forwards. Results go to ``docs/benchmarks/update_cost.json`` and a markdown table
is printed. Every cell covers the same N states, so N should be a multiple of the micro-batch
sizes. One intra-op thread by default: on a 2-core machine shared with other jobs a second
thread mostly spins (a 500-token forward took 2.6 s on one thread and 7-11 s on two).

    python benchmarks/cost/update_cost.py                    # default model, 8 states: ~6 minutes on 2 busy cores
    python benchmarks/cost/update_cost.py --states 32        # ~25 minutes
    python benchmarks/cost/update_cost.py --model tiny       # smoke run (~1 minute)
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time

import torch

from ricol_trl.losses import packed_action_logprobs, target_loss
from ricol_trl.models import load_model
from ricol_trl.prompts import WindowedPrompter
from ricol_trl.rollout import RandomPolicy, RolloutSettings, collect_rollouts
from ricol_trl.scoring import ActionScorer, common_prefix_length, encode_prompt


def collect_states(tokenizer, scorer: ActionScorer, states: int, history_window: int, seed: int):
    """N shuffled goto states (the same ones for every history window): their prompts, actions and
    token ids."""
    episodes = 4
    data = collect_rollouts(RandomPolicy(seed=seed), "babyai/goto", num_episodes=episodes, num_envs=episodes,
                            seed=seed, prompter=WindowedPrompter(history_window),
                            settings=RolloutSettings(max_episode_steps=states // episodes + 2, progress=False))
    data = data.shuffle(seed=seed).select(range(min(states, len(data))))
    prompt_ids = [encode_prompt(tokenizer, p) for p in data["prompt"]]
    action_ids = [[scorer.completion_ids(a) for a in actions] for actions in data["actions"]]
    return data["prompt"], data["actions"], prompt_ids, action_ids


def scoring_forward(scorer: ActionScorer, prompts, actions) -> float:
    """F: seconds per state of ``scorer.score`` with a warm prefix cache."""
    scorer.score(prompts, actions)            # fills the prefix cache (and warms the allocator)
    start = time.perf_counter()
    scorer.score(prompts, actions)
    return (time.perf_counter() - start) / len(prompts)


def lora_model(name: str, moved_seed: int | None = None):
    """``(model, tokenizer)``: the model called ``name`` (``"default"``: SmolLM2-135M-Instruct) in
    fp32 with the README recipe's LoRA (r=8, alpha=16, every linear layer). With ``moved_seed``
    the LoRA B weights are drawn from N(0, 0.01^2) with that torch seed: an adapter that is not
    zero, as after a first update (a zero B gives the base model's function)."""
    from peft import LoraConfig, get_peft_model

    model, tokenizer = load_model(None if name == "default" else name, dtype=torch.float32)
    config = LoraConfig(r=8, lora_alpha=16, target_modules="all-linear", lora_dropout=0.0, task_type="CAUSAL_LM")
    model = get_peft_model(model, config)
    if moved_seed is not None:
        torch.manual_seed(moved_seed)
        for parameter_name, parameter in model.named_parameters():
            if "lora_B" in parameter_name:
                parameter.data.normal_(0.0, 0.01)
    return model, tokenizer


def update_step(model, prompt_ids, action_ids, share_prefix: bool):
    """One micro-batch's forward + backward of the target loss (pi* uniform: the cost does not
    depend on it); returns (seconds, log-probs, LoRA gradients)."""
    model.zero_grad(set_to_none=True)
    start = time.perf_counter()
    logp, valid = packed_action_logprobs(model, prompt_ids, action_ids, share_prefix=share_prefix)
    target = valid.float() / valid.sum(-1, keepdim=True)
    target_loss(logp, target, valid).backward()
    seconds = time.perf_counter() - start
    grads = torch.cat([p.grad.flatten() for p in model.parameters() if p.grad is not None])
    return seconds, logp.detach(), grads


def update_costs(model, prompt_ids, action_ids, batch_size: int) -> dict:
    """Seconds per state of the update, shared vs unshared, over the states in micro-batches."""
    seconds = {"shared": 0.0, "unshared": 0.0}
    prefixes, saved, check = [], 0, {}
    for start in range(0, len(prompt_ids), batch_size):
        ids, acts = prompt_ids[start : start + batch_size], action_ids[start : start + batch_size]
        prefixes.append(common_prefix_length(ids))
        saved += prefixes[-1] * (len(ids) - 1)    # the prefix runs once instead of once per row
        runs = {}
        for name in ("unshared", "shared"):
            elapsed, logp, grads = update_step(model, ids, acts, share_prefix=name == "shared")
            seconds[name] += elapsed
            runs[name] = (logp, grads)
        if not check:
            finite = torch.isfinite(runs["shared"][0])
            check = {
                "max_abs_diff_logprobs": float((runs["shared"][0] - runs["unshared"][0])[finite].abs().max()),
                "max_abs_diff_lora_grads": float((runs["shared"][1] - runs["unshared"][1]).abs().max()),
                "max_abs_lora_grad": float(runs["unshared"][1].abs().max()),
            }
        del runs
    n = len(prompt_ids)
    full = sum(len(p) + sum(map(len, a)) for p, a in zip(prompt_ids, action_ids))
    return {
        "seconds_per_state": {k: v / n for k, v in seconds.items()},
        "shared_prefix_tokens_mean": sum(prefixes) / len(prefixes),
        # tokens forwarded (and backpropagated) per state: whole rows, or tails + one prefix per micro-batch
        "tokens_per_state": {"unshared": full / n, "shared": (full - saved) / n},
        "first_micro_batch_check": check,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--model", default="default")
    parser.add_argument("--states", type=int, default=8, help="BabyAI goto states (default 8)")
    parser.add_argument("--history-windows", type=int, nargs="+", default=[0, 2])
    parser.add_argument("--batch-sizes", type=int, nargs="+", default=[4, 8], help="micro-batch sizes (default 4 8)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=1, help="torch intra-op threads (default 1, 0: torch's)")
    parser.add_argument("--output", default="docs/benchmarks/update_cost.json")
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    started = time.perf_counter()
    model, tokenizer = lora_model(args.model)
    scorer = ActionScorer(model, tokenizer)
    results = []
    for history_window in args.history_windows:
        prompts, actions, prompt_ids, action_ids = collect_states(tokenizer, scorer, args.states, history_window,
                                                                  args.seed)
        model.eval()
        forward = scoring_forward(scorer, prompts, actions)
        model.train()
        for batch_size in args.batch_sizes:
            cost = update_costs(model, prompt_ids, action_ids, batch_size)
            per_state = cost["seconds_per_state"]
            results.append({
                "history_window": history_window,
                "micro_batch": batch_size,
                "states": len(prompt_ids),
                "prompt_tokens_mean": sum(map(len, prompt_ids)) / len(prompt_ids),
                "scoring_forward_seconds_per_state": forward,
                **cost,
                "update_in_F": {k: v / forward for k, v in per_state.items()},
                "speedup_shared": per_state["unshared"] / per_state["shared"],
            })
            print(json.dumps(results[-1]), flush=True)

    summary = {
        "model": args.model,
        "precision": "fp32",
        "lora": "r=8, alpha=16, all-linear",
        "torch_threads": torch.get_num_threads(),
        "machine": f"{platform.machine()}, {os.cpu_count()} cpus, torch {torch.__version__}",
        "command": " ".join(["python benchmarks/cost/update_cost.py", *sys.argv[1:]]),
        "wall_seconds": time.perf_counter() - started,
        "results": results,
    }
    os.makedirs(os.path.dirname(args.output) or ".", exist_ok=True)
    with open(args.output, "w") as handle:
        json.dump(summary, handle, indent=2)

    print("\n| history | micro-batch | prompt tokens | shared prefix | F (s/state) | update unshared | "
          "update shared | speed-up |")
    print("|---|---|---|---|---|---|---|---|")
    for r in results:
        s, f = r["seconds_per_state"], r["update_in_F"]
        print(f"| {r['history_window']} | {r['micro_batch']} | {r['prompt_tokens_mean']:.0f} | "
              f"{r['shared_prefix_tokens_mean']:.0f} | {r['scoring_forward_seconds_per_state']:.2f} | "
              f"{s['unshared']:.2f} s = {f['unshared']:.1f} F | {s['shared']:.2f} s = {f['shared']:.1f} F | "
              f"{r['speedup_shared']:.2f}x |")


if __name__ == "__main__":
    main()
