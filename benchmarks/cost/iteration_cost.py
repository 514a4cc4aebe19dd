"""A whole RICOL iteration against an RWR iteration on the same rows, side by side, in units of F.

Each method runs one real iteration of :class:`ricol_trl.RICOLTrainer` with the main job's recipe
(default model, fp32, LoRA r=8 on every linear layer, BabyAI goto, ``--episodes`` episodes of
``--max-steps`` steps, ``history_window=0``, one epoch over every row in micro-batches of 8), from
the same fresh adapter and the same seeds, so both collect the same rows:

* ``ricol_reference`` (the main job's): rollout, the scripted hindsight reflector
  (``unseen="search"``), in-context scoring by the base model as critic (``icl_scorer="reference"``:
  pi and pi' with the adapter off, two passes), pi* = pi exp(A / beta), one epoch of the target
  loss over the K actions of each state;
* ``ricol`` (the paper's critic, ``icl_scorer="policy"``): the same, but pi is the rollout's own
  record and only pi' (with feedback) is scored: one pass;
* ``rwr``: rollout, exp(return / beta) weights, one epoch of the token-level AWR loss on the
  taken action's tokens;
* ``ricol_reference_no_memo`` and ``rwr_no_memo``: the same with ``score_memo_size=0``, every
  state scored (what an iteration cost before the score memo).

With the memo (the default), a state the same function already scored is read back: the
rollout's repeated views, and the reference critic's plain prompts, which at this first
iteration are the rollout's own (the fresh adapter adds zero). Each record carries the memo's
hits and misses.

The methods alternate (``--repeats`` rounds, the order swapped every round) so both see the same
machine load, and each phase is read from the iteration's own timings (``time/rollout``,
``time/reflect``, ``time/score``, ``time/train``). **F** is one fp32 scoring forward per state of
the same rows (``ActionScorer.score`` with a warm prefix cache), measured in the same process
after each round. Reported: seconds per state of each phase and of the iteration, the iteration
in units of F, and the ratio of each RICOL variant to RWR (per round and the median). Writes
``docs/benchmarks/iteration_cost.json``.

    python benchmarks/cost/iteration_cost.py                   # ~20 minutes on 2 cores
    python benchmarks/cost/iteration_cost.py --model tiny --episodes 2 --max-steps 4 --repeats 1 --output /tmp/cost.json
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import statistics
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
PHASES = ("time/rollout", "time/reflect", "time/score", "time/train")
METHODS = ("ricol_reference", "ricol", "rwr", "ricol_reference_no_memo", "rwr_no_memo")


def one_iteration(method: str, args, workdir: Path) -> tuple[dict, object]:
    """One iteration of ``method``; its phase timings, rows and the trainer."""
    import datasets
    import torch
    from peft import LoraConfig

    from ricol_trl import RICOLConfig, RICOLTrainer
    from ricol_trl.models import load_model, make_tiny_model
    from ricol_trl.reflectors import BabyAIHindsightReflector

    torch.manual_seed(0)
    model, tokenizer = make_tiny_model(seed=0) if args.model == "tiny" else load_model(None)
    memo = not method.endswith("_no_memo")
    method = method.removesuffix("_no_memo")
    ricol = method.startswith("ricol")
    out = workdir / f"{method}-{memo}"
    shutil.rmtree(out, ignore_errors=True)
    config = RICOLConfig(
        output_dir=str(out), num_iterations=1, episodes_per_iteration=args.episodes, num_envs=args.episodes,
        max_episode_steps=args.max_steps, history_window=0, epochs_per_iteration=1, per_device_train_batch_size=8,
        learning_rate=1e-3, alpha=1.0, beta=1.0, seed=0, rollout_seed=0, eval_episodes=0, report_to="none",
        use_cpu=True, disable_tqdm=True, learning_curve=False, scoring_precision="fp32", critic_precision="fp32",
        advantage_estimator="ricl" if ricol else "rwr", loss_type="target" if ricol else "token_awr",
        icl_scorer="reference" if method == "ricol_reference" else "policy", score_memo_size=200_000 if memo else 0,
    )
    trainer = RICOLTrainer(model, args=config, env="babyai/goto",
                           reflector=BabyAIHindsightReflector(style="action", unseen="search") if ricol else None,
                           processing_class=tokenizer,
                           peft_config=LoraConfig(r=8, lora_alpha=16, target_modules="all-linear", lora_dropout=0.0))
    trainer.train()
    record = trainer.iteration_records()[0]
    rows = datasets.load_from_disk(str(out / "trajectories" / "iteration-0000" / "rows"))
    return ({phase: float(record.get(phase, 0.0)) for phase in PHASES} | {"rows": len(rows)}
            | {k: v for k, v in record.items() if k.startswith("score_memo/")}), (trainer, rows)


def scoring_forward(trainer, rows) -> float:
    """F: seconds per state of one scoring forward of ``rows`` with a warm prefix cache."""
    scorer = trainer.scorer
    scorer.memo = None   # F is a forward: nothing read back
    scorer.clear_cache()
    scorer.score(rows["prompt"], rows["actions"])   # fills the prefix cache
    started = time.perf_counter()
    scorer.score(rows["prompt"], rows["actions"])
    return (time.perf_counter() - started) / len(rows)


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", default="default", choices=("default", "tiny"))
    parser.add_argument("--episodes", type=int, default=4)
    parser.add_argument("--max-steps", type=int, default=20)
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--methods", default=",".join(METHODS))
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--output", default=str(ROOT / "docs" / "benchmarks" / "iteration_cost.json"))
    args = parser.parse_args(argv)
    import torch

    torch.set_num_threads(args.threads)
    workdir = Path(tempfile.mkdtemp(prefix="iteration-cost-"))
    methods = [m.strip() for m in args.methods.split(",") if m.strip()]
    if "rwr" not in methods or any(m not in METHODS for m in methods):
        raise SystemExit(f"--methods: some of {METHODS}, with rwr (the reference of the ratios)")
    rounds = []
    try:
        for repeat in range(args.repeats):
            order = methods if repeat % 2 == 0 else methods[::-1]
            round_ = {}
            for method in order:
                timings, (trainer, rows) = one_iteration(method, args, workdir)
                round_[method] = timings
                if method == "rwr":   # F on the rows just collected, with the adapter as trained
                    round_["F"] = scoring_forward(trainer, rows)
                del trainer
            round_["same_rows"] = len({round_[m]["rows"] for m in methods}) == 1
            rounds.append(round_)
            print(json.dumps(round_), flush=True)
    finally:
        shutil.rmtree(workdir, ignore_errors=True)

    def per_state(method: str, phase: str | None = None) -> float:
        values = [(sum(r[method][p] for p in PHASES) if phase is None else r[method][phase]) / r[method]["rows"]
                  for r in rounds]
        return statistics.median(values)

    F = statistics.median(r["F"] for r in rounds)
    summary = {"F_seconds": F}
    for method in methods:
        summary[method] = {phase.split("/")[1]: round(per_state(method, phase), 4) for phase in PHASES}
        summary[method]["iteration"] = round(per_state(method), 4)
        summary[method]["iteration_in_F"] = round(per_state(method) / F, 2)
        summary[method]["update_in_F"] = round(per_state(method, "time/train") / F, 2)
    per_state_of = lambda r, m: sum(r[m][p] for p in PHASES) / r[m]["rows"]  # noqa: E731
    for method in methods:
        if method != "rwr":
            ratios = [per_state_of(r, method) / per_state_of(r, "rwr") for r in rounds]
            summary[f"ratio_{method}_over_rwr"] = {"per_round": [round(x, 2) for x in ratios],
                                                   "median": round(statistics.median(ratios), 2)}
    out = {"command": "python benchmarks/cost/iteration_cost.py " + " ".join(
        f"--{k.replace('_', '-')} {v}" for k, v in vars(args).items() if k != "output"),
        "machine": platform.processor() or platform.machine(), "threads": args.threads, "rounds": rounds,
        "summary": summary}
    Path(args.output).write_text(json.dumps(out, indent=2) + "\n")
    print("| method | rollout | reflect | score | update | iteration (s/state) | iteration (F) |")
    print("|---|---:|---:|---:|---:|---:|---:|")
    for method in methods:
        s = summary[method]
        print(f"| {method} | {s['rollout']:.3f} | {s['reflect']:.3f} | {s['score']:.3f} | {s['train']:.3f} | "
              f"{s['iteration']:.3f} | {s['iteration_in_F']:.1f} |")
    print(f"F = {F:.3f} s per state; " + "; ".join(
        f"{m} / rwr = {summary[f'ratio_{m}_over_rwr']['median']:.2f} (rounds {summary[f'ratio_{m}_over_rwr']['per_round']})"
        for m in methods if m != "rwr"))
    return out


if __name__ == "__main__":
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    os.environ.setdefault("HF_DATASETS_OFFLINE", "1")
    main()
