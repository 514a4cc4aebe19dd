"""How much of RICOL's target pi* lands on the action the reflector named, from a run's saved rows.

For each labelled row of each saved iteration (a row whose reflection names an action,
``feedback_action``), it reads pi_k's probability of the named action (``logprobs_policy``, what
the policy gave it when it acted; ``action_logprobs`` where a run saved no other) and pi*'s (``train_weights``, the target the update trains
toward), and whether the named action is pi*'s argmax; per iteration and per named action.
Plain distillation of the labels (``advantage_estimator="labels"``) puts all of pi* on the named
action by construction; RICOL's pi* = pi_k exp(alpha A / beta) puts there what the in-context
critic's shift adds to pi_k. Where the rows hold the frozen critic's scores (``logprobs_base``,
``logprobs_icl``: ``icl_scorer="reference"``) it also gives the critic's probability of the named
action without and with the feedback, so a critic that lifts an action pi_k has all but ruled
out shows as a large lift and a small pi*; and the actions the policy took. Where the rows carry
``episode_id`` and ``step`` it also counts the steps taken after three or more left turns in a row
within an episode (the agent has looked in all four directions from that cell) and what they were
labelled: a search rule that labels them "turn left" again makes spinning in place a fixed point.
Nothing is run: it reads the rows ``fresh_block.py`` training saved.

    python benchmarks/signal/target_label_mass.py --runs outputs/fresh_block_trajectory/bf16 --seeds 0,1,2,3,4 \\
        --output docs/benchmarks/goto_trajectory_target_label_mass.json
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections import Counter, defaultdict
from pathlib import Path

import datasets

ROOT = Path(__file__).resolve().parents[2]


def labels_after_left_turns(rows: datasets.Dataset, turns: int = 3) -> dict | None:
    """The steps that follow ``turns`` or more left turns in a row within their episode (in step
    order), and the action each was labelled with (``""``: no label); ``None`` without the
    ``episode_id``, ``step`` and ``feedback_action`` columns."""
    if not {"episode_id", "step", "feedback_action"} <= set(rows.column_names):
        return None
    played = "action_played" if "action_played" in rows.column_names else "action"
    episodes, steps, actions = rows["episode_id"], rows["step"], rows[played]
    labels = [f[0] if f else "" for f in rows["feedback_action"]]
    counted, previous_episode, run = Counter(), None, 0
    for i in sorted(range(len(rows)), key=lambda i: (episodes[i], steps[i])):
        if episodes[i] != previous_episode:
            previous_episode, run = episodes[i], 0
        if run >= turns:
            counted[labels[i]] += 1
        run = run + 1 if actions[i] == "turn left" else 0
    return {"steps": sum(counted.values()), "labelled": dict(sorted(counted.items()))}


def iteration_mass(rows: datasets.Dataset) -> dict:
    """The mass summary of one iteration's rows (see the module docstring)."""
    by_label = defaultdict(lambda: {"n": 0, "policy": 0.0, "target": 0.0, "argmax": 0, "base": 0.0, "critic": 0.0})
    critic = "logprobs_icl" in rows.column_names and "logprobs_base" in rows.column_names
    # plain distillation's rows keep pi_k's scores only as the acting policy's (same weights)
    policy = "logprobs_policy" if "logprobs_policy" in rows.column_names else "action_logprobs"
    columns = ["actions", "feedback_action", "train_weights", policy] + (["logprobs_base", "logprobs_icl"] if critic else [])
    unlabelled = 0
    for row in rows.select_columns(columns):
        label = row["feedback_action"][0] if row["feedback_action"] else ""
        if not label:
            unlabelled += 1
            continue
        k = row["actions"].index(label)
        weights = row["train_weights"]
        entry = by_label[label]
        entry["n"] += 1
        entry["policy"] += math.exp(row[policy][k])
        entry["target"] += weights[k]
        entry["argmax"] += int(max(range(len(weights)), key=weights.__getitem__) == k)
        if critic:   # the frozen critic without and with the feedback (its first sample)
            entry["base"] += math.exp(row["logprobs_base"][k])
            entry["critic"] += math.exp(row["logprobs_icl"][0][k])
    labelled = sum(e["n"] for e in by_label.values())

    def mean(key: str, entries) -> float:
        entries = list(entries)
        return round(sum(e[key] for e in entries) / max(sum(e["n"] for e in entries), 1), 3 if key != "policy" else 6)

    def summary(entries) -> dict:
        entries = list(entries)
        out = {"policy_mass": mean("policy", entries), "target_mass": mean("target", entries),
               "target_argmax_is_label": mean("argmax", entries)}
        if critic:
            out.update(base_mass=mean("base", entries), critic_mass_with_feedback=mean("critic", entries))
        return out

    total = summary(by_label.values())
    return {"rows": len(rows), "labelled": labelled, "unlabelled": unlabelled,
            "actions_taken": dict(Counter(rows["action_played"])) if "action_played" in rows.column_names else None,
            "policy_mass_on_label": total["policy_mass"], "target_mass_on_label": total["target_mass"],
            "target_argmax_is_label": total["target_argmax_is_label"],
            "by_label": {label: {"n": e["n"], **summary([e])} for label, e in sorted(by_label.items())},
            "after_three_left_turns": labels_after_left_turns(rows)}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--runs", required=True, help="folder holding seed<N>/trajectories/iteration-XXXX/rows")
    parser.add_argument("--seeds", default="0,1,2,3,4")
    parser.add_argument("--output", default=None)
    args = parser.parse_args()
    report = {"command": "python benchmarks/signal/target_label_mass.py " + " ".join(sys.argv[1:]), "runs": args.runs,
              "seeds": {}}
    for seed in [int(s) for s in args.seeds.split(",")]:
        folders = sorted((Path(args.runs) / f"seed{seed}" / "trajectories").glob("iteration-*"))
        if not folders:
            raise SystemExit(f"target_label_mass: no saved iterations under {Path(args.runs) / f'seed{seed}'}")
        report["seeds"][seed] = [iteration_mass(datasets.load_from_disk(str(f / "rows"))) for f in folders]
        for i, it in enumerate(report["seeds"][seed]):
            labels = ", ".join(f"{a} x{v['n']}: pi_k {v['policy_mass']:.2g} -> pi* {v['target_mass']:.2f} (argmax "
                               f"{v['target_argmax_is_label']:.0%}" + (f"; critic {v['base_mass']:.2g} -> {v['critic_mass_with_feedback']:.2f} with it"
                                                                      if "base_mass" in v else "") + ")"
                               for a, v in it["by_label"].items())
            spin = it["after_three_left_turns"]
            spun = f"; {spin['steps']} steps after 3+ left turns, labelled {spin['labelled']}" if spin else ""
            print(f"seed {seed} iteration {i}: {it['labelled']} labelled rows; {labels}{spun}")
    if args.output:
        Path(args.output).write_text(json.dumps(report, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
