"""Where the README main job's memory goes: resident set size by phase.

Runs ``ricol-trl train`` in this process (the README main job's config by default; any flags after
``--`` are passed on, e.g. ``-- --num_iterations 1``) while a thread samples the process's resident
set size (``VmRSS`` of ``/proc/self/status``) every ``--interval`` seconds. Each sample is charged to
the phase running at that moment -- ``load`` (model and trainer set-up), ``rollout``, ``reflect``,
``scoring`` (in-context scoring with and without feedback), ``update`` (forward + backward +
optimizer steps), ``evaluation`` (greedy episodes), ``agreement`` (the held-out expert agreement)
-- found by wrapping the trainer's methods for them. Reported per phase: RSS when it first
started, its peak, and the peak's growth over the RSS at its start; and the process's peak
(``VmHWM``, what ``/usr/bin/time -v`` calls maximum resident set size).

    python benchmarks/cost/memory_profile.py --output docs/benchmarks/memory_profile.json
    python benchmarks/cost/memory_profile.py -- --num_iterations 1 --eval_episodes 2     # a short look
"""

from __future__ import annotations

import argparse
import contextlib
import functools
import json
import sys
import threading
import time
from pathlib import Path
from typing import Callable

ROOT = Path(__file__).resolve().parents[2]
PHASES = ("load", "rollout", "reflect", "scoring", "update", "optimizer", "fit", "evaluation", "agreement",
          "checkpoint", "save", "plot", "other")


def status_kib(field: str) -> int:
    """A ``/proc/self/status`` field in KiB (``VmRSS``, ``VmHWM``)."""
    with open("/proc/self/status") as handle:
        for line in handle:
            if line.startswith(field + ":"):
                return int(line.split()[1])
    raise RuntimeError(f"/proc/self/status has no {field}")


def peak_growth_gb(warm_up: Callable[[], object], measured: Callable[[], object]) -> float:
    """How far (GB) the peak resident set rises over the resident set while ``measured()`` runs,
    after ``warm_up()`` (e.g. a no-grad forward that pages the weights in) ran outside the measure:
    ``VmHWM`` is reset to the current resident set through ``/proc/self/clear_refs`` first."""
    warm_up()
    with open("/proc/self/clear_refs", "w") as handle:   # "5" resets VmHWM to the current RSS
        handle.write("5")
    before = status_kib("VmRSS")
    measured()
    return (status_kib("VmHWM") - before) / 1e6


class PhaseMemory:
    """RSS samples charged to the phase running when they were taken."""

    def __init__(self, interval: float):
        self.interval = interval
        self.stack = ["load"]
        self.phases: dict[str, dict[str, float]] = {}
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._sample, daemon=True)

    def _charge(self, phase: str, rss_mib: float) -> None:
        entry = self.phases.setdefault(phase, {"rss_at_start_mib": rss_mib, "peak_mib": rss_mib, "samples": 0})
        entry["peak_mib"] = max(entry["peak_mib"], rss_mib)
        entry["samples"] += 1

    def _sample(self) -> None:
        while not self._stop.wait(self.interval):
            self._charge(self.stack[-1], status_kib("VmRSS") / 1024)

    @contextlib.contextmanager
    def phase(self, name: str):
        self._charge(name, status_kib("VmRSS") / 1024)
        self.stack.append(name)
        try:
            yield
        finally:
            self.stack.pop()
            self._charge(name, status_kib("VmRSS") / 1024)

    def wrap(self, owner, attribute: str, name: str) -> None:
        original = getattr(owner, attribute)

        @functools.wraps(original)
        def wrapped(*args, **kwargs):
            with self.phase(name):
                return original(*args, **kwargs)

        setattr(owner, attribute, wrapped)

    def __enter__(self):
        # the phase running at the start (load) is charged now, as phase() charges each phase on
        # entry: a load shorter than one interval would otherwise have no sample at all
        self._charge(self.stack[-1], status_kib("VmRSS") / 1024)
        self._thread.start()
        return self

    def __exit__(self, *exc):
        self._stop.set()
        self._thread.join()


def main(argv=None) -> dict:
    argv = list(sys.argv[1:] if argv is None else argv)
    passed = argv[argv.index("--") + 1 :] if "--" in argv else []
    own = argv[: argv.index("--")] if "--" in argv else argv
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--config", default=str(ROOT / "examples" / "train_babyai_goto.yaml"))
    parser.add_argument("--output_dir", default="/tmp/ricol-memory-profile")
    parser.add_argument("--interval", type=float, default=0.05, help="seconds between RSS samples")
    parser.add_argument("--output", default="", help="write the JSON result here")
    args = parser.parse_args(own)

    from ricol_trl import cli, iteration
    from ricol_trl.trainer import ricol_trainer

    trainer_class = ricol_trainer.RICOLTrainer
    memory = PhaseMemory(args.interval)
    # what the training loop does outside training_step (optimizer steps, logging) is "optimizer"
    wrapped = {"_rollout": "rollout", "training_step": "update", "evaluate": "evaluation",
               "expert_agreement": "agreement", "_fit_after": "fit", "_save_checkpoint": "checkpoint",
               "save_model": "save", "create_model_card": "save", "plot_learning_curve": "plot", "train": "optimizer"}
    for attribute, name in wrapped.items():
        memory.wrap(trainer_class, attribute, name)
    memory.wrap(ricol_trainer._CheckpointSeal, "seal", "checkpoint")
    for function, name in {"reflect_dataset": "reflect", "score_with_feedback": "scoring"}.items():
        memory.wrap(iteration, function, name)   # imported by name into the iteration's module
    started = time.perf_counter()
    with memory:
        summary = cli.run_train(["--config", args.config, "--output_dir", args.output_dir, *passed])
        memory.stack[0] = "other"
    result = {
        "command": "python benchmarks/cost/memory_profile.py " + " ".join(argv),
        "seconds": time.perf_counter() - started,
        "peak_rss_mib": status_kib("VmHWM") / 1024,
        "phases": {name: {k: round(v, 1) for k, v in memory.phases[name].items()} | {
            "growth_mib": round(memory.phases[name]["peak_mib"] - memory.phases[name]["rss_at_start_mib"], 1)}
            for name in PHASES if name in memory.phases},
        "success_after": summary.get("after", {}).get("eval_after_success_rate"),
    }
    print(json.dumps(result, indent=2))
    if args.output:
        Path(args.output).write_text(json.dumps(result, indent=2) + "\n")
    return result


if __name__ == "__main__":
    main()
