"""One iteration of the README main job's recipe on a GPU, per model: the update's tokens per second
and the peak GPU memory (run by ``benchmarks/cost/gpu_check.sh``).

For each model -- the default SmolLM2-135M-Instruct, then every one of :data:`CANDIDATES` (0.5-1.5B
instruct models) found in the local Hugging Face cache, or those named with ``--models`` -- it
trains one iteration of ``examples/train_babyai_goto.yaml`` (the same episodes, reflector, RICL
settings and LoRA; no evaluation, no agreement states) with ``bf16=True`` and bf16 scoring, and
reports:

* ``update_tokens_per_s``: tokens forwarded with gradients during the update (every micro-batch's
  packed prompts and actions, counted by a hook on the model) over the update's seconds
  (``time/train`` of the iteration record);
* ``peak_gpu_memory_gb``: ``torch.cuda.max_memory_allocated`` over the iteration (the model is
  loaded in bf16 for the larger ones, fp32 for the default, as the CLI does);
* the iteration's phase times (rollout, reflection, scoring, update) and its rows.

Nothing here runs in CI; on a machine without a GPU it refuses unless ``--device cpu`` (the smoke
run: ``python benchmarks/cost/gpu_check.py --device cpu --models tiny --episodes 2``).

    bash benchmarks/cost/gpu_check.sh                         # ~3-8 minutes on one GPU
    bash benchmarks/cost/gpu_check.sh --models Qwen/Qwen2.5-1.5B-Instruct
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import torch
import yaml

ROOT = Path(__file__).resolve().parents[2]
#: Checked for in the local cache (never downloaded) after the default model.
CANDIDATES = ("Qwen/Qwen2.5-0.5B-Instruct", "Qwen/Qwen2.5-1.5B-Instruct", "HuggingFaceTB/SmolLM2-360M-Instruct",
              "HuggingFaceTB/SmolLM2-1.7B-Instruct", "meta-llama/Llama-3.2-1B-Instruct")


def cached_models() -> list[str]:
    """The :data:`CANDIDATES` whose config and weights are in the local Hugging Face cache."""
    from huggingface_hub import try_to_load_from_cache

    found = []
    for name in CANDIDATES:
        config = try_to_load_from_cache(name, "config.json")
        weights = [try_to_load_from_cache(name, f) for f in ("model.safetensors", "model.safetensors.index.json")]
        if isinstance(config, str) and any(isinstance(w, str) for w in weights):
            found.append(name)
    return found


def recipe(path: Path) -> dict:
    with open(path) as handle:
        return yaml.safe_load(handle)


def check_one(name: str, settings: dict, device: str, episodes: int | None, workdir: Path) -> dict:
    """Train one iteration of ``settings`` (the YAML recipe) on model ``name``; return its figures."""
    from peft import LoraConfig

    from ricol_trl import RICOLConfig, RICOLTrainer
    from ricol_trl.models import load_model
    from ricol_trl.reflectors import make_reflector

    large = name not in ("default", "tiny")
    model, tokenizer = load_model(name, dtype=torch.bfloat16 if large and device == "cuda" else torch.float32,
                                  device=device)
    known = set(RICOLConfig.__dataclass_fields__)
    fields = {k: v for k, v in settings.items() if k in known}
    fields.update(output_dir=str(workdir / name.replace("/", "--")), num_iterations=1, eval_episodes=0,
                  agreement_states=0, bf16=device == "cuda", scoring_precision="bf16" if device == "cuda" else "fp32",
                  critic_precision="bf16" if device == "cuda" else "fp32", report_to=[], disable_tqdm=True,
                  save_strategy="no", learning_curve=False, use_cpu=device == "cpu")
    if episodes is not None:
        fields.update(episodes_per_iteration=episodes, num_envs=min(episodes, fields.get("num_envs", 8)))
    args = RICOLConfig(**fields)
    reflector = make_reflector(settings["reflector"], settings["env"], style=settings.get("reflector_style"),
                               unseen=settings.get("reflector_unseen"))
    lora = LoraConfig(r=settings["lora_r"], lora_alpha=settings["lora_alpha"], lora_dropout=0.0,
                      target_modules="all-linear", task_type="CAUSAL_LM")
    trainer = RICOLTrainer(model, args=args, env=settings["env"], reflector=reflector, processing_class=tokenizer,
                           peft_config=lora)
    update_tokens = []

    def count(module, positional, keywords):
        ids = keywords.get("input_ids", positional[0] if positional else None)
        if module.training and torch.is_grad_enabled() and ids is not None:
            update_tokens.append(int(ids.numel()))

    trainer.model.register_forward_pre_hook(count, with_kwargs=True)
    if device == "cuda":
        torch.cuda.reset_peak_memory_stats()
    started = time.perf_counter()
    trainer.train()
    seconds = time.perf_counter() - started
    record = trainer.iteration_records()[0]
    update_seconds = record.get("time/train")
    return {
        "model": name, "parameters": sum(p.numel() for p in trainer.model.parameters()),
        "precision": {"scoring": trainer.scorer.precision, "update_bf16": args.bf16},
        "rows": record.get("rows", record.get("states")), "update_steps": record.get("update_steps"),
        "update_tokens": sum(update_tokens), "update_seconds": update_seconds,
        "update_tokens_per_s": round(sum(update_tokens) / update_seconds, 1) if update_seconds else None,
        "peak_gpu_memory_gb": round(torch.cuda.max_memory_allocated() / 1e9, 2) if device == "cuda" else None,
        "times": {k: round(v, 2) for k, v in record.items() if k.startswith("time/")},
        "success_rate": record.get("success_rate"), "iteration_seconds": round(seconds, 1),
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--models", default=None,
                        help="comma-separated models (default: 'default' and every cached one of CANDIDATES)")
    parser.add_argument("--config", default=str(ROOT / "examples/train_babyai_goto.yaml"))
    parser.add_argument("--device", default="cuda", choices=("cuda", "cpu"))
    parser.add_argument("--episodes", type=int, default=None, help="episodes of the iteration (default: the recipe's)")
    parser.add_argument("--output", default=None, help="also write the report here (JSON)")
    args = parser.parse_args()
    if args.device == "cuda" and not torch.cuda.is_available():
        print("gpu_check: no CUDA GPU visible (torch.cuda.is_available() is False); "
              "--device cpu runs the smoke version", file=sys.stderr)
        return 2
    models = args.models.split(",") if args.models else ["default", *cached_models()]
    settings = recipe(Path(args.config))
    report = {"device": torch.cuda.get_device_name() if args.device == "cuda" else "cpu",
              "torch": torch.__version__, "config": os.path.relpath(args.config, ROOT), "runs": []}
    with tempfile.TemporaryDirectory() as workdir:
        for name in models:
            print(f"gpu_check: {name} ...", flush=True)
            try:
                figures = check_one(name, settings, args.device, args.episodes, Path(workdir))
            except torch.cuda.OutOfMemoryError as error:   # a too-large model is a finding, not a crash
                figures = {"model": name, "error": f"out of GPU memory: {error}".splitlines()[0]}
            report["runs"].append(figures)
            print(json.dumps(figures), flush=True)
            if args.device == "cuda":
                torch.cuda.empty_cache()
    print(json.dumps(report, indent=2))
    if args.output:
        Path(args.output).write_text(json.dumps(report, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
