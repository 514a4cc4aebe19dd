"""One-at-a-time sweep of RICOL's update settings on the same rows: what each setting does to one update.

Every point trains a fresh LoRA adapter on the default model with :class:`ricol_trl.RICOLTrainer`
in offline mode, on one fixed set of rows: iteration 0 of the README main job's recipe (8 BabyAI
goto episodes of the untrained policy, capped at 20 steps, with the scripted hindsight expert's
feedback, ``style="action"``, ``unseen="search"``). The rows are collected once (or read from
``--rows``, a saved ``trajectories/iteration-XXXX/rows`` folder of such a run), so the points
differ only by the setting swept: the same states, the same feedback, the same in-context scores
(at iteration 0 the policy is the base model, so both critics coincide), the same micro-batch order.

Each point changes one setting of the base recipe (lr 1e-3, alpha 1, ``kl_coef`` 0, LoRA r 8,
one epoch, micro-batches of 8, ``icl_scorer="reference"``) and reports, after its one update:

* the held-out expert agreement (argmax and P(optimal set)) on 48 states of random goto
  episodes on seeds no training or evaluation episode uses -- the cheap learning metric;
* KL(pi* || pi_theta) on trained states before and after the update (does it reach the target,
  does it overshoot);
* KL(pi_theta || pi_base) after the update, on the same states (how far the policy moved);
* with ``--eval-episodes N`` also greedy success on N held-out episodes (seeds from 100000) at
  goto's own 64-step cap, with its 95 % Wilson interval (about 5 minutes per point on 2 cores).

``beta`` is not swept: with the target loss pi* ∝ pi exp(alpha A / beta) and A = beta (rho +
log Z), so beta cancels from the target (it scales only the ``advantage`` column).

    python benchmarks/learning/update_sweep.py --rows outputs/goto_learning_search/ricol_reference-seed0/trajectories/iteration-0000/rows
    python benchmarks/learning/update_sweep.py --points base,lr=3e-4 --eval-episodes 50
    python benchmarks/learning/update_sweep.py --model tiny --episodes 2 --agreement-states 4 --workdir /tmp/sweep \\
        --output /tmp/sweep/sweep.json --points base,alpha=0.5          # smoke run

Each point is saved under ``--workdir/results/`` as soon as it ends and a rerun skips it, so the
sweep can be stopped, resumed and split (``--points``). Writes ``--output`` (JSON) and prints a
markdown table.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

#: the base recipe: RICOLConfig fields and the LoRA rank
BASE = {"learning_rate": 1e-3, "alpha": 1.0, "kl_coef": 0.0, "lora_r": 8, "epochs_per_iteration": 1}
#: the default points: each changes one setting of BASE
POINTS = ("base", "learning_rate=3e-4", "learning_rate=3e-3", "alpha=0.5", "alpha=2", "kl_coef=0.3",
          "lora_r=4", "lora_r=16", "epochs_per_iteration=2")
EVAL_SEED = 100_000


def parse_point(point: str) -> dict:
    """``"base"`` or ``"name=value"`` (one setting of :data:`BASE`) -> the settings of the point."""
    if point == "base":
        return dict(BASE)
    name, _, value = point.partition("=")
    if name not in BASE or not value:
        raise SystemExit(f"point {point!r}: write 'base' or NAME=VALUE with NAME one of {sorted(BASE)}")
    kind = type(BASE[name])
    try:
        parsed = kind(float(value)) if kind is int else kind(value)
    except ValueError:
        raise SystemExit(f"point {point!r}: {value!r} is not a {kind.__name__}") from None
    return dict(BASE, **{name: parsed})


def _load(args):
    from ricol_trl.models import load_model

    return load_model(None if args.model == "default" else args.model)


def _config(args, output_dir: str, settings: dict, eval_episodes: int = 0):
    import torch

    from ricol_trl import RICOLConfig

    return RICOLConfig(
        output_dir=output_dir, num_iterations=1, episodes_per_iteration=args.episodes, num_envs=args.episodes,
        epochs_per_iteration=settings["epochs_per_iteration"], per_device_train_batch_size=8,
        max_episode_steps=args.max_steps, history_window=0, learning_rate=settings["learning_rate"],
        alpha=settings["alpha"], kl_coef=settings["kl_coef"], advantage_estimator="ricl", loss_type="target",
        icl_scorer="reference", eval_episodes=eval_episodes, eval_seed=EVAL_SEED, eval_every_iterations=0,
        agreement_states=args.agreement_states, use_cpu=not torch.cuda.is_available(), seed=args.seed,
        rollout_seed=10_000 * args.seed, disable_tqdm=True, report_to="none", logging_steps=10,
    )


def _lora(rank: int):
    from peft import LoraConfig

    return LoraConfig(r=rank, lora_alpha=2 * rank, target_modules="all-linear", lora_dropout=0.0)


def _reflector():
    from ricol_trl.reflectors import make_reflector

    return make_reflector("expert", "babyai/goto", style="action", unseen="search")


def collect_rows(args) -> str:
    """Iteration 0 of the base recipe, played once; returns its saved rows folder."""
    from ricol_trl import RICOLTrainer

    output_dir = os.path.join(args.workdir, "collect")
    rows = os.path.join(output_dir, "trajectories", "iteration-0000", "rows")
    if not os.path.isdir(rows):
        model, tokenizer = _load(args)
        trainer = RICOLTrainer(model, args=_config(args, output_dir, BASE), env="babyai/goto",
                               processing_class=tokenizer, reflector=_reflector(), peft_config=_lora(BASE["lora_r"]))
        trainer.train()
    return rows


def kl_to_base(trainer, data) -> float:
    """Mean KL(pi_theta || pi_base) over the action set on ``data``'s states, pi_theta scored now."""
    from ricol_trl.losses import action_set_kl

    scorer = trainer.scorer
    policy = scorer.score(data["prompt"], data["actions"]).logprobs
    with scorer.reference():
        base = scorer.score(data["prompt"], data["actions"]).logprobs
    return float(action_set_kl(policy, base, policy.isfinite() & base.isfinite()))


def run_point(point: str, rows_path: str, args) -> dict:
    """One update from a fresh adapter on the fixed rows, and what it did."""
    import datasets

    from ricol_trl import RICOLTrainer
    from ricol_trl.trajectories import success_interval

    settings = parse_point(point)
    rows = datasets.load_from_disk(rows_path)
    model, tokenizer = _load(args)
    output_dir = os.path.join(args.workdir, point.replace("=", "-"))
    trainer = RICOLTrainer(model, args=_config(args, output_dir, settings, args.eval_episodes), train_dataset=rows,
                           eval_env="babyai/goto", processing_class=tokenizer, reflector=_reflector(),
                           peft_config=_lora(settings["lora_r"]))
    started = time.perf_counter()
    trainer.train()
    seconds = time.perf_counter() - started
    record = trainer.iteration_records()[0]
    after = trainer.expert_agreement()
    sample = rows.select(sorted({int(i * len(rows) / 32) for i in range(min(32, len(rows)))}))
    result = {
        "point": point, "settings": settings, "rows": record["rows"], "update_steps": record["update_steps"],
        "agreement_argmax_before": record.get("agreement/argmax"), "agreement_p_optimal_before": record.get("agreement/p_optimal"),
        "agreement_argmax_after": after.get("agreement/argmax"), "agreement_p_optimal_after": after.get("agreement/p_optimal"),
        "agreement_states": after.get("agreement/states"),
        "fit_kl_before": record.get("fit/kl_target_before"), "fit_kl_after": record.get("fit/kl_target_after"),
        "kl_to_base_after": kl_to_base(trainer, sample), "time_train": record.get("time/train"), "seconds": seconds,
    }
    if args.eval_episodes:   # eval_every_iterations=0: train() did not evaluate
        metrics = trainer.evaluate()
        rate, n = metrics["eval_success_rate"], int(metrics["eval_episodes"])
        result.update(success_rate=rate, success_interval=list(success_interval(rate, n)), eval_episodes=n)
    return result


def markdown(results: list[dict]) -> str:
    lines = ["| point | argmax agreement after (before) | P(optimal) after | KL(pi* ‖ pi) before -> after | KL(pi ‖ base) after | greedy success | update s |",
             "|---|---:|---:|---:|---:|---:|---:|"]
    for r in results:
        greedy = (f"{r['success_rate']:.0%} [{r['success_interval'][0]:.0%}, {r['success_interval'][1]:.0%}]"
                  if "success_rate" in r else "-")
        lines.append(f"| {r['point']} | {r['agreement_argmax_after']:.2f} ({r['agreement_argmax_before']:.2f}) | "
                     f"{r['agreement_p_optimal_after']:.2f} | {r['fit_kl_before']:.2f} -> {r['fit_kl_after']:.2f} | "
                     f"{r['kl_to_base_after']:.2f} | {greedy} | {r['time_train']:.0f} |")
    return "\n".join(lines)


def parse_args(argv=None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--model", default="default", help="'default' (SmolLM2-135M-Instruct) or 'tiny'")
    parser.add_argument("--points", default=",".join(POINTS), help="'base' and NAME=VALUE points, comma-separated")
    parser.add_argument("--rows", default="", help="a saved rows folder to train on (default: collect them once)")
    parser.add_argument("--episodes", type=int, default=8, help="episodes collected for the rows")
    parser.add_argument("--max-steps", type=int, default=20)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--agreement-states", type=int, default=48)
    parser.add_argument("--eval-episodes", type=int, default=0, help="greedy held-out episodes per point (0: none)")
    parser.add_argument("--workdir", default="outputs/update_sweep")
    parser.add_argument("--output", default="docs/benchmarks/update_sweep.json")
    return parser.parse_args(argv)


def main(argv=None) -> dict:
    args = parse_args(argv)
    points = [p.strip() for p in args.points.split(",") if p.strip()]
    for point in points:
        parse_point(point)   # a typo fails before any work
    rows_path = args.rows or collect_rows(args)
    results_dir = os.path.join(args.workdir, "results")
    os.makedirs(results_dir, exist_ok=True)
    results = []
    for point in points:
        path = os.path.join(results_dir, point.replace("=", "-") + f"-e{args.eval_episodes}.json")
        if os.path.exists(path):
            with open(path) as handle:
                result = json.load(handle)
        else:
            result = run_point(point, rows_path, args)
            with open(path + ".tmp", "w") as handle:
                json.dump(result, handle, indent=2)
            os.replace(path + ".tmp", path)
            print(point, json.dumps(result), flush=True)
        results.append(result)
    shown = sys.argv[1:] if argv is None else list(argv)
    summary = {"command": "python benchmarks/learning/update_sweep.py " + " ".join(shown), "args": vars(args),
               "rows": rows_path, "base": BASE, "points": results}
    os.makedirs(os.path.dirname(args.output) or ".", exist_ok=True)
    with open(args.output, "w") as handle:
        json.dump(summary, handle, indent=2)
    print(markdown(results))
    return summary


if __name__ == "__main__":
    main()
