"""A small real RICOL run that SIGKILLs itself at a chosen point (the fault-injection suite's worker).

    python tests/fault_worker.py OUTPUT_DIR [--kill-at PHASE:N] [--resume] [--rollout-seed S]

The run: a tiny model from config with LoRA, key-door environments, the scripted key-door expert
with a reflection cache, 3 iterations x 2 optimizer steps, a checkpoint after every step. With
``--kill-at`` the process sends itself SIGKILL (no cleanup, no ``finally``) at the N-th (1-based)
occurrence of PHASE:

* ``rollout`` -- an environment step (inside a rollout);
* ``reflect`` -- a call of the reflector (inside reflection, before it answers);
* ``cache`` -- a reflection-cache append, after half of the line is written;
* ``score`` -- a scoring forward (rollout or in-context scoring);
* ``train`` -- a micro-batch's loss (inside an optimizer step);
* ``trajectories`` -- an iteration save, after the rows are written, before the rename;
* ``checkpoint`` -- a checkpoint save, after the weights and optimizer are written, with half of
  ``trainer_state.json`` on disk;
* ``collective`` -- an iteration's metrics reduce over processes, 3 s after the process's call
  (the others are waiting inside the reduce by then).

Under ``accelerate launch`` (several processes) ``--kill-rank R`` makes only process R die,
``--hang`` makes it hang for ever instead (alive, its sockets open: the others must time out,
``--ddp-timeout``), ``--low-disk-rank R`` makes process R's free-space probe report 0.5 MiB.

``--resume`` runs ``train(resume_from_checkpoint=True)``. ``--power-log STORE`` journals every fsync
under OUTPUT_DIR into STORE (:mod:`power_loss`), so the SIGKILL can stand for a power cut: the
folder a power loss would leave is then rebuilt from STORE. ``--no-durable`` turns
``durable_saves`` off (the journal then shows what is lost without the fsyncs).
``OUTPUT_DIR.started`` is created when the set-up (imports, model, trainer) is done and training
begins; at the end the adapter is saved to ``OUTPUT_DIR/final`` and ``OUTPUT_DIR/done.json``
records the step count.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import sys
import time
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("HF_DATASETS_OFFLINE", "1")

import torch  # noqa: E402

torch.set_num_threads(1)

from peft import LoraConfig  # noqa: E402

from ricol_trl import RICOLConfig, RICOLTrainer  # noqa: E402
from ricol_trl.envs import make_env  # noqa: E402
from ricol_trl.models import make_tiny_model  # noqa: E402
from ricol_trl.reflectors import KeyDoorHindsightReflector, ReflectionCache  # noqa: E402

PHASES = ("rollout", "reflect", "cache", "score", "train", "trajectories", "checkpoint", "collective")
RANK = int(os.environ.get("RANK", "0"))   # set by torchrun / accelerate launch


class _Killer:
    def __init__(self, spec: str | None, rank: int | None = None, hang: bool = False):
        self.phase, self.at = (None, 0) if not spec else (spec.split(":")[0], int(spec.split(":")[1]))
        if self.phase is not None and self.phase not in PHASES:
            raise SystemExit(f"unknown phase {self.phase!r}; one of {PHASES}")
        if rank is not None and rank != RANK:   # another process is the one to die
            self.phase = None
        self.hang = hang
        self.counts = dict.fromkeys(PHASES, 0)

    def reached(self, phase: str) -> bool:
        self.counts[phase] += 1
        return phase == self.phase and self.counts[phase] == self.at

    def maybe(self, phase: str) -> None:
        if self.reached(phase):
            self.now()

    def now(self) -> None:
        if self.hang:   # alive, its sockets open, answering nothing
            while True:
                time.sleep(3600)
        os.kill(os.getpid(), signal.SIGKILL)


def install(killer: _Killer) -> None:
    """Patch the points where the kill can happen (the code under test runs unchanged)."""
    import datasets
    from transformers.trainer_callback import TrainerState

    from ricol_trl.scoring import ActionScorer

    original_score = ActionScorer.score

    def score(self, *args, **kwargs):
        killer.maybe("score")
        return original_score(self, *args, **kwargs)

    ActionScorer.score = score

    original_compute_loss = RICOLTrainer.compute_loss

    def compute_loss(self, *args, **kwargs):
        killer.maybe("train")
        return original_compute_loss(self, *args, **kwargs)

    RICOLTrainer.compute_loss = compute_loss

    original_save = datasets.Dataset.save_to_disk

    def save_to_disk(self, path, *args, **kwargs):
        out = original_save(self, path, *args, **kwargs)
        killer.maybe("trajectories")
        return out

    datasets.Dataset.save_to_disk = save_to_disk

    original_state = TrainerState.save_to_json

    def save_to_json(self, json_path):
        if killer.reached("checkpoint"):
            text = json.dumps(self.__dict__, indent=2, default=str)
            with open(json_path, "w") as handle:
                handle.write(text[: len(text) // 2])
                handle.flush()
                os.fsync(handle.fileno())
            killer.now()
        return original_state(self, json_path)

    TrainerState.save_to_json = save_to_json

    original_put = ReflectionCache.put

    def put(self, key, reflection):
        if killer.reached("cache") and self.path is not None:
            line = json.dumps({"key": key, "reflection": reflection.to_dict()})
            with open(self.path, "a") as handle:
                handle.write(line[: len(line) // 2])
            killer.now()
        return original_put(self, key, reflection)

    ReflectionCache.put = put

    original_metrics = RICOLTrainer._metrics

    def metrics(self, *args, **kwargs):
        if killer.reached("collective"):   # the other processes are inside the reduce by the time this one dies
            time.sleep(3)
            killer.now()
        return original_metrics(self, *args, **kwargs)

    RICOLTrainer._metrics = metrics


class KillableReflector(KeyDoorHindsightReflector):
    def __init__(self, killer: _Killer):
        super().__init__()
        self.killer = killer

    def reflect_views(self, views, sample=0):
        self.killer.maybe("reflect")
        return super().reflect_views(views, sample)


def env_factory(killer: _Killer):
    def make():
        env = make_env("keydoor")
        step = env.step

        def counted(action):
            killer.maybe("rollout")
            return step(action)

        env.step = counted
        return env

    make.__name__ = "keydoor"
    return make


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("output_dir")
    parser.add_argument("--kill-at", default=None)
    parser.add_argument("--resume", action="store_true")
    parser.add_argument("--rollout-seed", type=int, default=0)
    parser.add_argument("--iterations", type=int, default=3)
    parser.add_argument("--power-log", default=None)
    parser.add_argument("--no-durable", action="store_true")
    parser.add_argument("--kill-rank", type=int, default=None, help="only this process dies (multi-process runs)")
    parser.add_argument("--hang", action="store_true", help="at --kill-at, hang for ever instead of dying")
    parser.add_argument("--low-disk-rank", type=int, default=None, help="this process's free-space probe says 0.5 MiB")
    parser.add_argument("--ddp-timeout", type=int, default=1800)
    args = parser.parse_args(argv)
    if args.low_disk_rank is not None and args.low_disk_rank == RANK:
        import ricol_trl.trainer.storage as storage

        storage.free_disk_bytes = lambda folder: 2**19
    if args.power_log:
        from power_loss import FsyncJournal

        os.makedirs(args.output_dir, exist_ok=True)
        FsyncJournal(args.output_dir, args.power_log).install()
    killer = _Killer(args.kill_at, rank=args.kill_rank, hang=args.hang)
    install(killer)
    model, tokenizer = make_tiny_model(seed=0)
    config = RICOLConfig(
        output_dir=args.output_dir, num_iterations=args.iterations, episodes_per_iteration=4, num_envs=2,
        updates_per_iteration=2, max_episode_steps=6, per_device_train_batch_size=2, learning_rate=5e-3,
        save_strategy="steps", save_steps=1, eval_strategy="no", learning_curve=False, disable_tqdm=True,
        use_cpu=True, seed=0, rollout_seed=args.rollout_seed, report_to="none",
        durable_saves=not args.no_durable, ddp_timeout=args.ddp_timeout,
        min_free_disk_mb=1 if args.low_disk_rank is not None else 0,
    )
    trainer = RICOLTrainer(model, args=config, env=env_factory(killer), reflector=KillableReflector(killer),
                           processing_class=tokenizer,
                           peft_config=LoraConfig(r=4, lora_alpha=8, target_modules="all-linear", lora_dropout=0.0))
    if RANK == 0:
        Path(str(args.output_dir) + ".started").touch()   # imports and set-up done: the run proper starts
    trainer.train(resume_from_checkpoint=True if args.resume else None)
    trainer.save_model(str(Path(args.output_dir) / "final"))
    if RANK == 0:
        Path(args.output_dir, "done.json").write_text(json.dumps({"global_step": trainer.state.global_step}))
    if torch.distributed.is_initialized():
        torch.distributed.destroy_process_group()   # left to the interpreter's exit, gloo's threads can abort the process


if __name__ == "__main__":
    sys.exit(main())
