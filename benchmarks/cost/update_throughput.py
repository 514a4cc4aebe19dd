"""Update throughput: RICOLTrainer's packed target-loss update vs TRL's SFTTrainer, same rows.

The rows: S BabyAI goto states (a uniformly random policy's rollout, so no model is needed to
collect them) times the K = 6 actions of each. TRL's SFTTrainer trains on the S*K (prompt, action)
sequences, pre-tokenised with the loss on the action tokens only, which is what a weighted NLL over
(state, action) rows costs with an off-the-shelf trainer. RICOLTrainer's ``"target"`` loss packs
each state's prompt with its K actions into one sequence (4D attention mask) and runs the LM head
on the action positions only. Same model (the default SmolLM2-135M-Instruct), the same LoRA
(r=8, all linear layers), the same optimizer, the same S states per optimizer step, and one
state per micro-batch for both (K rows for SFT, one packed row for RICOL) with S accumulation
steps, which is what fits in memory: one micro-batch of all S*K rows needs more than 17 GB in fp32
and was killed.

Each trainer runs in its own subprocess (so peak resident memory is its own) for ``--steps``
optimizer steps; the first step is a warm-up and not timed (for RICOL it also holds the
iteration's scoring). Reported: seconds per optimizer step, "row tokens" per second (the tokens of
the S*K prompt+action sequences the step trains on, identical for both: the useful work) and the
tokens actually forwarded, and peak RSS; the ratio is the figure to read (the machine is noisy).

    python benchmarks/cost/update_throughput.py                  # ~10 minutes on 2 cores
    python benchmarks/cost/update_throughput.py --model tiny     # smoke run
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time

ACTIONS = 6


def build_rows(model_name: str, states: int, seed: int):
    """The benchmark's states as a reflected trajectory dataset plus the tokenised SFT rows."""
    from ricol_trl.models import load_model
    from ricol_trl.reflectors import BabyAIHindsightReflector, reflect_dataset
    from ricol_trl.prompts import WindowedPrompter
    from ricol_trl.rollout import RandomPolicy, RolloutSettings, collect_rollouts
    from ricol_trl.scoring import completion_suffix, encode_prompt

    data = collect_rollouts(RandomPolicy(seed=seed), "babyai/goto", num_episodes=8, num_envs=8, seed=seed, prompter=WindowedPrompter(history_window=2),
                            settings=RolloutSettings(max_episode_steps=max(1, states // 4 + 1), progress=False))
    data = data.select(range(min(states, len(data))))
    data = reflect_dataset(data, BabyAIHindsightReflector(), progress=False)
    _, tokenizer = load_model(None if model_name == "default" else model_name)
    sft_rows = []
    suffix = completion_suffix(tokenizer)
    for prompt, actions in zip(data["prompt"], data["actions"]):
        prompt_ids = encode_prompt(tokenizer, prompt)
        for action in actions:
            action_ids = tokenizer(action + suffix, add_special_tokens=False)["input_ids"]
            sft_rows.append({"input_ids": prompt_ids + action_ids, "labels": [-100] * len(prompt_ids) + action_ids})
    return data, sft_rows


class StepTimer:
    """A TrainerCallback timing every optimizer step after the first."""

    def __init__(self):
        self.times: list[float] = []
        self._start = None

    def make(self):
        from transformers import TrainerCallback

        timer = self

        class _Callback(TrainerCallback):
            def on_step_begin(self, args, state, control, **kwargs):
                timer._start = time.perf_counter()

            def on_step_end(self, args, state, control, **kwargs):
                timer.times.append(time.perf_counter() - timer._start)

        return _Callback()


def run_one(kind: str, model_name: str, states: int, steps: int, seed: int, bf16: bool, out: str) -> None:
    import datasets
    import torch
    from peft import LoraConfig

    from ricol_trl.models import load_model

    data, sft_rows = build_rows(model_name, states, seed)
    model, tokenizer = load_model(None if model_name == "default" else model_name)
    lora = LoraConfig(r=8, lora_alpha=16, target_modules="all-linear", lora_dropout=0.0, task_type="CAUSAL_LM")
    timer = StepTimer()
    common = dict(output_dir=f"/tmp/update-throughput-{kind}", max_steps=steps, learning_rate=1e-4, logging_steps=1,
                  save_strategy="no", report_to="none", use_cpu=not torch.cuda.is_available(), bf16=bf16,
                  disable_tqdm=True, seed=seed, lr_scheduler_type="constant")
    row_tokens = sum(len(r["input_ids"]) for r in sft_rows)
    if kind == "sft":
        from trl import SFTConfig, SFTTrainer

        # one state's K rows per micro-batch, S micro-batches accumulated: the same rows per step
        config = SFTConfig(per_device_train_batch_size=ACTIONS, gradient_accumulation_steps=len(data), max_length=None,
                           dataset_num_proc=None, gradient_checkpointing=False, **common)
        trainer = SFTTrainer(model=model, args=config, train_dataset=datasets.Dataset.from_list(sft_rows * steps),
                             processing_class=tokenizer, peft_config=lora, callbacks=[timer.make()])
        forwarded = sum(max(len(r["input_ids"]) for r in sft_rows[i * ACTIONS:(i + 1) * ACTIONS]) * ACTIONS
                        for i in range(len(data)))     # each micro-batch right-padded
    else:
        from ricol_trl import RICOLConfig, RICOLTrainer

        # one packed state per micro-batch, S micro-batches accumulated
        config = RICOLConfig(num_iterations=1, updates_per_iteration=steps, per_device_train_batch_size=1,
                             gradient_accumulation_steps=len(data),
                             eval_episodes=0, save_trajectories=False, learning_curve=False, alpha=1.0, **{
                                 k: v for k, v in common.items() if k != "max_steps"})
        trainer = RICOLTrainer(model, args=config, train_dataset=data, processing_class=tokenizer, peft_config=lora,
                               callbacks=[timer.make()])
        per_state = [sum(len(r["input_ids"]) for r in sft_rows[i * ACTIONS:(i + 1) * ACTIONS]) -
                     (ACTIONS - 1) * sum(1 for t in sft_rows[i * ACTIONS]["labels"] if t == -100) for i in range(len(data))]
        forwarded = sum(per_state)                    # one packed row per micro-batch
    trainer.train()
    timed = timer.times[1:]
    result = {
        "kind": kind,
        "states_per_step": len(data),
        "sequences_per_step": len(sft_rows) if kind == "sft" else len(data),
        "row_tokens_per_step": row_tokens,
        "forwarded_tokens_per_step": forwarded,
        "seconds_per_step": sum(timed) / len(timed),
        "step_seconds": timer.times,
        "row_tokens_per_second": row_tokens / (sum(timed) / len(timed)),
        "peak_rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
        "torch_threads": torch.get_num_threads(),
        "bf16": bf16,
    }
    with open(out, "w") as handle:
        json.dump(result, handle)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--model", default="default")
    parser.add_argument("--states", type=int, default=8, help="states per optimizer step (default 8)")
    parser.add_argument("--steps", type=int, default=3, help="optimizer steps per trainer, the first untimed (default 3)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--bf16", action="store_true", help="bf16 autocast for both")
    parser.add_argument("--output", default="docs/benchmarks/update_throughput.json")
    parser.add_argument("--_one", choices=["sft", "ricol"], help=argparse.SUPPRESS)
    parser.add_argument("--_out", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args._one:
        run_one(args._one, args.model, args.states, args.steps, args.seed, args.bf16, args._out)
        return
    if args.steps < 2:
        parser.error("--steps must be >= 2 (the first step is not timed)")
    results = {}
    for kind in ("ricol", "sft"):
        out = f"/tmp/update-throughput-{kind}.json"
        command = [sys.executable, __file__, "--_one", kind, "--_out", out, "--model", args.model,
                   "--states", str(args.states), "--steps", str(args.steps), "--seed", str(args.seed)]
        if args.bf16:
            command.append("--bf16")
        subprocess.run(command, check=True, env=dict(os.environ, HF_HUB_OFFLINE="1", HF_DATASETS_OFFLINE="1"))
        with open(out) as handle:
            results[kind] = json.load(handle)
        print(kind, json.dumps({k: v for k, v in results[kind].items() if k != "step_seconds"}))
    summary = {
        "model": args.model,
        "command": "python benchmarks/cost/update_throughput.py " + " ".join(sys.argv[1:]),
        "results": results,
        "speedup_ricol_over_sft": results["sft"]["seconds_per_step"] / results["ricol"]["seconds_per_step"],
        "peak_rss_ratio_ricol_over_sft": results["ricol"]["peak_rss_mib"] / results["sft"]["peak_rss_mib"],
    }
    print(f"RICOL packed update: {summary['speedup_ricol_over_sft']:.2f}x SFTTrainer's speed on the same rows; "
          f"peak RSS {summary['peak_rss_ratio_ricol_over_sft']:.2f}x")
    os.makedirs(os.path.dirname(args.output) or ".", exist_ok=True)
    with open(args.output, "w") as handle:
        json.dump(summary, handle, indent=2)


if __name__ == "__main__":
    main()
