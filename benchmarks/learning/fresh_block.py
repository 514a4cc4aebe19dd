"""The README main job over several training seeds and precisions, evaluated on a fresh seed block.

Each run is ``ricol-trl train --config examples/train_babyai_goto.yaml`` as written, with only
``--seed s --rollout_seed 10000*s`` (training seed s plays its own training episodes; seed 0 is the
README's run) and no evaluation inside the job; each trained adapter is then evaluated greedily by
``ricol-trl eval --adapter`` on ``--episodes`` episodes of the **test block** (reset seeds from
``--test-seed``, default 1,000,000: no training, tuning, agreement or earlier evaluation run used
them) at goto's own 64-step cap. The tuning block of earlier figures (seeds 100,000-100,099, the
trainer's ``eval_seed``) is the *validation* block and is not used here.

Conditions (what the process's ``"auto"`` resolves to, forced by ``$RICOL_TRL_PRECISION``):

* ``fp32``: everything in fp32 (what a CPU without native bf16 gets);
* ``bf16``: rollouts, in-context scoring and evaluation in bf16, the update in fp32
  (``--bf16 false``; what ``"auto"`` gave on a CPU with AVX512-BF16/AMX or a GPU before
  ``RICOLConfig.bf16`` followed the acting precision);
* ``bf16_update_bf16``: the same with the update autocast to bf16 too (``--bf16 true``), so the
  policy is trained in the precision it acts in: what ``"auto"`` gives there now.

Every adapter is evaluated on the test block in each of ``--eval-precisions`` (default both), so
the precision a policy was trained in and the one it acts in are separated.

Runs are resumable and can be split between processes with ``--shard i/n``: a finished training
or evaluation is kept, and an interrupted training resumes from its last checkpoint (every training
checkpoints every 5 optimizer steps, keeping one, and runs with ``--resume_from_checkpoint true``:
``RESUMABLE``), so rerunning the same command after a kill or a session's end loses at most 5
optimizer steps. The report gives, per condition, every seed's test success, the mean with
its seed-level 95 % t-interval (:func:`ricol_trl.trajectories.seed_interval`) beside the pooled
Wilson interval, the held-out agreement before training, and the time of each run. Seeds whose run
folders are gone (another session's machine) join a report from the report they were written to,
``--merge earlier.json``, which must describe the same runs (config, environment, test block,
``--train-arg`` flags); each such seed keeps ``"from"``.

    python benchmarks/learning/fresh_block.py --shard 0/2 & python benchmarks/learning/fresh_block.py --shard 1/2   # ~100 min on 2 cores
    python benchmarks/learning/fresh_block.py --report-only     # the table from what has finished
    python benchmarks/learning/fresh_block.py --model tiny --seeds 0,1 --episodes 2 --conditions fp32 --workdir /tmp/fb   # smoke
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
CONDITIONS = {
    "fp32": ({"RICOL_TRL_PRECISION": "fp32"}, []),
    "bf16": ({"RICOL_TRL_PRECISION": "bf16"}, ["--bf16", "false"]),
    "bf16_update_bf16": ({"RICOL_TRL_PRECISION": "bf16"}, ["--bf16", "true", "--use_cpu", "true"]),
}


#: every training checkpoints every few optimizer steps (the LoRA adapter, optimizer and RNG
#: state: a few MB) and resumes from its last complete checkpoint, keeping the saved iterations:
#: an interrupted training continues where it stopped instead of starting again
RESUMABLE = ["--save_strategy", "steps", "--save_steps", "5", "--save_total_limit", "1", "--resume_from_checkpoint", "true"]


def _run(command: list[str], env_extra: dict, log: Path) -> float:
    env = dict(os.environ, OMP_NUM_THREADS=os.environ.get("OMP_NUM_THREADS", "1"), **env_extra)
    started = time.perf_counter()
    with open(log, "a") as handle:
        subprocess.run(command, env=env, stdout=handle, stderr=subprocess.STDOUT, check=True, cwd=ROOT)
    return time.perf_counter() - started


def eval_on_test_block_command(args, out: Path, precision: str, adapter: Path | None, *extra: str) -> list[str]:
    """``ricol-trl eval`` of ``adapter`` (``None``: the untrained model) on the ``--episodes``
    test-block episodes from ``--test-seed``, greedy, acting in ``precision``, into ``out``; ``extra``
    flags appended (e.g. ``--loop-escape``)."""
    return [sys.executable, "-m", "ricol_trl.cli", "eval", *(["--adapter", str(adapter)] if adapter is not None else []),
            "--env", args.env, "--episodes", str(args.episodes), "--num-envs", str(min(args.episodes, 25)),
            "--seed", str(args.test_seed), "--output-dir", str(out), "--no-progress", "--precision", precision,
            *(["--model", args.model] if args.model != "default" else []), *extra]


def run_one(args, condition: str, seed: int) -> None:
    env_extra, flags = CONDITIONS[condition]
    run_dir = Path(args.workdir) / condition / f"seed{seed}"
    run_dir.mkdir(parents=True, exist_ok=True)
    times_file = run_dir / "times.json"
    times = json.loads(times_file.read_text()) if times_file.exists() else {}
    cli = [sys.executable, "-m", "ricol_trl.cli"]
    if not (run_dir / "summary.json").exists():
        command = cli + ["train", "--config", args.config, "--output_dir", str(run_dir), "--seed", str(seed),
                         "--rollout_seed", str(10_000 * seed), "--eval_episodes", "0", "--disable_tqdm", "true",
                         *(["--model", args.model] if args.model != "default" else []), *args.train_env, *flags,
                         *RESUMABLE, *args.train_args]
        times["train_seconds"] = _run(command, env_extra, run_dir / "train.log")
        times_file.write_text(json.dumps(times))
    for precision in args.eval_precisions:
        out = run_dir / f"eval_test_{precision}"
        if (out / "summary.json").exists():
            continue
        command = eval_on_test_block_command(args, out, precision, run_dir)
        times[f"eval_{precision}_seconds"] = _run(command, env_extra, run_dir / "eval.log")
        times_file.write_text(json.dumps(times))
    print(f"{condition} seed {seed}: done", flush=True)


def paired_differences(table: dict, precisions: list[str]) -> dict:
    """Each later condition against each earlier one, seed by seed where both evaluated the same
    training seed in the same acting precision (:func:`ricol_trl.trajectories.paired_seed_difference`):
    ``"<condition> - <baseline>"`` -> per acting precision the seeds, their differences and the
    mean with its t-interval. Needs two shared seeds."""
    from ricol_trl.trajectories import paired_seed_difference

    names, pairs = list(table), {}
    for i, baseline in enumerate(names):
        for condition in names[i + 1 :]:
            for precision in precisions:
                rates = [{s["seed"]: s["test_success"].get(precision) for s in table[c]["seeds"]} for c in (condition, baseline)]
                seeds = sorted(s for s in rates[0] if rates[0][s] is not None and rates[1].get(s) is not None)
                if len(seeds) < 2:
                    continue
                mean, low, high = paired_seed_difference([rates[0][s] for s in seeds], [rates[1][s] for s in seeds])
                pairs.setdefault(f"{condition} - {baseline}", {})[f"acting_{precision}"] = {
                    "seeds": seeds, "differences": [rates[0][s] - rates[1][s] for s in seeds],
                    "mean": mean, "t_interval": [low, high]}
    return pairs


def earlier_seed_records(report: dict, path: str, args, condition: str) -> list[dict]:
    """The seed records of ``condition`` in an earlier ``report`` (read from ``path``), each marked with
    ``"from": path``, for a report whose runs' folders are gone (another session, another machine).
    The earlier report must describe the same runs: the same config, environment, test block and
    ``--train-arg`` flags; otherwise a ``ValueError`` names the field that differs."""
    ours = {"config": args.config, "env": args.env, "test_block": [args.test_seed, args.test_seed + args.episodes - 1],
            "train_args": args.train_args}
    theirs = dict(report, train_args=_train_args_of(report.get("command", "")))
    for field, value in ours.items():
        if theirs.get(field) != value:
            raise ValueError(f"--merge {path}: its {field} is {theirs.get(field)!r}, this report's is {value!r}; "
                             "merge only reports of the same runs")
    return [dict(record, **{"from": path}) for record in report["conditions"].get(condition, {}).get("seeds", [])]


def _train_args_of(command: str) -> list[str]:
    """The ``--train-arg`` values of a recorded ``fresh_block.py`` command line, in order, written
    either way argparse takes them (``--train-arg=V`` or ``--train-arg V``)."""
    words = command.split()
    return [word.split("=", 1)[1] if word.startswith("--train-arg=") else words[i + 1]
            for i, word in enumerate(words)
            if word.startswith("--train-arg=") or (word == "--train-arg" and i + 1 < len(words))]


def report(args) -> dict:
    from ricol_trl.trajectories import seed_interval, success_interval

    earlier = [(path, json.loads(Path(path).read_text())) for path in args.merge]
    table: dict = {}
    for condition in args.conditions:
        seeds = []
        for seed in args.seeds:
            run_dir = Path(args.workdir) / condition / f"seed{seed}"
            # the evaluations that have finished (a seed may be evaluated in one acting precision only)
            tests = {p: run_dir / f"eval_test_{p}" / "summary.json" for p in args.eval_precisions}
            tests = {p: t for p, t in tests.items() if t.exists()}
            if not (run_dir / "summary.json").exists() or not tests:
                continue
            summary = json.loads((run_dir / "summary.json").read_text())
            evaluations = {p: json.loads(t.read_text()) for p, t in tests.items()}
            first = summary["iterations"][0] if summary.get("iterations") else {}
            times = json.loads((run_dir / "times.json").read_text()) if (run_dir / "times.json").exists() else {}
            seeds.append({
                "seed": seed, "test_success": {p: e["success_rate"] for p, e in evaluations.items()},
                "test_episodes": args.episodes, "test_seeds": [args.test_seed, args.test_seed + args.episodes - 1],
                "run_precision": summary.get("precision"),
                "agreement_argmax_before": first.get("agreement/argmax"),
                "agreement_p_optimal_before": first.get("agreement/p_optimal"),
                "training_success": [r.get("success_rate") for r in summary.get("iterations", [])],
                **{k: round(v, 1) for k, v in times.items()},
            })
        found = {s["seed"] for s in seeds}
        for path, report_ in earlier:   # a seed run here wins over the same seed in an earlier report
            for record in earlier_seed_records(report_, path, args, condition):
                if record["seed"] in args.seeds and record["seed"] not in found:
                    seeds.append(record)
                    found.add(record["seed"])
        seeds.sort(key=lambda s: s["seed"])
        entry: dict = {"seeds": seeds}
        for precision in args.eval_precisions:   # one summary per precision it acts in, over the seeds evaluated so
            rates = [s["test_success"][precision] for s in seeds if precision in s["test_success"]]
            if not rates:
                continue
            episodes = args.episodes * len(rates)
            pooled = sum(rates) / len(rates)
            figures = {"pooled": {"rate": pooled, "episodes": episodes, "wilson": list(success_interval(pooled, episodes))}}
            if len(rates) >= 2:
                mean, low, high = seed_interval(rates)
                figures["seed_mean"] = {"rate": mean, "t_interval": [low, high], "n_seeds": len(rates)}
            entry[f"acting_{precision}"] = figures
        table[condition] = entry
    result = {
        "config": args.config, "env": args.env, "test_block": [args.test_seed, args.test_seed + args.episodes - 1],
        "validation_block": [100_000, 100_099], "training_seeds": "rollout_seed = 10000 * seed",
        "command": "python benchmarks/learning/fresh_block.py " + " ".join(args.argv), "note": args.note, "conditions": table,
        "paired": paired_differences(table, args.eval_precisions),
    }
    if args.output:
        Path(args.output).parent.mkdir(parents=True, exist_ok=True)
        Path(args.output).write_text(json.dumps(result, indent=2))
    return result


def main(argv=None) -> dict:
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--config", default="examples/train_babyai_goto.yaml")
    parser.add_argument("--model", default="default")
    parser.add_argument("--conditions", default=",".join(CONDITIONS))
    parser.add_argument("--seeds", default="0,1,2,3,4")
    parser.add_argument("--episodes", type=int, default=100)
    parser.add_argument("--test-seed", type=int, default=1_000_000)
    parser.add_argument("--eval-precisions", default="fp32,bf16", help="precisions each adapter is evaluated in")
    parser.add_argument("--workdir", default="outputs/fresh_block")
    parser.add_argument("--output", default="docs/benchmarks/goto_fresh_block.json")
    parser.add_argument("--shard", default="0/1", help="i/n: run every n-th (seed, condition) pair from the i-th")
    parser.add_argument("--report-only", action="store_true")
    parser.add_argument("--merge", action="append", default=[], metavar="REPORT.json",
                        help="an earlier report of the same runs whose folders are gone: its seeds that are in --seeds "
                             "and not in --workdir join this report, marked with where they came from (repeatable)")
    parser.add_argument("--note", default="", help="how the runs were made, when not all by this command (kept in the report)")
    parser.add_argument("--env", default=None,
                        help="environment trained and evaluated on (default: the config's env), e.g. babyai/pickup")
    parser.add_argument("--train-arg", dest="train_args", action="append", default=[],
                        help="an extra ricol-trl train flag (repeatable; e.g. --train-arg=--num_iterations --train-arg=1)")
    args = parser.parse_args(argv)
    args.argv = argv
    args.conditions = [c for c in args.conditions.split(",") if c]
    unknown = set(args.conditions) - set(CONDITIONS)
    if unknown:
        parser.error(f"unknown conditions {sorted(unknown)}; choose from {sorted(CONDITIONS)}")
    args.seeds = [int(s) for s in args.seeds.split(",") if s]
    if args.env is None:   # the config's environment (inherit resolved): the evaluation plays the task the run trained on
        from ricol_trl.cli import train_config_values

        args.env = train_config_values(ROOT / args.config).get("env", "babyai/goto")
        args.train_env = []
    else:
        args.train_env = ["--env", args.env]
    args.eval_precisions = [p for p in args.eval_precisions.split(",") if p]
    index, count = (int(x) for x in args.shard.split("/"))
    if not args.report_only:
        pairs = [(c, s) for s in args.seeds for c in args.conditions]   # seed-major: conditions advance together
        for c, s in pairs[index::count]:
            run_one(args, c, s)
    result = report(args)
    print(json.dumps({c: {k: v for k, v in e.items() if k != "seeds"} for c, e in result["conditions"].items()}, indent=2))
    return result


if __name__ == "__main__":
    main()
