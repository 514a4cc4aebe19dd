"""What ``durable_saves`` (fsync before and after every rename) costs per iteration save and checkpoint.

A :class:`ricol_trl.RICOLTrainer` with the default model and the main job's LoRA (r=8, all linear
layers, AdamW state created) saves, alternately with ``durable_saves=False`` and ``True`` so both
see the same disk and load:

* an iteration's rows through the trainer's own ``_save_iteration`` (the rows of a saved run when
  ``--rows`` points at one, else a random policy's 8 goto episodes of 20 steps, the main job's
  iteration size, with every column a RICOL iteration adds);
* a checkpoint through the trainer's own ``_save_checkpoint`` (adapter, optimizer, scheduler, RNG
  states, trainer state; with ``durable_saves`` also the fsyncs and the manifest).

Reports the median seconds of each, the ratio durable / not, and the added seconds per iteration
(one iteration save and one checkpoint) against the main job's iteration time (wall clock of
``docs/benchmarks/readme_recipe_goto.json`` over its iterations). Writes ``docs/benchmarks/durable_saves.json``.

    python benchmarks/reliability/durable_saves.py                       # ~1 minute
    python benchmarks/reliability/durable_saves.py --rows outputs/goto_learning_search/ricol_reference-seed0/trajectories/iteration-0000/rows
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


def _rows(path: str | None):
    import datasets

    if path:
        return datasets.load_from_disk(path), path
    from ricol_trl.reflectors import BabyAIHindsightReflector, reflect_dataset
    from ricol_trl.prompts import WindowedPrompter
    from ricol_trl.rollout import RandomPolicy, RolloutSettings, collect_rollouts

    data = collect_rollouts(RandomPolicy(seed=0), "babyai/goto", num_episodes=8, num_envs=8, seed=0,
                            prompter=WindowedPrompter(history_window=0),
                            settings=RolloutSettings(max_episode_steps=20, progress=False))
    data = reflect_dataset(data, BabyAIHindsightReflector(unseen="search"), progress=False)
    k = [len(a) for a in data["actions"]]
    data = data.add_column("logprobs_base", [[-1.0] * n for n in k]).add_column("logprobs_icl", [[[-1.0] * n] for n in k])
    data = data.add_column("advantages", [[0.0] * n for n in k]).add_column("train_weights", [[1.0 / n] * n for n in k])
    return data, "random policy, 8 goto episodes x 20 steps, with RICOL's columns"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rows", default=None, help="a saved iteration's rows folder (default: collect them)")
    parser.add_argument("--repeats", type=int, default=8)
    parser.add_argument("--output", default=str(ROOT / "docs" / "benchmarks" / "durable_saves.json"))
    args = parser.parse_args()

    import torch
    from peft import LoraConfig

    from ricol_trl import RICOLConfig, RICOLTrainer
    from ricol_trl.models import load_default_model
    from ricol_trl.reflectors import BabyAIHindsightReflector

    torch.set_num_threads(1)
    data, source = _rows(args.rows)
    model, tokenizer = load_default_model()
    folder = Path(tempfile.mkdtemp(prefix="durable-saves-", dir=ROOT / "outputs" if (ROOT / "outputs").is_dir() else None))
    config = RICOLConfig(output_dir=str(folder), save_strategy="steps", save_steps=1, report_to="none", use_cpu=True,
                         disable_tqdm=True, learning_curve=False, min_free_disk_mb=0)
    trainer = RICOLTrainer(model, args=config, env="babyai/goto", reflector=BabyAIHindsightReflector(unseen="search"),
                           processing_class=tokenizer,
                           peft_config=LoraConfig(r=8, lora_alpha=16, target_modules="all-linear", lora_dropout=0.0))
    trainer.create_optimizer_and_scheduler(num_training_steps=10)
    record = {"iteration": 0, "rows": len(data)}
    times: dict[str, dict[str, list[float]]] = {"iteration": {"off": [], "on": []}, "checkpoint": {"off": [], "on": []}}
    step = 0
    try:
        for repeat in range(args.repeats):
            for mode in (("off", "on") if repeat % 2 == 0 else ("on", "off")):
                trainer.args.durable_saves = mode == "on"
                started = time.perf_counter()
                trainer._save_iteration(step, data, record)
                times["iteration"][mode].append(time.perf_counter() - started)
                step += 1
                trainer.state.global_step = step
                started = time.perf_counter()
                trainer._save_checkpoint(trainer.model, None)   # the Trainer's save, then RICOL's seal (its on_save)
                trainer._seal_checkpoint(folder / f"checkpoint-{step}")
                times["checkpoint"][mode].append(time.perf_counter() - started)
        sizes = {"iteration_bytes": sum(p.stat().st_size for p in (folder / "trajectories" / "iteration-0001").rglob("*") if p.is_file()),
                 "checkpoint_bytes": sum(p.stat().st_size for p in (folder / "checkpoint-1").rglob("*") if p.is_file())}
    finally:
        shutil.rmtree(folder, ignore_errors=True)

    summary = {}
    for kind, modes in times.items():
        off, on = statistics.median(modes["off"]), statistics.median(modes["on"])
        summary[kind] = {"seconds_off": round(off, 4), "seconds_on": round(on, 4), "ratio": round(on / off, 2),
                         "added_seconds": round(on - off, 4)}
    added = summary["iteration"]["added_seconds"] + summary["checkpoint"]["added_seconds"]
    main_job = json.loads((ROOT / "docs" / "benchmarks" / "readme_recipe_goto.json").read_text())
    iterations = len(main_job["summary"]["iterations"])
    per_iteration = main_job["wall_clock_seconds"] / iterations
    summary["added_seconds_per_iteration"] = round(added, 4)
    summary["fraction_of_a_main_job_iteration"] = round(added / per_iteration, 5)
    out = {"command": "python benchmarks/reliability/durable_saves.py" + (f" --rows {args.rows}" if args.rows else ""),
           "rows": source, "n_rows": len(data), **sizes, "repeats": args.repeats, "machine": platform.processor() or platform.machine(),
           "filesystem_of": str(folder.parent), "summary": summary, "raw": times}
    Path(args.output).write_text(json.dumps(out, indent=2) + "\n")
    print("| save | not durable (s) | durable (s) | ratio |\n|---|---:|---:|---:|")
    for kind in ("iteration", "checkpoint"):
        s = summary[kind]
        print(f"| {kind} | {s['seconds_off']:.3f} | {s['seconds_on']:.3f} | {s['ratio']:.2f} |")
    print(f"added per iteration: {added:.3f} s = {100 * added / per_iteration:.2f} % of a main-job iteration "
          f"({per_iteration:.0f} s)")


if __name__ == "__main__":
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    os.environ.setdefault("HF_DATASETS_OFFLINE", "1")
    main()
