"""Soak and load: resident memory over a long RICOL run, and of one very wide rollout.

1. Soak: a real RICOLTrainer run -- a tiny model from config with LoRA, 64 BabyAI goto
   environments side by side, the scripted expert reflector with its on-disk cache, trajectories
   saved every iteration, checkpoints every ``--save-every`` iterations -- for ``--iterations``
   iterations (default 30). The process's resident set size (VmRSS) is read at the start of every
   iteration, as it is and again after ``gc.collect()`` + glibc ``malloc_trim(0)`` (the memory
   still in use, without what the allocator keeps), with Python's live block count; after
   ``--warmup`` iterations they should stay flat. Reported: per iteration, the least-squares
   slope after warm-up (MiB per iteration) and the max - min after warm-up.
2. Load: one rollout with 256 environments side by side (tiny model, BabyAI goto, 3 steps each),
   in a fresh subprocess: the RSS before it and the peak RSS during it (sampled every 5 ms), i.e.
   what 256 live environments, their prompts and the batched scoring add (``--smollm2`` measures
   the same with the default model; ``--wide-only`` runs only this, tiny model, for the test).

    python benchmarks/reliability/soak.py                         # ~10 minutes on 2 cores
    python benchmarks/reliability/soak.py --iterations 6 --envs 8 # smoke run

Writes docs/benchmarks/soak.json (``--out``).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def rss_mib() -> float:
    with open("/proc/self/status") as handle:
        for line in handle:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    raise RuntimeError("no VmRSS in /proc/self/status")


def trimmed() -> tuple[float, int]:
    """RSS after a full garbage collection and glibc's malloc_trim (memory still in use, not
    memory the allocator keeps), and the Python allocator's live block count."""
    import ctypes
    import gc

    gc.collect()
    try:
        ctypes.CDLL("libc.so.6").malloc_trim(0)
    except OSError:
        pass
    return rss_mib(), sys.getallocatedblocks()


def _slope(points: list[tuple[int, float]]) -> float:
    n = len(points)
    mean_i = sum(i for i, _ in points) / n
    mean_m = sum(m for _, m in points) / n
    return sum((i - mean_i) * (m - mean_m) for i, m in points) / max(sum((i - mean_i) ** 2 for i, _ in points), 1e-9)


def soak(iterations: int, envs: int, warmup: int, save_every: int, max_steps: int) -> dict:
    import torch
    from peft import LoraConfig
    from transformers import TrainerCallback

    from ricol_trl import RICOLConfig, RICOLTrainer
    from ricol_trl.models import make_tiny_model
    from ricol_trl.reflectors import BabyAIHindsightReflector

    torch.set_num_threads(1)
    samples: list[tuple[int, float, float]] = []   # (iteration, seconds since start, RSS MiB)
    live: list[tuple[int, float, int]] = []        # (iteration, RSS MiB after gc + malloc_trim, Python blocks)
    started = time.perf_counter()

    class Probe(TrainerCallback):
        def on_step_begin(self, args, state, control, **kwargs):
            if state.global_step % args.updates_per_iteration == 0:
                iteration = state.global_step // args.updates_per_iteration
                samples.append((iteration, time.perf_counter() - started, rss_mib()))
                live.append((iteration, *trimmed()))
                print(f"iteration {iteration}: RSS {samples[-1][2]:.1f} MiB after {samples[-1][1]:.0f} s "
                      f"(after gc + malloc_trim {live[-1][1]:.1f} MiB, {live[-1][2]} Python blocks)", flush=True)

    model, tokenizer = make_tiny_model()
    with tempfile.TemporaryDirectory() as folder:
        config = RICOLConfig(
            output_dir=folder, num_iterations=iterations, episodes_per_iteration=envs, num_envs=envs,
            updates_per_iteration=1, per_device_train_batch_size=8, max_episode_steps=max_steps,
            save_strategy="steps", save_steps=save_every, save_total_limit=2, eval_strategy="no",
            learning_curve=False, disable_tqdm=True, use_cpu=True, report_to="none", logging_steps=10,
            scoring_batch_size=16,
        )
        trainer = RICOLTrainer(model, args=config, env="babyai/goto", reflector=BabyAIHindsightReflector(),
                               processing_class=tokenizer,
                               peft_config=LoraConfig(r=4, lora_alpha=8, target_modules="all-linear"))
        trainer.add_callback(Probe())
        trainer.train()
        samples.append((iterations, time.perf_counter() - started, rss_mib()))
        rows = sum(r["env_steps"] for r in trainer.iteration_records())
    after = [(i, m) for i, _, m in samples if i >= warmup]
    live_after = [(i, m) for i, m, _ in live if i >= warmup]
    blocks_after = [(i, b) for i, _, b in live if i >= warmup]
    return {
        "iterations": iterations, "envs": envs, "max_episode_steps": max_steps, "warmup_iterations": warmup,
        "rows_collected": rows, "seconds": round(time.perf_counter() - started, 1),
        "rss_mib": [[i, round(t, 1), round(m, 1)] for i, t, m in samples],
        "rss_after_warmup_first_mib": round(after[0][1], 1), "rss_last_mib": round(after[-1][1], 1),
        "rss_after_warmup_range_mib": round(max(m for _, m in after) - min(m for _, m in after), 1),
        "rss_slope_mib_per_iteration": round(_slope(after), 3),
        "live_rss_mib": [[i, round(m, 1), b] for i, m, b in live],
        "live_rss_after_warmup_range_mib": round(max(m for _, m in live_after) - min(m for _, m in live_after), 1),
        "live_rss_slope_mib_per_iteration": round(_slope(live_after), 3),
        "python_blocks_slope_per_iteration": round(_slope(blocks_after), 1),
    }


WIDE_ROLLOUT = """
import json, sys, threading, time, torch
torch.set_num_threads(1)
from ricol_trl.prompts import WindowedPrompter
from ricol_trl.rollout import RolloutSettings, ScoringPolicy, collect_rollouts
from ricol_trl.models import load_model, make_tiny_model

def rss():
    with open("/proc/self/status") as handle:
        return next(int(l.split()[1]) for l in handle if l.startswith("VmRSS:")) / 1024

model, tokenizer = make_tiny_model() if sys.argv[1] == "tiny" else load_model(None)
collect_rollouts(ScoringPolicy(model, tokenizer), "babyai/goto", num_episodes=4, num_envs=4, prompter=WindowedPrompter(history_window=2),
                 settings=RolloutSettings(max_episode_steps=2, progress=False))
before, peak, running = rss(), [0.0], [True]

def sample():   # the peak during the rollout (ru_maxrss would keep an earlier, unrelated peak)
    while running[0]:
        peak[0] = max(peak[0], rss())
        time.sleep(0.005)

sampler = threading.Thread(target=sample, daemon=True)
sampler.start()
started = time.perf_counter()
data = collect_rollouts(ScoringPolicy(model, tokenizer), "babyai/goto", num_episodes=256, num_envs=256,
                        prompter=WindowedPrompter(history_window=2), settings=RolloutSettings(max_episode_steps=3, progress=False))
seconds = time.perf_counter() - started
running[0] = False
sampler.join()
print(json.dumps({"model": sys.argv[1], "rows": len(data), "episodes": len(set(data["episode_id"])),
                  "rss_before_mib": round(before, 1), "peak_rss_during_mib": round(peak[0], 1),
                  "added_mib": round(peak[0] - before, 1), "seconds": round(seconds, 1)}))
"""


def wide_rollout(model: str) -> dict:
    env = dict(os.environ, PYTHONPATH=str(ROOT), OMP_NUM_THREADS="1", HF_HUB_OFFLINE="1")
    result = subprocess.run([sys.executable, "-c", WIDE_ROLLOUT, model], capture_output=True, text=True, env=env,
                            check=False, timeout=3600)
    if result.returncode != 0:
        raise RuntimeError(result.stderr[-3000:])
    return json.loads(result.stdout.strip().splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--iterations", type=int, default=30)
    parser.add_argument("--envs", type=int, default=64)
    parser.add_argument("--warmup", type=int, default=5)
    parser.add_argument("--save-every", type=int, default=5)
    parser.add_argument("--max-steps", type=int, default=4)
    parser.add_argument("--smollm2", action="store_true", help="also measure the 256-env rollout with SmolLM2")
    parser.add_argument("--wide-only", action="store_true", help="only the 256-env rollout (tiny model); print its JSON")
    parser.add_argument("--out", default=str(ROOT / "docs" / "benchmarks" / "soak.json"))
    args = parser.parse_args()
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    if args.wide_only:
        print(json.dumps(wide_rollout("tiny")))
        return
    result = {"soak": soak(args.iterations, args.envs, args.warmup, args.save_every, args.max_steps)}
    result["wide_rollout"] = [wide_rollout("tiny")] + ([wide_rollout("smollm2")] if args.smollm2 else [])
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(result, indent=2))
    print(json.dumps({k: v for k, v in result["soak"].items() if k not in ("rss_mib", "live_rss_mib")}, indent=2))
    print(json.dumps(result["wide_rollout"], indent=2))


if __name__ == "__main__":
    main()
