"""Run the BabaIsAI planning expert on every BALROG level id and write its results into docs/.

For each level id and seed, the level is generated exactly as BALROG does, the expert searches for a
shortest win within its node budget, and every plan found is replayed in a fresh text environment to
check that it wins. Results per level id (success rate, mean plan length, mean nodes expanded, time)
go to a JSON file and a markdown table.

    python benchmarks/signal/babaisai_expert.py                      # seeds 0..19, default budget
    python benchmarks/signal/babaisai_expert.py --seeds 5 --ids goto_win make_win --workers 1

Success means a plan proven shortest within the budget; "unproven" counts levels where the budget
ran out after a (possibly longer than necessary) win had been found.
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

from ricol_trl.envs.babaisai import ENV_IDS, BabaIsAIEnv, generate_level
from ricol_trl.experts.babaisai import DEFAULT_MAX_NODES, search

ROOT = Path(__file__).resolve().parents[2]


def run_one(job: tuple[str, int, int]) -> dict:
    """Plan one (level id, seed) and replay the plan in the environment."""
    name, seed, max_nodes = job
    game = generate_level(name, np.random.RandomState(seed))
    start = time.perf_counter()
    result = search(game, max_nodes=max_nodes)
    seconds = time.perf_counter() - start
    actions = result.actions or result.unproven_actions
    replay_reward = None
    if actions is not None:
        env = BabaIsAIEnv(name)
        env.reset(seed=seed)
        for action in actions:
            _, replay_reward, terminated, truncated, _ = env.step(action)
            if terminated or truncated:
                break
    return {
        "id": name,
        "seed": seed,
        "solved": result.actions is not None,
        "plan_length": len(result.actions) if result.actions else None,
        "unproven_length": len(result.unproven_actions) if result.unproven_actions else None,
        "exhausted": result.exhausted,
        "cost_bound": result.cost_bound,
        "nodes": result.nodes,
        "seconds": round(seconds, 3),
        "replay_reward": replay_reward,
        "replay_wins": bool(replay_reward and replay_reward > 0),
        "plan": result.actions,
    }


SUFFIXES = ("-distr_obj-irrelevant_rule", "-distr_obj_rule", "-distr_obj", "-distr_rule", "-distr_win_rule")


def family(name: str) -> str:
    """The family of a level id: the id without its distractor suffix."""
    for suffix in SUFFIXES:
        if name.endswith(suffix):
            return name[: -len(suffix)]
    return name


def summarise_families(rows: list[dict]) -> list[dict]:
    """One summary row per family (ids without their distractor suffix), in BALROG's order."""
    out = []
    for fam in dict.fromkeys(family(n) for n in ENV_IDS):
        mine = [r for r in rows if family(r["id"]) == fam]
        if not mine:
            continue
        solved = [r for r in mine if r["solved"]]
        out.append(
            {
                "family": fam,
                "ids": len({r["id"] for r in mine}),
                "episodes": len(mine),
                "success_rate": len(solved) / len(mine),
                "mean_plan_length": statistics.mean(r["plan_length"] for r in solved) if solved else None,
                "mean_nodes": statistics.mean(r["nodes"] for r in mine),
                "mean_seconds": statistics.mean(r["seconds"] for r in mine),
            }
        )
    return out


def summarise(rows: list[dict]) -> list[dict]:
    """One summary row per level id, in BALROG's id order."""
    out = []
    for name in ENV_IDS:
        mine = [r for r in rows if r["id"] == name]
        if not mine:
            continue
        solved = [r for r in mine if r["solved"]]
        out.append(
            {
                "id": name,
                "episodes": len(mine),
                "success_rate": len(solved) / len(mine),
                "mean_plan_length": statistics.mean(r["plan_length"] for r in solved) if solved else None,
                "mean_nodes": statistics.mean(r["nodes"] for r in mine),
                "mean_seconds": statistics.mean(r["seconds"] for r in mine),
                "unproven": sum(1 for r in mine if not r["solved"] and r["unproven_length"]),
                "unsolved_seeds": [r["seed"] for r in mine if not r["solved"]],
                "replays_win": all(r["replay_wins"] for r in mine if r["solved"] or r["unproven_length"]),
            }
        )
    return out


def markdown(summary: list[dict], max_nodes: int, seeds: int, command: str, families: list[dict] | None = None) -> str:
    """The markdown tables of the summary (per family, then per level id)."""
    lines = [
        f"Expert: `search(max_nodes={max_nodes})`, seeds 0..{seeds - 1}; produced by `{command}`.",
        "",
    ]
    if families:
        lines += [
            "| family | ids | episodes | success | mean plan length | mean nodes | mean s |",
            "|---|---|---|---|---|---|---|",
        ]
        for row in families:
            length = f"{row['mean_plan_length']:.1f}" if row["mean_plan_length"] is not None else "-"
            lines.append(
                f"| `{row['family']}` | {row['ids']} | {row['episodes']} | {row['success_rate']:.0%} | {length} | "
                f"{row['mean_nodes']:.0f} | {row['mean_seconds']:.2f} |"
            )
        lines.append("")
    lines += [
        "| level id | success | mean plan length | mean nodes | mean s | unsolved seeds (unproven win found) |",
        "|---|---|---|---|---|---|",
    ]
    for row in summary:
        length = f"{row['mean_plan_length']:.1f}" if row["mean_plan_length"] is not None else "-"
        unsolved = ", ".join(str(s) for s in row["unsolved_seeds"]) or "-"
        if row["unsolved_seeds"]:
            unsolved += f" ({row['unproven']})"
        lines.append(
            f"| `{row['id']}` | {row['success_rate']:.0%} | {length} | {row['mean_nodes']:.0f} | "
            f"{row['mean_seconds']:.2f} | {unsolved} |"
        )
    total = sum(r["episodes"] for r in summary)
    solved = sum(round(r["success_rate"] * r["episodes"]) for r in summary)
    lines += ["", f"Overall: {solved}/{total} levels solved optimally within the budget."]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    """Command-line entry point."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=20, help="seeds 0..N-1 (default 20)")
    parser.add_argument("--ids", nargs="*", default=None, help="level ids (default: all 40)")
    parser.add_argument("--max-nodes", type=int, default=DEFAULT_MAX_NODES, help="node budget per plan")
    parser.add_argument("--workers", type=int, default=2, help="processes (default 2)")
    parser.add_argument("--json", default=str(ROOT / "docs" / "benchmarks" / "babaisai_expert.json"))
    parser.add_argument("--markdown", default=str(ROOT / "docs" / "babaisai_expert.md"))
    parser.add_argument("--from-json", default=None, help="only re-render the markdown from a results JSON")
    args = parser.parse_args(argv)
    if args.from_json:
        report = json.loads(Path(args.from_json).read_text())
        report["families"] = summarise_families(report["episodes"])
        Path(args.from_json).write_text(json.dumps(report, indent=1) + "\n")
        text = markdown(report["summary"], report["max_nodes"], report["seeds"], report["command"], report["families"])
        Path(args.markdown).write_text(text)
        print(text)
        return 0
    ids = args.ids or ENV_IDS
    unknown = [i for i in ids if i not in ENV_IDS]
    if unknown:
        parser.error(f"unknown ids: {unknown}")
    jobs = [(name, seed, args.max_nodes) for name in ids for seed in range(args.seeds)]
    # hardest families first so that the pool stays busy until the end
    jobs.sort(key=lambda j: ("make_win" not in j[0] or not j[0].startswith("two_room"), ENV_IDS.index(j[0]), j[1]))
    start = time.time()
    rows = []
    with ProcessPoolExecutor(max_workers=max(1, args.workers)) as pool:
        for row in pool.map(run_one, jobs, chunksize=1):
            rows.append(row)
            flag = "ok" if row["solved"] else ("unproven" if row["unproven_length"] else "none")
            print(f"{row['id']:58s} seed {row['seed']:2d}  {flag:8s} len={row['plan_length']} "
                  f"nodes={row['nodes']} {row['seconds']:.1f}s", flush=True)
    rows.sort(key=lambda r: (ENV_IDS.index(r["id"]), r["seed"]))
    summary = summarise(rows)
    families = summarise_families(rows)
    command = "python benchmarks/signal/babaisai_expert.py" + (" " + " ".join(argv) if argv else "")
    if argv is None and len(sys.argv) > 1:
        command = "python benchmarks/signal/babaisai_expert.py " + " ".join(sys.argv[1:])
    report = {
        "command": command,
        "max_nodes": args.max_nodes,
        "seeds": args.seeds,
        "wall_seconds": round(time.time() - start, 1),
        "python": platform.python_version(),
        "machine": platform.machine(),
        "summary": summary,
        "families": families,
        "episodes": rows,
    }
    Path(args.json).parent.mkdir(parents=True, exist_ok=True)
    Path(args.json).write_text(json.dumps(report, indent=1) + "\n")
    text = markdown(summary, args.max_nodes, args.seeds, command, families)
    Path(args.markdown).write_text(text)
    print(text)
    bad = [r for r in rows if (r["solved"] or r["unproven_length"]) and not r["replay_wins"]]
    if bad:
        print(f"{len(bad)} plans did not win when replayed: {[(r['id'], r['seed']) for r in bad]}")
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
