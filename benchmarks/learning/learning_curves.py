"""Learning curves on any environment (BabyAI goto by default; ``--env``: any BabyAI task, key-door).

RICOL, the expert ceiling, RWR, Monte-Carlo, GiGPO, self-distillation and GRPO, same budget. Every
RICOL-family method runs :class:`ricol_trl.RICOLTrainer` with the same default model
(SmolLM2-135M-Instruct), LoRA, training seeds, episodes per iteration, epochs over all rows and
learning rate; only the estimator (and the loss it needs) differs:

* ``ricol``: RICL advantages from the scripted hindsight reflector (``--style``, default
  ``action``: it names only the best action), pi* = pi^(1-alpha) pi'^alpha, ``loss_type="target"``;
* ``ricol_reference``: the same, with the adapter-disabled base model as the in-context critic
  (``icl_scorer="reference"``: pi* ∝ pi_k exp(alpha A / beta), A measured by the base model);
* ``expert``: the distillation ceiling, pi* uniform over the planner's optimal actions of every
  visited state (no in-context scoring): what the model and the update can learn from these
  states at best;
* ``rwr``: exp(return / beta) weights, no credit assignment, ``loss_type="token_awr"``;
* ``monte_carlo``: return-to-go minus the mean over identical observations (``state`` baseline),
  ``loss_type="token_awr"``;
* ``gigpo``: GiGPO's group-in-group advantages (episode-level over 4 episodes of one reset seed,
  plus step-level over the visits of identical observations in that group; gamma 0.95,
  mean-std normalisation), ``loss_type="token_awr"``: the same episodes per iteration, a quarter
  of the seeds, as GRPO below;
* ``self_distill``: SDPO-style self-distillation toward the same reflector's feedback-conditioned
  teacher pi'_k (sampled-token reverse KL on the taken action's tokens, ``loss_type="self_distill"``);
* ``grpo``: TRL's own ``GRPOTrainer`` with :mod:`ricol_trl.grpo`'s multi-turn rollout (an episode
  is one completion, reward = its return, groups of 4 episodes from one seed), the same number of
  training episodes; its policy sees the whole conversation.

``--env`` trains on another environment (another BabyAI task, or the key-door corridor with
``--env-kwargs``) with the same recipe and that environment's scripted expert.

Evaluation follows the learning-claim rules: greedy episodes on seeds from 100000 (never a
training seed), played to the environment's own step cap (64, BALROG's), ``--eval-episodes``
(default 50) per point with a 95 % Wilson interval, several training seeds (``--seeds``). The
untrained model's evaluation is the same for every method and seed (greedy, same seeds, a LoRA
adapter starts at zero), so it is measured once. Each (method, seed) run is saved as soon as it
ends under ``--workdir/results/``, and a rerun skips the runs already there: the benchmark can be
stopped and resumed, or split (``--methods``, ``--seeds``). ``--report`` only aggregates.

    python benchmarks/learning/learning_curves.py                                  # hours on 2 cores
    python benchmarks/learning/learning_curves.py --methods ricol,expert --seeds 0,1,2
    python benchmarks/learning/learning_curves.py --report                         # tables and plot only
    python benchmarks/learning/learning_curves.py --env keydoor --env-kwargs '{"start": "random"}' --workdir outputs/keydoor
    python benchmarks/learning/learning_curves.py --model tiny --iterations 1 --episodes 2 --eval-episodes 2 \\
        --seeds 0 --workdir /tmp/smoke --output /tmp/smoke/goto.json    # smoke run

Writes ``--output`` (JSON: every run, the per-point means over seeds with intervals, env steps to
50 % and 80 % success) and the plot next to it (``.png``), and prints the table in markdown.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

METHODS = {
    "ricol": {"advantage_estimator": "ricl", "loss_type": "target", "icl_scorer": "policy"},
    "ricol_reference": {"advantage_estimator": "ricl", "loss_type": "target", "icl_scorer": "reference"},
    "expert": {"advantage_estimator": "expert", "loss_type": "target"},
    "rwr": {"advantage_estimator": "rwr", "loss_type": "token_awr"},
    "monte_carlo": {"advantage_estimator": "monte_carlo", "loss_type": "token_awr", "monte_carlo_baseline": "state"},
    "gigpo": {"advantage_estimator": "gigpo", "loss_type": "token_awr", "group_size": 4},
    "self_distill": {"advantage_estimator": "ricl", "loss_type": "self_distill"},
}
#: the methods that learn from the scripted hindsight reflector
REFLECTED = ("ricol", "ricol_reference", "expert", "self_distill")
EVAL_SEED = 100_000


def _env_kwargs(args) -> dict:
    return json.loads(args.env_kwargs) if args.env_kwargs else {}


def step_cap(args) -> int:
    """The environment's own step cap (BabyAI goto: 64), at which every evaluation plays."""
    from ricol_trl.envs import step_cap as env_step_cap

    cap = env_step_cap(args.env, **_env_kwargs(args))
    if cap is None:
        raise SystemExit(f"{args.env} has no step cap (max_steps) to evaluate at")
    return cap


def expert_for(args):
    """The scripted hindsight expert of ``--env`` in the benchmark's phrasing."""
    from ricol_trl.reflectors import make_reflector

    return make_reflector("expert", args.env, style=args.style, unseen=args.unseen if args.env.startswith("babyai/") else None)


def _load(args):
    from ricol_trl.models import load_model

    return load_model(None if args.model == "default" else args.model)


def base_evaluation(args) -> dict:
    """The untrained model, greedy, on the evaluation seeds at the environment's own cap."""
    import torch

    from ricol_trl.prompts import WindowedPrompter

    from ricol_trl.rollout import ScoringPolicy, RolloutSettings, collect_rollouts
    from ricol_trl.trajectories import summarize

    model, tokenizer = _load(args)
    started = time.perf_counter()
    policy = ScoringPolicy(model, tokenizer, temperature=1.0, seed=0, batch_size=16)
    with torch.no_grad():
        data = collect_rollouts(policy, args.env, num_episodes=args.eval_episodes, num_envs=min(args.eval_episodes, 25),
                                env_kwargs=_env_kwargs(args),
                                seeds=[EVAL_SEED + i for i in range(args.eval_episodes)],
                                prompter=WindowedPrompter(args.history_window),
                                settings=RolloutSettings(greedy=True, stop_on_repeat=True, progress=False))
    summary = summarize(data)
    return {"success_rate": summary["success_rate"], "mean_return": summary["mean_return"],
            "mean_length": summary["mean_length"], "episodes": summary["episodes"],
            "seconds": time.perf_counter() - started}


def run(method: str, seed: int, args) -> dict:
    """One RICOL-family run: train, evaluating after every ``--eval-every`` iterations."""
    import torch
    from peft import LoraConfig

    from ricol_trl import RICOLConfig, RICOLTrainer

    model, tokenizer = _load(args)
    config = RICOLConfig(
        output_dir=os.path.join(args.workdir, f"{method}-seed{seed}"), num_iterations=args.iterations,
        episodes_per_iteration=args.episodes, num_envs=args.episodes, epochs_per_iteration=args.epochs,
        per_device_train_batch_size=args.batch, max_episode_steps=args.max_steps, history_window=args.history_window,
        learning_rate=args.lr, alpha=args.alpha, beta=args.beta, eval_episodes=args.eval_episodes,
        eval_seed=EVAL_SEED, eval_every_iterations=args.eval_every, agreement_states=args.agreement_states,
        use_cpu=not torch.cuda.is_available(), seed=seed, rollout_seed=10_000 * seed, disable_tqdm=True,
        env_kwargs=_env_kwargs(args) or None,
        report_to="none", logging_steps=10, **METHODS[method],
    )
    reflector = expert_for(args) if method in REFLECTED else None
    trainer = RICOLTrainer(
        model, args=config, env=args.env, processing_class=tokenizer, reflector=reflector,
        peft_config=LoraConfig(r=args.lora_r, lora_alpha=2 * args.lora_r, target_modules="all-linear", lora_dropout=0.0),
    )
    started = time.perf_counter()
    trainer.train()
    records = trainer.iteration_records()
    ends, steps, total_env = trainer.iteration_end_steps(records), [], 0.0
    for record in records:
        total_env += record["env_steps"]
        steps.append(total_env)
    points = []
    for entry in trainer.state.log_history:
        if "eval_success_rate" in entry:
            done = sum(1 for end in ends if end <= entry["step"])
            points.append({"iterations": done, "env_steps": steps[done - 1] if done else 0.0,
                           "success_rate": entry["eval_success_rate"], "mean_return": entry["eval_mean_return"],
                           "episodes": entry["eval_episodes"],
                           **({"agreement_argmax": entry["eval_agreement_argmax"]} if "eval_agreement_argmax" in entry else {})})
    keep = ("success_rate", "env_steps", "rows", "update_steps", "kl_base_to_icl", "kl_to_base", "fit/kl_target_before",
            "fit/kl_target_after", "agreement/p_optimal", "agreement/argmax", "time/rollout", "time/reflect",
            "time/score", "time/train")
    return {"method": method, "seed": seed, "points": points,
            "iterations": [{k: r[k] for k in keep if k in r} for r in records],
            "seconds": time.perf_counter() - started}


def run_grpo(seed: int, args) -> dict:
    """TRL's GRPOTrainer on the same number of training episodes, evaluated the same way."""
    os.environ.setdefault("TRL_EXPERIMENTAL_SILENCE", "1")
    import torch
    from peft import LoraConfig
    from transformers import TrainerCallback
    from trl import GRPOConfig, GRPOTrainer

    from ricol_trl.grpo import episode_prompts, episode_return_reward, make_rollout_func, play_conversations

    group = 4
    if args.episodes % group:
        raise SystemExit(f"grpo needs --episodes divisible by {group}")
    steps_per_iteration = args.episodes // group
    model, tokenizer = _load(args)
    env_kwargs, cap = _env_kwargs(args) or None, step_cap(args)
    prompts = episode_prompts(args.env, seeds=range(10_000 * seed, 10_000 * seed + args.iterations * steps_per_iteration),
                              env_kwargs=env_kwargs)
    eval_seeds = [EVAL_SEED + i for i in range(args.eval_episodes)]
    rollout = make_rollout_func(args.env, prompts, max_episode_steps=args.max_steps, seed=seed, env_kwargs=env_kwargs)
    lengths: list[int] = []
    successes: list[bool] = []

    def counted(batch_prompts, trainer):
        out = rollout(batch_prompts, trainer)
        lengths.extend(out["length"])
        successes.extend(bool(s) for s in out["success"])
        return out

    points = []

    def evaluate(model, done: int) -> dict:
        played = play_conversations(model, tokenizer, args.env, eval_seeds, cap, greedy=True, env_kwargs=env_kwargs)
        return {"iterations": done, "env_steps": float(sum(lengths)),
                "success_rate": sum(e["success"] for e in played) / len(played),
                "mean_return": sum(e["episode_return"] for e in played) / len(played),
                "episodes": len(played), "mean_length": sum(e["length"] for e in played) / len(played)}

    def adapter_is_zero(model) -> bool:
        # LoRA starts with B = 0; while every B is still exactly 0 the policy is the untrained one
        return all(float(p.detach().abs().max()) == 0.0 for n, p in model.named_parameters() if "lora_B" in n)

    class Evaluate(TrainerCallback):
        def on_train_begin(self, cb_args, state, control, model=None, **kwargs):
            # the conversation policy's own starting point (not the windowed prompts' untrained one)
            points.append(evaluate(model, 0))

        def on_step_end(self, cb_args, state, control, model=None, **kwargs):
            done = state.global_step // steps_per_iteration
            if state.global_step % steps_per_iteration == 0 and (done % args.eval_every == 0 or done == args.iterations):
                if adapter_is_zero(model):
                    # greedy play of an unchanged policy repeats the starting evaluation exactly
                    points.append(dict(points[0], iterations=done, env_steps=float(sum(lengths)), unchanged=True))
                else:
                    points.append(evaluate(model, done))

    config = GRPOConfig(
        output_dir=os.path.join(args.workdir, f"grpo-seed{seed}"), num_generations=group,
        per_device_train_batch_size=group, max_steps=args.iterations * steps_per_iteration, learning_rate=args.lr,
        lr_scheduler_type="constant", logging_steps=1, report_to="none", use_cpu=not torch.cuda.is_available(),
        bf16=False, max_completion_length=8192, disable_tqdm=True, seed=seed, save_strategy="no",
    )
    trainer = GRPOTrainer(model=model, reward_funcs=episode_return_reward, args=config, train_dataset=prompts,
                          processing_class=tokenizer, rollout_func=counted,
                          peft_config=LoraConfig(r=args.lora_r, lora_alpha=2 * args.lora_r, target_modules="all-linear",
                                                 lora_dropout=0.0),
                          callbacks=[Evaluate()])
    started = time.perf_counter()
    trainer.train()
    return {"method": "grpo", "seed": seed, "points": points,
            "train_mean_reward": [e["reward"] for e in trainer.state.log_history if "reward" in e],
            "train_episodes": len(successes), "train_successes": sum(successes),
            "adapter_changed": not adapter_is_zero(trainer.model),
            "seconds": time.perf_counter() - started}


def wilson(rate: float, n: int) -> tuple[float, float]:
    from ricol_trl.trajectories import success_interval

    return success_interval(rate, n)


def optimal_return(args) -> float | None:
    """The mean return of the optimal policy on the evaluation seeds, where it is known exactly
    (the key-door corridor's dynamic programme); ``None`` elsewhere."""
    if args.env != "keydoor":
        return None
    from ricol_trl.envs import make_env
    from ricol_trl.experts.keydoor import exact_values, optimal_policy

    env = make_env(args.env, **_env_kwargs(args))
    values = exact_values(optimal_policy(**env.dynamics_kwargs()), **env.dynamics_kwargs())
    total = 0.0
    for i in range(args.eval_episodes):
        env.reset(seed=EVAL_SEED + i)
        total += values.value(env.state)
    return total / args.eval_episodes


def aggregate(base: dict, runs: list[dict], optimal: float | None = None, episodes_per_iteration: int = 8) -> dict:
    """Per method: success at each evaluation point averaged over seeds, with the Wilson interval
    of the pooled episodes, and the env steps at which the mean first reaches 50 % and 80 %; with
    ``optimal`` (the optimal policy's mean return on the evaluation seeds) also the first point
    where every seed's greedy policy is optimal (its mean return equals it)."""
    table = {}
    for method in sorted({r["method"] for r in runs}):
        mine = [r for r in runs if r["method"] == method]
        by_iteration: dict[int, list[dict]] = {}
        for r in mine:
            for p in r["points"]:
                by_iteration.setdefault(p["iterations"], []).append(p)
        # a method that evaluates its own starting policy (GRPO's conversation) starts from it
        start = by_iteration.pop(0, None)
        start_rate = (sum(p["success_rate"] * p["episodes"] for p in start) / sum(p["episodes"] for p in start)
                      if start else base["success_rate"])
        start_n = sum(p["episodes"] for p in start) if start else base["episodes"]
        curve = [{"iterations": 0, "env_steps": 0.0, "success_rate": start_rate,
                  "interval": wilson(start_rate, start_n), "seeds": len(mine)}]
        for k in sorted(by_iteration):
            points = by_iteration[k]
            n = sum(p["episodes"] for p in points)
            rate = sum(p["success_rate"] * p["episodes"] for p in points) / n
            curve.append({"iterations": k, "env_steps": sum(p["env_steps"] for p in points) / len(points),
                          "success_rate": rate, "interval": wilson(rate, n), "seeds": len(points),
                          "per_seed": [p["success_rate"] for p in points],
                          "mean_return": sum(p["mean_return"] for p in points) / len(points),
                          "per_seed_return": [p["mean_return"] for p in points]})
        reach = {}
        for goal in (0.5, 0.8):
            hit = next((c["env_steps"] for c in curve if c["success_rate"] >= goal), None)
            reach[f"env_steps_to_{int(goal * 100)}"] = hit
        if optimal is not None:
            first = next((c for c in curve[1:] if all(abs(r - optimal) < 1e-4 for r in c["per_seed_return"])), None)
            reach["env_steps_to_optimal"] = None if first is None else first["env_steps"]
            reach["episodes_to_optimal"] = None if first is None else first["iterations"] * episodes_per_iteration
        table[method] = {"curve": curve, **reach, "seeds": sorted(r["seed"] for r in mine),
                         "seconds_per_run": sum(r["seconds"] for r in mine) / len(mine)}
    return table


def markdown(base: dict, table: dict, optimal: float | None = None) -> str:
    extra = optimal is not None
    lines = ["| method | seeds | final greedy success (95 % interval) | env steps | to 50 % | to 80 % |"
             + (" final mean return | episodes to optimal |" if extra else "") + " minutes per run |",
             "|---|---|---|---|---|---|" + ("---|---|" if extra else "") + "---|"]
    low, high = wilson(base["success_rate"], base["episodes"])
    lines.append(f"| untrained | - | {base['success_rate']:.0%} ({low:.0%}-{high:.0%}) | 0 | | |"
                 + (f" {base['mean_return']:.3f} (optimal {optimal:.3f}) | |" if extra else "") + " |")
    for method, row in table.items():
        last = row["curve"][-1]
        f = lambda v: "not reached" if v is None else f"{v:.0f}"  # noqa: E731
        lines.append(f"| {method} | {len(row['seeds'])} | {last['success_rate']:.0%} ({last['interval'][0]:.0%}-"
                     f"{last['interval'][1]:.0%}) | {last['env_steps']:.0f} | {f(row['env_steps_to_50'])} | "
                     f"{f(row['env_steps_to_80'])} |"
                     + (f" {last['mean_return']:.3f} | {f(row['episodes_to_optimal'])} |" if extra else "")
                     + f" {row['seconds_per_run'] / 60:.1f} |")
    return "\n".join(lines)


def plot(table: dict, path: str, env: str, cap: int) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5.5, 3.4), dpi=120)
    for method, row in table.items():
        xs = [c["env_steps"] for c in row["curve"]]
        ys = [c["success_rate"] for c in row["curve"]]
        ax.plot(xs, ys, marker="o", label=f"{method} ({len(row['seeds'])} seed{'s' if len(row['seeds']) != 1 else ''})")
        ax.fill_between(xs, [c["interval"][0] for c in row["curve"]], [c["interval"][1] for c in row["curve"]], alpha=0.12)
    ax.set_xlabel("environment steps (training rollouts)")
    ax.set_ylabel(f"greedy success, {cap}-step cap")
    ax.set_ylim(-0.02, 1.02)
    ax.set_title(f"{env}, SmolLM2-135M-Instruct + LoRA")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def parse_args(argv=None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--model", default="default", help="'default' (SmolLM2-135M-Instruct) or 'tiny'")
    parser.add_argument("--env", default="babyai/goto", help="environment id (babyai/*, keydoor)")
    parser.add_argument("--env-kwargs", default="", help='JSON keyword arguments of the environment, e.g. \'{"start": "random"}\'')
    parser.add_argument("--methods", default="ricol,ricol_reference,expert,rwr,monte_carlo,gigpo,self_distill,grpo")
    parser.add_argument("--seeds", default="0,1,2", help="training seeds (each its own rollout seeds)")
    parser.add_argument("--iterations", type=int, default=3)
    parser.add_argument("--episodes", type=int, default=8, help="episodes per iteration")
    parser.add_argument("--epochs", type=int, default=1, help="passes over all rows per iteration")
    parser.add_argument("--batch", type=int, default=8, help="states per optimizer step")
    parser.add_argument("--max-steps", type=int, default=20, help="cap on training episodes (evaluation: the env's own)")
    parser.add_argument("--history-window", type=int, default=0)
    parser.add_argument("--style", default="action", help="phrasing of the hindsight reflector")
    parser.add_argument("--unseen", default="search", choices=("plan", "search"),
                        help="what the reflector recommends while the target is out of view")
    parser.add_argument("--eval-episodes", type=int, default=50)
    parser.add_argument("--eval-every", type=int, default=1, help="evaluate after every N-th iteration and the last")
    parser.add_argument("--agreement-states", type=int, default=48)
    parser.add_argument("--lr", type=float, default=1e-3)
    parser.add_argument("--lora-r", type=int, default=8)
    parser.add_argument("--alpha", type=float, default=1.0)
    parser.add_argument("--beta", type=float, default=1.0)
    parser.add_argument("--workdir", default="outputs/goto_learning")
    parser.add_argument("--output", default="docs/benchmarks/goto_learning.json")
    parser.add_argument("--report", action="store_true", help="only aggregate the saved runs")
    return parser.parse_args(argv)


def main(argv=None) -> dict:
    args = parse_args(argv)
    methods = [m.strip() for m in args.methods.split(",") if m.strip()]
    for method in methods:
        if method not in METHODS and method != "grpo":
            raise SystemExit(f"unknown method {method!r}; choose from {sorted(METHODS) + ['grpo']}")
    seeds = [int(s) for s in args.seeds.split(",") if s.strip()]
    results_dir = os.path.join(args.workdir, "results")
    os.makedirs(results_dir, exist_ok=True)

    # what a saved run depends on: a resume with other settings must not mix its runs in (how often
    # a run was evaluated changes which points it has, not what it learned: runs may differ in it)
    settings = {k: v for k, v in vars(args).items()
                if k not in ("methods", "seeds", "workdir", "output", "report", "eval_every")}
    defaults = vars(parse_args([]))   # a setting added later reads as its default in older runs
    base_settings = {k: settings[k] for k in ("model", "env", "env_kwargs", "history_window", "eval_episodes")}

    def saved(name: str, compute, settings=settings):
        path = os.path.join(results_dir, f"{name}.json")
        if os.path.exists(path):
            with open(path) as handle:
                value = json.load(handle)
            if "settings" in value and any(value["settings"].get(k, defaults[k]) != settings[k] for k in settings):
                differ = sorted(k for k in settings if value["settings"].get(k, defaults[k]) != settings[k])
                raise SystemExit(f"{path} was run with other settings ({', '.join(differ)}): "
                                 "use another --workdir, or the same settings")
            return value
        if args.report:
            return None
        value = dict(compute(), settings=settings)
        with open(path + ".tmp", "w") as handle:
            json.dump(value, handle, indent=2)
        os.replace(path + ".tmp", path)
        print(name, json.dumps(value)[:400], flush=True)
        return value

    base = saved(f"untrained-h{args.history_window}-e{args.eval_episodes}", lambda: base_evaluation(args), base_settings)
    runs = []
    for method in methods:
        for seed in seeds:
            result = saved(f"{method}-seed{seed}",
                           lambda: run_grpo(seed, args) if method == "grpo" else run(method, seed, args))
            if result is not None:
                runs.append(result)
    if base is None or not runs:
        raise SystemExit(f"nothing to report in {results_dir}")
    optimal = optimal_return(args)
    table = aggregate(base, runs, optimal, args.episodes)
    shown = sys.argv[1:] if argv is None else list(argv)
    summary = {"command": "python benchmarks/learning/learning_curves.py " + " ".join(shown), "args": vars(args),
               "untrained": base, "methods": table, "runs": runs,
               **({"optimal_mean_return": optimal} if optimal is not None else {})}
    os.makedirs(os.path.dirname(args.output) or ".", exist_ok=True)
    with open(args.output, "w") as handle:
        json.dump(summary, handle, indent=2)
    plot(table, os.path.splitext(args.output)[0] + ".png", args.env, step_cap(args))
    print(markdown(base, table, optimal))
    return summary


if __name__ == "__main__":
    main()
