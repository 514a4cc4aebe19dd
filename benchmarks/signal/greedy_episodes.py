"""What a run's greedy test episodes did, read from their saved trajectories: where they failed.

For every training seed's evaluation folder (``<runs>/seed<S>/eval_test_<precision>/trajectories``,
what ``fresh_block.py`` saves), it counts per episode:

* BabaIsAI (an ``X is win`` rule in the observation): where the winning object lies at the first
  step (``above``, ``below`` or ``same row`` as the agent, from the observation's object list;
  ``not in view`` without one), the first move and the successes per side, and the failures whose
  last move undoes the one before it (an up-down or left-right 2-cycle, which ends a greedy
  episode on a repeated state);
* BabyAI missions that carry an object (``put the X next to the Y``, ``pick up the X``, read by
  the trajectory reflector's own mission and observation parsers): the episodes in which the agent
  carried the mission's object (BALROG's text starts with ``You carry a X`` then), carried
  anything, pressed "drop", and succeeded.

Nothing is run: it reads the episodes ``fresh_block.py``'s evaluation saved.

    python benchmarks/signal/greedy_episodes.py --runs outputs/fb_putnext_advance_labels_aggregate_balance1_cap40/fp32 \\
        --seeds 0 --output docs/benchmarks/putnext_advance_labels_aggregate_balance1_cap40_greedy_episodes.json
"""

from __future__ import annotations

import argparse
import json
import re
import sys
from collections import Counter, defaultdict
from pathlib import Path

from ricol_trl.reflectors.trajectory import parse_mission, parse_observation
from ricol_trl.trajectories import episodes as episode_rows

WIN_RULE = re.compile(r"^(\w+) is win$", re.M)


def win_object_side(observation: str) -> str:
    """Where the winning object lies relative to the agent in a BabaIsAI observation."""
    rule = WIN_RULE.search(observation)
    if rule is None:
        return "not in view"
    for line in observation.splitlines():
        if line.startswith(rule.group(1) + " ") and " is " not in line:
            return "above" if " up" in line else "below" if " down" in line else "same row"
    return "not in view"


OPPOSITE = {"up": "down", "down": "up", "left": "right", "right": "left"}


def ends_in_two_cycle(actions: list[str]) -> bool:
    """The last move undoes the one before it (up then down, left then right): a greedy episode
    ends on a repeated state, so an up-down 2-cycle ends it after its second move."""
    return len(actions) >= 2 and OPPOSITE.get(actions[-2]) == actions[-1]


def babaisai_census(eps: list[list[dict]]) -> dict:
    """First moves and successes by where the winning object lies; failures ending in a 2-cycle."""
    sides: dict[str, Counter] = defaultdict(Counter)
    cycles = failures = 0
    for steps in eps:
        side = sides[win_object_side(steps[0]["observation"])]
        success = bool(steps[-1]["episode_success"])
        side["episodes"] += 1
        side["success"] += success
        side["first " + steps[0]["action"]] += 1
        if not success:
            failures += 1
            cycles += ends_in_two_cycle([s["action"] for s in steps])
    return {"episodes": len(eps), "success": sum(s["success"] for s in sides.values()),
            "by_win_object_side": {k: dict(v) for k, v in sorted(sides.items())},
            "failures": failures, "failures_ending_in_a_two_cycle": cycles}


def carry_census(eps: list[list[dict]]) -> dict:
    """How far the episodes of a carrying mission got: carried its object, pressed drop, won."""
    counts = Counter()
    for steps in eps:
        mission = parse_mission(steps[0]["mission"])
        wanted = [stage.desc for stage in (mission.stages if mission else ()) if stage.role in ("pickup", "putnext")]
        carried = [parse_observation(s["next_observation"]).carrying for s in steps]
        counts["carried the mission's object"] += any(desc.matches(c) for desc in wanted for c in carried)
        counts["carried anything"] += any(c is not None for c in carried)
        counts["pressed drop"] += any(s["action"] == "drop" for s in steps)
        counts["success"] += bool(steps[-1]["episode_success"])
    return {"episodes": len(eps), **dict(counts)}


def census(rows) -> dict:
    """:func:`babaisai_census` or :func:`carry_census` of an evaluation's rows, by their text."""
    eps = [[rows[i] for i in indices] for indices in episode_rows(rows).values()]
    if not eps:
        return {"episodes": 0}
    if WIN_RULE.search(eps[0][0]["observation"]):
        return babaisai_census(eps)
    return carry_census(eps)


def main(argv: list[str] | None = None) -> int:
    import datasets

    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--runs", type=Path, required=True, help="a fresh_block.py condition folder (holds seed<S>/)")
    parser.add_argument("--seeds", required=True, help="comma-separated training seeds")
    parser.add_argument("--precision", default="fp32", help="the evaluation's precision (its folder eval_test_<p>)")
    parser.add_argument("--output", type=Path, help="where to write the JSON report (each seed's census is printed either way)")
    args = parser.parse_args(argv)
    report = {"command": "python benchmarks/signal/greedy_episodes.py " + " ".join(sys.argv[1:] if argv is None else argv),
              "runs": str(args.runs), "seeds": {}}
    for seed in [int(s) for s in args.seeds.split(",")]:
        folder = args.runs / f"seed{seed}" / f"eval_test_{args.precision}" / "trajectories"
        if not folder.exists():
            parser.error(f"{folder} does not exist: run fresh_block.py's evaluation of seed {seed} first")
        report["seeds"][str(seed)] = census(datasets.load_from_disk(str(folder)))
        print(f"seed {seed}: {json.dumps(report['seeds'][str(seed)])}")
    if args.output:
        args.output.write_text(json.dumps(report, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
