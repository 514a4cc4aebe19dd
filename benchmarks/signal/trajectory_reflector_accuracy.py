"""Label accuracy of a trajectory-only BabyAI reflector against the privileged planner.

:class:`~ricol_trl.reflectors.BabyAITrajectoryReflector` (``--reflector trajectory``, the
default) labels each step from the episode's text alone (mission, observations, actions,
outcome); an LLM reflector with :data:`~ricol_trl.reflectors.HINDSIGHT_TEMPLATE` reads the same
text and names each step's best action: ``--reflector self`` is :class:`~ricol_trl.reflectors.HFReflector`
on ``--model`` (the default model, as ``ricol-trl train --reflector self --reflector_prompt
hindsight`` builds it, but decoding greedily), ``--reflector openai`` an
:class:`~ricol_trl.reflectors.OpenAIReflector` on ``--reflector-model`` at ``--base-url`` (vLLM or
any OpenAI-compatible endpoint). This benchmark plays uniform-random episodes on held-out reset
seeds (from 400000 on), labels every step with the reflector, given only the columns the
trajectory reflector reads and the action set, and compares each label with the optimal actions
of the shortest-path planner on the true state (``BabyAIHindsightReflector().optimal_actions(env_state)``).
Per task it reports:

* ``labelled``: the fraction of steps that get a label (the others get no feedback: the target was
  not seen from that step on, ...);
* ``accuracy``: how often the label is one of the planner's optimal actions (over labelled steps
  whose state the planner solves);
* ``chance_accuracy``: the accuracy a label drawn uniformly from the action set would have on
  the same judged steps (the mean share of optimal actions), the floor to read ``accuracy`` against;
* ``same_optimal_set``: how often the reflector's whole optimal set equals the planner's (LLM
  reflectors name one action: never, unless one action is optimal);
* the same two figures split by whether an object of the mission is in the agent's view at the
  step (minigrid's visibility, :func:`ricol_trl.experts.babyai.in_view`) or only seen later, the
  hindsight case;
* ``disagreements_by_length`` (trajectory reflector only): for labels outside the planner's set, whether the reflector's way
  was ``longer`` than the planner's (the planner also moves objects out of the way or toward
  each other; this reflector only walks around them), ``shorter`` (its map was too optimistic:
  cells never seen count as free) or of the ``same_length``;
* ``answers`` (LLM reflectors only): the raw answers to the first two episodes;
* ``pose_errors`` (trajectory reflector only): steps whose dead-reckoned pose (:func:`~ricol_trl.reflectors.trajectory.dead_reckon`)
  is not the true one up to the frame's rotation and shift, and ``poses_lost``.

Intervals are 95 % Wilson intervals (:func:`ricol_trl.trajectories.success_interval`) over steps;
steps of one episode are not independent, so they are narrower than they should be.
The main tasks (goto, pickup) play 100 episodes each; the others (``--also``) fewer, at the same
step cap. With the trajectory reflector: pure Python, no model, a minute or two on one core;
an LLM reflector costs its generation (one request per episode).

    python benchmarks/signal/trajectory_reflector_accuracy.py
    python benchmarks/signal/trajectory_reflector_accuracy.py --episodes 20 --also "" --output /tmp/acc.json
    python benchmarks/signal/trajectory_reflector_accuracy.py --reflector self --envs babyai/goto --episodes 30 \\
        --also "" --max-episode-steps 20 --output docs/benchmarks/hf_reflector_accuracy.json
    python benchmarks/signal/trajectory_reflector_accuracy.py --reflector openai --reflector-model Qwen/Qwen2.5-7B-Instruct \\
        --base-url http://127.0.0.1:8000/v1 --output /tmp/qwen_accuracy.json
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from pathlib import Path

from ricol_trl.experts.babyai import in_view
from ricol_trl.reflectors import HINDSIGHT_TEMPLATE, BabyAIHindsightReflector, BabyAITrajectoryReflector, Reflector
from ricol_trl.reflectors.trajectory import DIRECTIONS, READ_COLUMNS, dead_reckon
from ricol_trl.prompts import WindowedPrompter
from ricol_trl.rollout import RandomPolicy, RolloutSettings, collect_rollouts
from ricol_trl.trajectories import episodes, success_interval

ROOT = Path(__file__).resolve().parents[2]
SEED = 400_000


def _rate(hits: int, total: int) -> dict:
    rate = hits / total if total else 0.0
    low, high = success_interval(rate, total)
    return {"rate": round(rate, 4), "n": total, "hits": hits, "interval": [round(low, 4), round(high, 4)]}


def _true_pose_in_frame(state: dict, origin: dict) -> tuple[int, int, str]:
    """The true pose of ``state`` in the dead-reckoning frame of ``origin`` (step 0)."""
    x, y = state["agent_pos"][0] - origin["agent_pos"][0], state["agent_pos"][1] - origin["agent_pos"][1]
    turns = (3 - origin["agent_dir"]) % 4   # the frame calls step 0's heading north
    for _ in range(turns):
        x, y = -y, x                       # a quarter turn clockwise (y grows southward)
    return x, y, DIRECTIONS[(state["agent_dir"] + turns) % 4]


def _mission_in_view(state: dict) -> bool:
    """Whether an object of a mission target not yet completed is in the agent's view."""
    cells = {tuple(c) for c in in_view(state)}
    return any(tuple(p) in cells for t in state["targets"] if not t["completed"] for p in t["positions"])


def play(env_id: str, num_episodes: int, max_steps: int, seed: int) -> list[list[dict]]:
    """Uniform-random episodes on reset seeds from ``seed``: one list of rows per episode."""
    data = collect_rollouts(RandomPolicy(seed=0), env_id, num_episodes=num_episodes, num_envs=10, seed=seed,
                            prompter=WindowedPrompter(history_window=2), settings=RolloutSettings(max_episode_steps=max_steps, progress=False))
    table = data.to_list()
    return [[table[i] for i in rows] for rows in episodes(data).values()]


def make_llm_reflector(kind: str, model: str = "default", reflector_model: str | None = None,
                       base_url: str | None = None) -> Reflector:
    """The LLM reflector ``kind`` (``"self"``: HFReflector on ``model``; ``"openai"``:
    OpenAIReflector on ``reflector_model`` at ``base_url``) with the hindsight prompt, one request
    per episode, greedy decoding (a deterministic label per step)."""
    options = {"prompt_template": HINDSIGHT_TEMPLATE, "mode": "per_episode", "temperature": 0}
    if kind == "self":
        from ricol_trl.models import load_model
        from ricol_trl.reflectors import HFReflector

        loaded, tokenizer = load_model(model)
        # "Step k: turn right" is about 8 tokens; the budget is per step of the episode
        return HFReflector(loaded, tokenizer, max_new_tokens=12, **options)
    if kind == "openai":
        from ricol_trl.reflectors import OpenAIReflector

        if not reflector_model:
            raise ValueError("--reflector openai needs --reflector-model")
        return OpenAIReflector(reflector_model, base_url=base_url, **options)
    raise ValueError(f"unknown LLM reflector {kind!r}: expected 'self' or 'openai'")


def measure(env_id: str, num_episodes: int, max_steps: int, seed: int, reflector: Reflector | None = None) -> dict:
    """Play, label and compare one task with ``reflector`` (default: the trajectory reflector);
    return its figures."""
    started = time.perf_counter()
    groups = play(env_id, num_episodes, max_steps, seed)
    played = time.perf_counter()
    # what the reflector gets: the columns the trajectory reflector reads and the action set the
    # policy is shown (the hindsight prompt lists it), nothing hidden
    stripped = [[{k: row[k] for k in (*READ_COLUMNS, "actions") if k in row} for row in rows] for rows in groups]
    reflector = reflector if reflector is not None else BabyAITrajectoryReflector()
    scripted = isinstance(reflector, BabyAITrajectoryReflector)
    reflections = reflector.reflect(stripped)
    labelled_at = time.perf_counter()
    planner = BabyAIHindsightReflector()
    counts = {"steps": 0, "labelled": 0, "judged": 0, "accurate": 0, "same_set": 0, "pose_errors": 0, "poses_lost": 0}
    chance = 0.0   # the summed share of optimal actions over judged steps
    split = {key: {"steps": 0, "labelled": 0, "judged": 0, "accurate": 0} for key in ("in_view", "out_of_view")}
    disagreements = []
    causes = {"longer": 0, "shorter": 0, "same_length": 0}
    for rows, labels in zip(groups, reflections):
        states = [json.loads(row["env_state"]) for row in rows]
        for pose, state in zip(dead_reckon(rows) if scripted else [], states):
            if pose is None:
                counts["poses_lost"] += 1
            elif pose != _true_pose_in_frame(state, states[0]):
                counts["pose_errors"] += 1
        for row, state, label in zip(rows, states, labels):
            part = split["in_view" if _mission_in_view(state) else "out_of_view"]
            counts["steps"] += 1
            part["steps"] += 1
            if label.recommended_action is None:
                continue
            counts["labelled"] += 1
            part["labelled"] += 1
            optimal = planner.optimal_actions(row["env_state"])
            if not optimal:   # the planner finds no way (or nothing left to do): nothing to compare
                continue
            counts["judged"] += 1
            part["judged"] += 1
            chance += len(set(optimal)) / len(row["actions"])
            good = label.recommended_action in optimal
            counts["accurate"] += good
            part["accurate"] += good
            counts["same_set"] += sorted(label.optimal_actions or []) == sorted(optimal)
            if not good and scripted:
                # longer: the planner knows a shorter way (it may move objects this reflector only
                # walks around); shorter: the map was too optimistic (unseen walls or objects)
                ours, true = json.loads(label.raw)["distance"], planner.plan(row["env_state"]).distance
                causes["longer" if ours > true else "shorter" if ours < true else "same_length"] += 1
            if not good and len(disagreements) < 5:
                disagreements.append({"episode_id": row["episode_id"], "step": row["step"], "mission": row["mission"],
                                      "label": label.recommended_action, "reflector_optimal": label.optimal_actions,
                                      "planner_optimal": optimal})
    return {
        "env_id": env_id,
        "episodes": len(groups),
        "random_policy_success_rate": round(sum(rows[0]["episode_success"] for rows in groups) / len(groups), 4),
        "steps": counts["steps"],
        "labelled": _rate(counts["labelled"], counts["steps"]),
        "accuracy": _rate(counts["accurate"], counts["judged"]),
        "chance_accuracy": round(chance / counts["judged"], 4) if counts["judged"] else None,
        "same_optimal_set": _rate(counts["same_set"], counts["judged"]),
        "by_view": {key: {"steps": part["steps"], "labelled": _rate(part["labelled"], part["steps"]),
                          "accuracy": _rate(part["accurate"], part["judged"])} for key, part in split.items()},
        **({"pose_errors": counts["pose_errors"], "poses_lost": counts["poses_lost"],
            "disagreements_by_length": causes} if scripted else {}),
        "disagreements": disagreements,
        # what an LLM answered (its first two episodes, as generated): the reason behind its figures
        **({} if scripted else {"answers": [labels[0].raw for labels in reflections[:2] if labels]}),
        "seconds": {"rollout": round(played - started, 1), "reflector": round(labelled_at - played, 1),
                    "reflector_ms_per_step": round(1000 * (labelled_at - played) / max(counts["steps"], 1), 2)},
    }


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--envs", default="babyai/goto,babyai/pickup", help="main tasks (comma-separated)")
    parser.add_argument("--episodes", type=int, default=100, help="episodes per main task (default 100)")
    parser.add_argument("--also", default="babyai/open,babyai/putnext,babyai/pick_up_seq_go_to",
                        help="other tasks, measured on --also-episodes episodes ('' for none)")
    parser.add_argument("--also-episodes", type=int, default=30, help="episodes per other task (default 30)")
    parser.add_argument("--max-episode-steps", type=int, default=64,
                        help="step cap (default 64: goto's and pickup's own; the others' is 128)")
    parser.add_argument("--seed", type=int, default=SEED, help=f"first reset seed (default {SEED}, held out)")
    parser.add_argument("--reflector", default="trajectory", choices=("trajectory", "self", "openai"),
                        help="trajectory (scripted, default), self (HFReflector on --model) or openai, "
                             "the last two with the hindsight prompt")
    parser.add_argument("--model", default="default", help="--reflector self: 'default' (SmolLM2-135M-Instruct), 'tiny' or a folder")
    parser.add_argument("--reflector-model", default=None, help="--reflector openai: the served model's name")
    parser.add_argument("--base-url", default=None, help="--reflector openai: the endpoint (API key from OPENAI_API_KEY)")
    parser.add_argument("--output", default=str(ROOT / "docs" / "benchmarks" / "trajectory_reflector_accuracy.json"))
    args = parser.parse_args(argv)
    if args.episodes < 1 or args.also_episodes < 1 or args.max_episode_steps < 1:
        parser.error("--episodes, --also-episodes and --max-episode-steps must be >= 1")
    started = time.perf_counter()
    try:
        reflector = (BabyAITrajectoryReflector() if args.reflector == "trajectory"
                     else make_llm_reflector(args.reflector, args.model, args.reflector_model, args.base_url))
    except ValueError as error:
        parser.error(str(error))
    results = []
    jobs = [(e, args.episodes, "main") for e in args.envs.split(",") if e.strip()]
    jobs += [(e, args.also_episodes, "other") for e in args.also.split(",") if e.strip()]
    for env_id, n, group in jobs:
        result = {"group": group, **measure(env_id.strip(), n, args.max_episode_steps, args.seed, reflector)}
        results.append(result)
        print(f"{result['env_id']}: {result['steps']} steps of {result['episodes']} episodes; labelled "
              f"{result['labelled']['rate']:.1%}, label optimal {result['accuracy']['rate']:.1%} "
              f"(95 % {result['accuracy']['interval'][0]:.1%}-{result['accuracy']['interval'][1]:.1%}; "
              f"chance {result['chance_accuracy'] or 0:.1%})", flush=True)
    summary = {
        "command": "python benchmarks/signal/trajectory_reflector_accuracy.py" + ("" if argv is None else " " + " ".join(argv)),
        "reflector": repr(reflector) if args.reflector == "trajectory" else
                     {"kind": args.reflector, "model": args.model if args.reflector == "self" else args.reflector_model,
                      "prompt": "HINDSIGHT_TEMPLATE, mode='per_episode', temperature 0"},
        "reference": "BabyAIHindsightReflector().optimal_actions(env_state) (shortest-path planner, true state)",
        "policy": "uniform random (RandomPolicy(seed=0)), 10 environments side by side",
        "first_seed": args.seed,
        "max_episode_steps": args.max_episode_steps,
        "intervals": "95 % Wilson over steps (steps of an episode are correlated: read them as optimistic)",
        "results": results,
        "wall_seconds": round(time.perf_counter() - started, 1),
        "python": platform.python_version(),
        "machine": platform.machine(),
    }
    Path(args.output).parent.mkdir(parents=True, exist_ok=True)
    Path(args.output).write_text(json.dumps(summary, indent=1) + "\n")
    print(f"written to {args.output}")
    return summary


if __name__ == "__main__":
    main(sys.argv[1:] or None)
