"""Learning on BabyAI goto: RICOL vs RWR vs Monte-Carlo advantages through the same trainer.

Every method runs :class:`ricol_trl.RICOLTrainer` with the same default model (SmolLM2-135M-
Instruct), LoRA, seeds, rollout episodes and optimizer steps, so the environment-step budgets match
(the episodes are the same seeds; their lengths follow each policy). Only the advantage estimator
(and the loss it needs) differs:

* ``ricol``: RICL advantages from the scripted hindsight reflector, ``loss_type="target"``;
* ``rwr``: exp(return / beta) weights, no credit assignment, ``loss_type="token_awr"``;
* ``monte_carlo``: return-to-go minus the batch mean, ``loss_type="token_awr"``.

Before training and after every iteration each method plays the same greedy evaluation episodes;
the figures (success rate and mean return against cumulative environment steps) go to
``docs/benchmarks/goto_learning.json`` and ``docs/benchmarks/goto_learning.png``.

    python benchmarks/goto_learning.py                          # ~45 minutes on 2 cores
    python benchmarks/goto_learning.py --model tiny --iterations 1 --episodes 2   # smoke run

* ``grpo``: TRL's own ``GRPOTrainer`` with :mod:`ricol_trl.grpo`'s multi-turn rollout function
  (an episode = one completion of actions and masked observation turns, reward = its return,
  groups of 4 episodes from one seed), the same total number of training episodes, so the same
  environment-step budget. Its policy sees the whole conversation (multi-turn GRPO's format)
  and is evaluated the same way; the others see the last two steps.
"""

from __future__ import annotations

import argparse
import json
import os
import time

METHODS = {
    "ricol": {"advantage_estimator": "ricl", "loss_type": "target"},
    "rwr": {"advantage_estimator": "rwr", "loss_type": "token_awr"},
    "monte_carlo": {"advantage_estimator": "monte_carlo", "loss_type": "token_awr"},
}


def run(method: str, args) -> dict:
    import torch
    from peft import LoraConfig

    from ricol_trl import RICOLConfig, RICOLTrainer
    from ricol_trl.models import load_model
    from ricol_trl.reflectors import BabyAIHindsightReflector

    model, tokenizer = load_model(None if args.model == "default" else args.model)
    config = RICOLConfig(
        output_dir=os.path.join(args.workdir, method), num_iterations=args.iterations,
        episodes_per_iteration=args.episodes, num_envs=args.episodes, updates_per_iteration=args.updates,
        per_device_train_batch_size=args.batch, max_episode_steps=args.max_steps, learning_rate=args.lr,
        lr_scheduler_type="constant", alpha=args.alpha, beta=args.beta, eval_episodes=args.eval_episodes,
        eval_strategy="steps", eval_steps=args.updates, use_cpu=not torch.cuda.is_available(), seed=args.seed,
        disable_tqdm=True, **METHODS[method],
    )
    trainer = RICOLTrainer(
        model, args=config, env="babyai/goto", processing_class=tokenizer,
        reflector=BabyAIHindsightReflector() if method == "ricol" else None,
        peft_config=LoraConfig(r=8, lora_alpha=16, target_modules="all-linear", lora_dropout=0.0),
    )
    started = time.perf_counter()
    evals = [trainer.evaluate()]
    trainer.train()
    evals += [e for e in trainer.state.log_history if "eval_success_rate" in e and "step" in e and e["step"] > 0]
    records = trainer.iteration_records()
    steps, total = [0.0], 0.0
    for record in records:
        total += record["env_steps"]
        steps.append(total)
    return {
        "env_steps": steps,
        "eval_success_rate": [e["eval_success_rate"] for e in evals],
        "eval_mean_return": [e["eval_mean_return"] for e in evals],
        "train_success_rate": [r["success_rate"] for r in records],
        "seconds": time.perf_counter() - started,
        "time_split": {k: sum(r.get(k, 0.0) for r in records) for k in ("time/rollout", "time/reflect", "time/score", "time/train")},
    }


def run_grpo(args) -> dict:
    import os as _os

    _os.environ.setdefault("TRL_EXPERIMENTAL_SILENCE", "1")
    import torch
    from peft import LoraConfig
    from transformers import TrainerCallback
    from trl import GRPOConfig, GRPOTrainer

    from ricol_trl.grpo import episode_prompts, episode_return_reward, make_rollout_func, play_conversations
    from ricol_trl.models import load_model

    group = 4
    if args.episodes % group:
        raise SystemExit(f"grpo needs --episodes divisible by {group}")
    steps_per_iteration = args.episodes // group
    model, tokenizer = load_model(None if args.model == "default" else args.model)
    # the training seeds of RICOL's iterations (rollout_seed 0 + k * episodes + i), one group each
    prompts = episode_prompts("babyai/goto", seeds=range(args.iterations * steps_per_iteration))
    eval_seeds = [100_000 + i for i in range(args.eval_episodes)]   # RICOLConfig's eval seeds
    rollout = make_rollout_func("babyai/goto", prompts, max_episode_steps=args.max_steps, seed=args.seed)
    lengths: list[int] = []

    def counted(batch_prompts, trainer):
        out = rollout(batch_prompts, trainer)
        lengths.extend(out["length"])
        return out

    evals, env_steps = [], []

    def evaluate(trainer_model):
        played = play_conversations(trainer_model, tokenizer, "babyai/goto", eval_seeds, args.max_steps, greedy=True)
        evals.append({"success_rate": sum(e["success"] for e in played) / len(played),
                      "mean_return": sum(e["episode_return"] for e in played) / len(played)})
        env_steps.append(float(sum(lengths)))

    class EvalEveryIteration(TrainerCallback):
        def on_step_end(self, cb_args, state, control, model=None, **kwargs):
            if state.global_step % steps_per_iteration == 0:
                evaluate(model)

    config = GRPOConfig(
        output_dir=os.path.join(args.workdir, "grpo"), num_generations=group, per_device_train_batch_size=group,
        max_steps=args.iterations * steps_per_iteration, learning_rate=args.lr, lr_scheduler_type="constant",
        logging_steps=1, report_to="none", use_cpu=not torch.cuda.is_available(), bf16=False,
        max_completion_length=8192, disable_tqdm=True, seed=args.seed, save_strategy="no",
    )
    trainer = GRPOTrainer(model=model, reward_funcs=episode_return_reward, args=config, train_dataset=prompts,
                          processing_class=tokenizer, rollout_func=counted,
                          peft_config=LoraConfig(r=8, lora_alpha=16, target_modules="all-linear", lora_dropout=0.0),
                          callbacks=[EvalEveryIteration()])
    started = time.perf_counter()
    evaluate(trainer.model)
    trainer.train()
    return {
        "env_steps": env_steps,
        "eval_success_rate": [e["success_rate"] for e in evals],
        "eval_mean_return": [e["mean_return"] for e in evals],
        "train_mean_reward": [e["reward"] for e in trainer.state.log_history if "reward" in e],
        "seconds": time.perf_counter() - started,
    }


def plot(results: dict, path: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5, 3.2), dpi=120)
    for method, r in results.items():
        ax.plot(r["env_steps"][: len(r["eval_success_rate"])], r["eval_success_rate"], marker="o", label=method)
    ax.set_xlabel("environment steps (training rollouts)")
    ax.set_ylabel("greedy success rate")
    ax.set_ylim(-0.02, 1.02)
    ax.set_title("BabyAI goto, SmolLM2-135M + LoRA")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--model", default="default")
    parser.add_argument("--methods", default="ricol,rwr,monte_carlo,grpo")
    parser.add_argument("--iterations", type=int, default=3)
    parser.add_argument("--episodes", type=int, default=4, help="episodes per iteration")
    parser.add_argument("--updates", type=int, default=4, help="optimizer steps per iteration")
    parser.add_argument("--batch", type=int, default=4, help="states per optimizer step")
    parser.add_argument("--max-steps", type=int, default=16, help="episode length cap")
    parser.add_argument("--eval-episodes", type=int, default=8)
    parser.add_argument("--lr", type=float, default=1e-3)
    parser.add_argument("--alpha", type=float, default=1.0)
    parser.add_argument("--beta", type=float, default=1.0)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--workdir", default="outputs/goto_learning")
    parser.add_argument("--output", default="docs/benchmarks/goto_learning.json")
    args = parser.parse_args()
    results = {}
    for method in [m.strip() for m in args.methods.split(",") if m.strip()]:
        if method not in METHODS and method != "grpo":
            parser.error(f"unknown method {method!r}; choose from {sorted(METHODS) + ['grpo']}")
        results[method] = run_grpo(args) if method == "grpo" else run(method, args)
        print(method, json.dumps(results[method]))
    summary = {"command": "python benchmarks/goto_learning.py", "args": vars(args), "results": results}
    os.makedirs(os.path.dirname(args.output) or ".", exist_ok=True)
    with open(args.output, "w") as handle:
        json.dump(summary, handle, indent=2)
    plot(results, os.path.splitext(args.output)[0] + ".png")


if __name__ == "__main__":
    main()
