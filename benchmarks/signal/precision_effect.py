"""What bf16 scoring does to RICOL's training target, against fp32, on the same states.

The default model (untrained, so pi_k is the base model and the reference critic is pi_k itself)
plays ``--episodes`` BabyAI goto episodes at temperature 1 in fp32 (reset seeds from ``--seed``, a
block no training, evaluation or tuning run uses), capped at ``--max-steps``; the scripted
hindsight reflector (``style="action"``, ``unseen="search"``: the main job's) writes feedback for
every step. Then every state is scored twice -- plain prompt (pi) and prompt with feedback (pi')
-- in each of three precisions: ``fp32``, ``bf16`` (autocast, what ``"auto"`` picks on a CPU with
AVX512-BF16/AMX or a GPU) and ``bf16_head_fp32`` (bf16 decoder, vocabulary projection and
log-softmax in fp32: is it the logits' rounding or the decoder's?). Reported against fp32, per
precision:

* mean and max over states of the largest change of an action's log pi, log pi' and of the
  advantage A = log pi' - log pi (nats);
* the size of the signal itself: mean over states of max_a |A_fp32(a)|;
* the main job's target pi* = softmax(log pi_k + A) (alpha = 1): mean total-variation distance to
  fp32's, how often its argmax changes, how often its argmax is one of the planner's optimal
  actions, its mean probability of the optimal set;
* ``mixed``: the target from bf16's log pi_k with fp32's A -- a critic in fp32 that reuses the bf16
  rollout's log-probs instead of scoring pi_k again;
* near ties: how often pi's top two actions are closer in fp32 than bf16's mean change, and how
  often pi's argmax changes (the held-out agreement's argmax reads exactly that);
* seconds of each precision's scoring of the same states, and their ratio to fp32's.

    python benchmarks/signal/precision_effect.py                     # ~8 minutes on one core
    python benchmarks/signal/precision_effect.py --model tiny --episodes 2 --max-steps 4 --output /tmp/p.json

Writes ``--output`` (JSON: every figure, the command line, the machine's CPU flags for bf16).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import platform
import sys
import time

import torch

PRECISIONS = ("fp32", "bf16", "bf16_head_fp32")


@contextlib.contextmanager
def head_in_fp32():
    """The scorer's vocabulary projection in fp32 on fp32 hidden states (an experiment only)."""
    from ricol_trl import scoring

    original = scoring._decoder_and_head

    def patched(model):
        decoder, head = original(model)
        if head is None:
            return decoder, head

        def fp32_head(hidden):
            with torch.autocast(device_type=hidden.device.type, enabled=False):
                return torch.nn.functional.linear(hidden.float(), head.weight.float())
        return decoder, fp32_head

    scoring._decoder_and_head = patched
    try:
        yield
    finally:
        scoring._decoder_and_head = original


def _rows(values) -> list[torch.Tensor]:
    return [torch.tensor(v, dtype=torch.float64) for v in values]


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--model", default="default")
    parser.add_argument("--episodes", type=int, default=8)
    parser.add_argument("--max-steps", type=int, default=20)
    parser.add_argument("--seed", type=int, default=300_000, help="first reset seed (default 300000: a block of its own)")
    parser.add_argument("--output", default="docs/benchmarks/precision_effect.json")
    args = parser.parse_args(argv)

    from ricol_trl.models import load_model
    from ricol_trl.reflectors import BabyAIHindsightReflector, reflect_dataset
    from ricol_trl.ricl import score_with_feedback
    from ricol_trl.prompts import WindowedPrompter
    from ricol_trl.rollout import ScoringPolicy, RolloutSettings, collect_rollouts
    from ricol_trl.scoring import ActionScorer, _cpu_flags

    model, tokenizer = load_model(None if args.model == "default" else args.model)
    policy = ScoringPolicy(model, tokenizer, temperature=1.0, precision="fp32", seed=args.seed)
    rows = collect_rollouts(policy, "babyai/goto", num_episodes=args.episodes, num_envs=args.episodes,
                            seed=args.seed, prompter=WindowedPrompter(history_window=0),
                            settings=RolloutSettings(max_episode_steps=args.max_steps, progress=False))
    rows = reflect_dataset(rows, BabyAIHindsightReflector(style="action", unseen="search"), progress=False)
    optimal = rows["optimal_actions"]
    actions = rows["actions"]

    scores, seconds = {}, {}
    for name in PRECISIONS:
        scorer = ActionScorer(model, tokenizer, precision="fp32" if name == "fp32" else "bf16")
        with head_in_fp32() if name == "bf16_head_fp32" else contextlib.nullcontext():
            started = time.perf_counter()
            out = score_with_feedback(rows, scorer, token_level=False, progress=False)
            seconds[name] = time.perf_counter() - started
        scores[name] = (_rows(out["logprobs_base"]), [_rows(s)[0] for s in out["logprobs_icl"]])
        print(f"{name}: scored {len(rows)} states (2 prompts each) in {seconds[name]:.1f} s", flush=True)

    def target(logp, advantage):
        return torch.softmax(logp + advantage, dim=-1)

    def optimal_mass(p, k):
        return float(sum(p[j] for j, a in enumerate(actions[k]) if a in optimal[k]))

    def argmax_optimal(p, k):
        return actions[k][int(p.argmax())] in optimal[k]

    base_fp32, icl_fp32 = scores["fp32"]
    adv_fp32 = [i - b for b, i in zip(base_fp32, icl_fp32)]
    target_fp32 = [target(b, a) for b, a in zip(base_fp32, adv_fp32)]
    judged = [k for k in range(len(rows)) if optimal[k]]
    mean = lambda xs: float(sum(xs) / len(xs)) if xs else float("nan")  # noqa: E731
    report = {
        "states": len(rows), "episodes": args.episodes, "max_steps": args.max_steps, "seeds": [args.seed, args.seed + args.episodes - 1],
        "model": args.model, "torch_threads": torch.get_num_threads(), "processor": platform.processor() or platform.machine(),
        "cpu_bf16_flags": sorted(_cpu_flags() & {"avx512_bf16", "amx_bf16", "amx_tile"}),
        "command": "python " + " ".join([os.path.relpath(__file__)] + (argv if argv is not None else sys.argv[1:])),
        "signal_mean_max_abs_advantage_fp32": mean([a.abs().max().item() for a in adv_fp32]),
        "fp32": {"seconds": seconds["fp32"], "target_argmax_optimal": mean([argmax_optimal(target_fp32[k], k) for k in judged]),
                 "target_p_optimal": mean([optimal_mass(target_fp32[k], k) for k in judged]),
                 "policy_argmax_optimal": mean([argmax_optimal(base_fp32[k], k) for k in judged])},
    }
    for name in PRECISIONS[1:]:
        base, icl = scores[name]
        adv = [i - b for b, i in zip(base, icl)]
        tgt = [target(b, a) for b, a in zip(base, adv)]
        mixed = [target(b, a) for b, a in zip(base, adv_fp32)]
        d_base = [(x - y).abs().max().item() for x, y in zip(base, base_fp32)]
        d_icl = [(x - y).abs().max().item() for x, y in zip(icl, icl_fp32)]
        d_adv = [(x - y).abs().max().item() for x, y in zip(adv, adv_fp32)]
        gaps = [torch.topk(b, 2).values for b in base_fp32]
        report[name] = {
            "seconds": seconds[name], "time_ratio_to_fp32": seconds[name] / seconds["fp32"],
            "logp_change_mean": mean(d_base), "logp_change_max": max(d_base),
            "logp_feedback_change_mean": mean(d_icl), "logp_feedback_change_max": max(d_icl),
            "advantage_change_mean": mean(d_adv), "advantage_change_max": max(d_adv),
            "target_tv_to_fp32": mean([0.5 * (x - y).abs().sum().item() for x, y in zip(tgt, target_fp32)]),
            "target_argmax_changed": mean([int(x.argmax() != y.argmax()) for x, y in zip(tgt, target_fp32)]),
            "target_argmax_optimal": mean([argmax_optimal(tgt[k], k) for k in judged]),
            "target_p_optimal": mean([optimal_mass(tgt[k], k) for k in judged]),
            "mixed_target_tv_to_fp32": mean([0.5 * (x - y).abs().sum().item() for x, y in zip(mixed, target_fp32)]),
            "policy_argmax_changed": mean([int(x.argmax() != y.argmax()) for x, y in zip(base, base_fp32)]),
            "policy_argmax_optimal": mean([argmax_optimal(base[k], k) for k in judged]),
            "near_ties": mean([float(g[0] - g[1]) < mean(d_base) for g in gaps]),
        }
    report["judged_states"] = len(judged)
    os.makedirs(os.path.dirname(os.path.abspath(args.output)), exist_ok=True)
    with open(args.output, "w") as handle:
        json.dump(report, handle, indent=2)
    print(json.dumps(report, indent=2))
    return report


if __name__ == "__main__":
    main()
