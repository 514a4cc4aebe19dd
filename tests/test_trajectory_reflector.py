"""Tests of BabyAITrajectoryReflector (BabyAI feedback from the episode's text alone), of
make_reflector, of the example config that trains with it, and of a tiny run of that config."""

from __future__ import annotations

import json
from pathlib import Path

import datasets
import pytest

from ricol_trl.reflectors import (
    BabaIsAIReflector,
    BabyAIHindsightReflector,
    BabyAITrajectoryReflector,
    KeyDoorHindsightReflector,
    make_reflector,
    reflect_dataset,
)
from ricol_trl.reflectors.trajectory import READ_COLUMNS, dead_reckon, parse_mission, parse_observation
from ricol_trl.rollout import RandomPolicy, RolloutSettings, collect_rollouts
from ricol_trl.trajectories import episodes

from example_runs import run_example_shrunk

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE = ROOT / "examples" / "train_babyai_goto_trajectory.yaml"


def _episode(mission: str, steps: list[tuple[str, str]], final: str, success: bool = False) -> list[dict]:
    """Rows of a hand-written episode: ``steps`` are (observation, action) pairs, ``final`` the
    observation after the last action. Only the columns an LLM reflector reads."""
    rows = []
    for t, (observation, action) in enumerate(steps):
        last = t == len(steps) - 1
        rows.append({
            "episode_id": "hand", "step": t, "mission": mission, "observation": observation,
            "next_observation": steps[t + 1][0] if not last else final, "action": action, "action_played": action,
            "valid_action": True, "reward": 0.9 if (last and success) else 0.0, "terminated": last and success,
            "truncated": last and not success, "episode_success": success,
        })
    return rows


def _real_episodes(env_id: str, n: int = 4, seed: int = 400_000) -> datasets.Dataset:
    return collect_rollouts(RandomPolicy(seed=0), env_id, num_episodes=n, num_envs=n, seed=seed,
                            settings=RolloutSettings(max_episode_steps=40, progress=False))


def _grouped(data: datasets.Dataset) -> list[list[dict]]:
    table = data.to_list()
    return [[table[i] for i in rows] for rows in episodes(data).values()]


# ---------------------------------------------------------------------------------------------
# (a) trajectory only: hidden columns change nothing
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("env_id", ["babyai/goto", "babyai/pickup"])
def test_rows_without_hidden_columns_get_the_same_feedback(env_id):
    data = _real_episodes(env_id)
    reflector = BabyAITrajectoryReflector()
    full = reflect_dataset(data, reflector, progress=False)
    visible = data.select_columns([c for c in READ_COLUMNS if c in data.column_names])
    assert "env_state" not in visible.column_names and "seed" not in visible.column_names
    stripped = reflect_dataset(visible, reflector, progress=False)
    for column in ("feedback", "feedback_raw", "feedback_action", "optimal_actions"):
        assert full[column] == stripped[column], column
    # and an empty env_state (what a run without states records) changes nothing either
    blank = data.map(lambda row: {"env_state": "", "seed": -1})
    assert reflect_dataset(blank, reflector, progress=False)["feedback"] == full["feedback"]

    labelled = [(f[0], a[0], s) for f, a, s in zip(full["feedback"], full["feedback_action"], data["env_state"]) if f[0]]
    assert len(labelled) > len(data) / 2   # most steps of these episodes see the target at some point
    assert all(f.endswith(f"'{a}' is the best action here.") for f, a, _ in labelled)
    # the labels agree with the privileged planner (the benchmark measures how often)
    planner = BabyAIHindsightReflector()
    agree = sum(action in planner.optimal_actions(state) for _, action, state in labelled)
    assert agree >= 0.9 * len(labelled)


def test_the_reflection_of_a_step_depends_only_on_that_step_and_later_ones():
    reflector = BabyAITrajectoryReflector()
    for rows in _grouped(_real_episodes("babyai/goto", n=2))[:2]:
        whole = reflector.label_episode(rows[0]["mission"], rows)
        for t in range(0, len(rows), 7):
            assert reflector.label_episode(rows[0]["mission"], rows[t:])[0] == whole[t]
        # reflect() (views sliced from one list, each episode analysed once) gives the same
        assert reflector.reflect([rows])[0] == whole


def test_dead_reckoning_follows_the_true_pose():
    for env_id in ("babyai/goto", "babyai/open"):
        for rows in _grouped(_real_episodes(env_id, n=2)):
            states = [json.loads(r["env_state"]) for r in rows]
            x0, y0 = states[0]["agent_pos"]
            turns = (3 - states[0]["agent_dir"]) % 4
            for pose, state in zip(dead_reckon(rows), states):
                x, y = state["agent_pos"][0] - x0, state["agent_pos"][1] - y0
                for _ in range(turns):
                    x, y = -y, x
                assert pose == (x, y, ("east", "south", "west", "north")[(state["agent_dir"] + turns) % 4])


# ---------------------------------------------------------------------------------------------
# (b) hand-written episodes
# ---------------------------------------------------------------------------------------------

# The agent stands 2 cells north of a red ball, facing north (away from it); it drops nothing,
# turns right and sees the ball 2 steps to its right, turns back, then walks north, never seeing
# the ball again.
FACING_NORTH = "a wall 4 steps forward\na wall 3 steps left"
BALL_RIGHT = "a wall 4 steps forward\na red ball 2 steps right"
HINDSIGHT = [(FACING_NORTH, "drop"), (FACING_NORTH, "turn right"), (BALL_RIGHT, "turn left"), (FACING_NORTH, "go forward")]
HINDSIGHT_FINAL = "a wall 3 steps forward\na wall 3 steps left"


def test_a_step_before_the_target_came_into_view_is_labelled_from_the_later_sighting():
    rows = _episode("go to the red ball", HINDSIGHT, HINDSIGHT_FINAL)
    assert parse_observation(FACING_NORTH).objects == ()   # steps 0 and 1 do not see the ball
    first, second, third, fourth = BabyAITrajectoryReflector().reflect([rows])[0]
    # the ball is 2 cells behind: turn either way twice, then step forward (3 actions); the action
    # taken is not optimal, so the label is the first optimal one in BabyAIHindsightReflector's
    # preference order
    assert first.optimal_actions == ["turn left", "turn right"] and json.loads(first.raw)["distance"] == 3
    assert first.recommended_action == "turn left" and first.feedback == "'turn left' is the best action here."
    # the same state, and the action taken is optimal: it is the label
    assert second.optimal_actions == ["turn left", "turn right"] and second.recommended_action == "turn right"
    assert second.feedback == "'turn right' is the best action here."
    # seeing the ball 2 steps right: only "turn right" starts a shortest way (2 actions)
    assert third.optimal_actions == ["turn right"] and third.recommended_action == "turn right"
    assert json.loads(third.raw)["distance"] == 2
    # step 3 and later never see the ball (it was seen before, which hindsight from step 3 does
    # not include): no feedback, not a guess
    assert fourth.feedback is None and fourth.recommended_action is None and fourth.optimal_actions is None
    assert "not seen" in json.loads(fourth.raw)["reason"]


def test_unseen_search_says_turn_left_where_the_steps_own_view_shows_no_target():
    rows = _episode("go to the red ball", HINDSIGHT, HINDSIGHT_FINAL)
    hindsight = BabyAITrajectoryReflector().reflect([rows])[0]
    searching = make_reflector("trajectory", "babyai/goto", unseen="search").reflect([rows])[0]
    for t, (plain, search) in enumerate(zip(hindsight, searching)):
        if parse_observation(rows[t]["observation"]).objects:   # the ball in view: the same label
            assert (search.recommended_action, search.feedback) == (plain.recommended_action, plain.feedback)
        else:   # out of this step's view: the observation decides, not the later sighting
            assert search.recommended_action == "turn left" and search.optimal_actions == ["turn left"]
            assert search.feedback == "'turn left' is the best action here."
    # step 1 turned right toward the ball seen later: hindsight labels that, search does not
    assert hindsight[1].recommended_action == "turn right" and searching[1].recommended_action == "turn left"
    # step 3 never sees the ball from then on: no feedback with hindsight, the search rule with search
    assert hindsight[3].feedback is None and searching[3].recommended_action == "turn left"
    assert BabyAITrajectoryReflector(unseen="search").fingerprint() != BabyAITrajectoryReflector().fingerprint()


# "open the door" with a locked red door and its key. key_first: the key 2 cells north of the
# agent (facing north), the door 4 cells east, in view once the agent turns right. door_first: the
# agent faces the door 4 cells east, the key 2 cells behind it, in view once it turns right
# (facing south, the key 2 steps right).
KEY_NORTH = "a red key 2 steps forward\na wall 3 steps left"
DOOR_EAST = "a locked red door 4 steps forward\na red key 2 steps left"
DOOR_AHEAD = "a locked red door 4 steps forward"
KEY_RIGHT = "a red key 2 steps right"


def test_unseen_search_looks_for_the_key_of_a_locked_door_first():
    search = make_reflector("trajectory", "babyai/open", unseen="search")
    key_first = _episode("open the door", [(KEY_NORTH, "turn right")], DOOR_EAST)
    door_first = _episode("open the door", [(DOOR_AHEAD, "turn right")], KEY_RIGHT)
    # the key in view, not the door (which the next view shows locked): the search plans from the
    # map -- forward to the key first -- instead of turning to look for the door
    (step,) = search.reflect([key_first])[0]
    assert step.optimal_actions == ["go forward"] and step.recommended_action == "go forward"
    assert [step] == BabyAITrajectoryReflector().reflect([key_first])[0]
    # the locked door in view, not its key: the key is what to look for, so "turn left" ...
    (step,) = search.reflect([door_first])[0]
    assert step.recommended_action == "turn left" and step.optimal_actions == ["turn left"]
    assert "out of this step's view" in json.loads(step.raw)["reason"]
    # ... where hindsight turns toward where the key was seen (either way: the one taken)
    (later,) = BabyAITrajectoryReflector().reflect([door_first])[0]
    assert later.optimal_actions == ["turn left", "turn right"] and later.recommended_action == "turn right"
    # with the key in hand the door is the object that counts: in view, so the search plans
    carrying = [dict(row, observation="You carry a red key\n" + row["observation"],
                     next_observation="You carry a red key\n" + row["next_observation"]) for row in door_first]
    (step,) = search.reflect([carrying])[0]
    assert step.optimal_actions == ["go forward"] and json.loads(step.raw)["distance"] == 4   # 3 moves, toggle


def test_a_blocked_forward_does_not_advance_the_pose():
    # facing a wall 1 step ahead, "go forward" bumps; then a right turn shows the ball 2 steps right
    blocked = "a wall 1 step forward\na wall 3 steps left"
    rows = _episode("go to the red ball", [(blocked, "go forward"), (blocked, "turn right")],
                    "a wall 4 steps forward\na wall 1 step left\na red ball 2 steps right")
    assert dead_reckon(rows) == [(0, 0, "north"), (0, 0, "north"), (0, 0, "east")]
    first, second = BabyAITrajectoryReflector().reflect([rows])[0]
    assert json.loads(first.raw)["distance"] == 3 and first.recommended_action == "turn left"
    assert second.recommended_action == "turn right" and second.optimal_actions == ["turn left", "turn right"]
    # an object ahead blocks too (pick-up: bump into the ball, then take it)
    ahead = "a wall 2 steps left\na red ball 1 step forward"
    rows = _episode("pick up the red ball", [(ahead, "go forward"), (ahead, "pick up")],
                    "You carry a red ball\na wall 2 steps left\na wall 5 steps forward", success=True)
    assert dead_reckon(rows) == [(0, 0, "north")] * 3
    bump, take = BabyAITrajectoryReflector().reflect([rows])[0]
    assert bump.feedback == take.feedback == "'pick up' is the best action here."
    # while a free cell ahead does move the agent
    rows = _episode("go to the red ball", [("a wall 3 steps forward", "go forward")], "a wall 2 steps forward")
    assert dead_reckon(rows) == [(0, 0, "north"), (0, -1, "north")]


def test_a_contradicted_move_loses_the_pose_and_no_guess_is_made():
    # the cell ahead was free, yet nothing changed after "go forward": the pose is lost, so the
    # ball seen afterwards cannot be placed relative to step 0
    rows = _episode("go to the red ball", [("a wall 3 steps forward", "go forward"), ("a wall 3 steps forward", "turn right")],
                    "a wall 3 steps forward\na red ball 2 steps right")
    assert dead_reckon(rows) == [(0, 0, "north"), None, None]
    first, second = BabyAITrajectoryReflector().reflect([rows])[0]
    assert first.feedback is None and first.recommended_action is None
    assert second.recommended_action == "turn right"   # from step 1 on the frame is sound again


def test_steps_it_cannot_judge_get_no_feedback():
    # the blue key is never seen (only a red ball is)
    rows = _episode("go to the blue key", HINDSIGHT, HINDSIGHT_FINAL)
    reflections = BabyAITrajectoryReflector().reflect([rows])[0]
    assert all(r.feedback is None and r.optimal_actions is None for r in reflections)
    assert all("the blue key" in json.loads(r.raw)["reason"] for r in reflections)
    # a mission it does not read
    rows = _episode("reach the flag", HINDSIGHT, HINDSIGHT_FINAL)
    assert all(r.feedback is None for r in BabyAITrajectoryReflector().reflect([rows])[0])
    # in a dataset: "" and no optimal actions, hence zero advantage
    data = datasets.Dataset.from_list(_episode("go to the blue key", HINDSIGHT, HINDSIGHT_FINAL))
    out = reflect_dataset(data, BabyAITrajectoryReflector(), progress=False)
    assert out["feedback"] == [[""]] * 4 and out["optimal_actions"] == [[]] * 4 and out["reflector_errors"] == [0] * 4


def test_an_invalid_answer_is_named_as_the_expert_does():
    rows = _episode("go to the red ball", HINDSIGHT, HINDSIGHT_FINAL)
    rows[1].update(action="fly away", valid_action=False)   # and the environment played "turn right"
    second = BabyAITrajectoryReflector().reflect([rows])[0][1]
    assert second.feedback == "Your answer 'fly away' was not a valid action, so 'turn right' was played. 'turn right' is the best action here."


def test_observations_and_missions_are_read_as_the_environment_writes_them():
    view = parse_observation("You carry a blue key\na wall 2 steps forward\na wall 1 step right\n"
                             "a locked yellow door 2 steps left and 1 step forward\na red ball 3 steps left")
    assert view.carrying == ("blue", "key")
    assert sorted(view.walls) == [("forward", 2), ("right", 1)]
    assert [(f, r, t.kind, t.color, t.state) for f, r, t in view.objects] == [(1, -2, "door", "yellow", "locked"), (0, -3, "ball", "red", "")]
    assert parse_observation("Your previous output 'x' is not a valid action, so 'go forward' was played instead.\n"
                             "a wall 1 step forward").front().kind == "wall"
    assert [s.role for s in parse_mission("pick up the red ball, then go to a blue key").stages] == ["pickup", "goto"]
    after = parse_mission("go to the blue key after you pick up the red ball").stages
    assert [(s.role, s.desc.color) for s in after] == [("pickup", "red"), ("goto", "blue")]
    assert parse_mission("put the red ball next to the grey box").stages[0].fixed.kind == "box"
    assert parse_mission("open the door").stages[0].desc.color is None
    assert parse_mission("open the red ball") is None and parse_mission("dance") is None


def test_noise_on_top_names_a_wrong_action_in_the_reflectors_own_words():
    from ricol_trl.reflectors import NoisyReflector

    grouped = _grouped(_real_episodes("babyai/goto"))
    clean = [r for per in BabyAITrajectoryReflector().reflect(grouped) for r in per]
    noisy = [r for per in NoisyReflector(BabyAITrajectoryReflector(), accuracy=0.0, seed=2).reflect(grouped) for r in per]
    judged = [(c, n) for c, n in zip(clean, noisy) if c.feedback]
    assert judged
    for c, n in judged:   # every judged step flipped to an action the search did not find optimal
        assert n.flipped and n.recommended_action not in c.optimal_actions
        assert n.feedback == f"'{n.recommended_action}' is the best action here."
    assert all(n.feedback is None for c, n in zip(clean, noisy) if not c.feedback)   # nothing to flip


@pytest.mark.parametrize(("env_id", "share"), [
    ("babyai/open", 0.95),
    # the planner also moves the object to put the other one next to, which these episodes reward
    # often (docs/reflectors.md measures the gap on more episodes)
    ("babyai/putnext", 0.7),
])
def test_other_tasks_get_labels_that_mostly_agree_with_the_planner(env_id, share):
    planner = BabyAIHindsightReflector()
    data = _real_episodes(env_id, n=2)
    out = reflect_dataset(data.select_columns([c for c in READ_COLUMNS if c in data.column_names]),
                          BabyAITrajectoryReflector(), progress=False)
    labelled = [(a[0], s) for a, s in zip(out["feedback_action"], data["env_state"]) if a[0]]
    assert labelled
    assert sum(a in planner.optimal_actions(s) for a, s in labelled) >= share * len(labelled)


# ---------------------------------------------------------------------------------------------
# (c) the factory and the example config
# ---------------------------------------------------------------------------------------------


def test_make_reflector_names_the_right_classes():
    assert type(make_reflector("trajectory", "babyai/goto")) is BabyAITrajectoryReflector
    assert type(make_reflector("trajectory", "babyai/pickup", style="action", unseen=None)) is BabyAITrajectoryReflector
    assert type(make_reflector("expert", "babyai/goto")) is BabyAIHindsightReflector
    assert type(make_reflector("expert", "keydoor")) is KeyDoorHindsightReflector
    assert type(make_reflector("expert", "babaisai/goto_win")) is BabaIsAIReflector
    expert = make_reflector("expert", "babyai/open", style="action", unseen="search")
    assert (expert.style, expert.unseen) == ("action", "search")
    assert make_reflector("trajectory", "babyai/goto", max_states=10).max_states == 10

    from ricol_trl.cli import expert_reflector   # its callers (benchmarks, tests) keep working

    assert type(expert_reflector("babyai/goto", "action", "search")) is BabyAIHindsightReflector
    assert expert_reflector("keydoor", "brief").style == "brief"


@pytest.mark.parametrize(("name", "env_id", "options", "message"), [
    ("oracle", "babyai/goto", {}, "unknown reflector 'oracle'"),
    ("trajectory", "keydoor", {}, "BabyAI-Text episodes only"),
    ("trajectory", "babaisai/goto_win", {}, "BabyAI-Text episodes only"),
    ("trajectory", "babyai/goto", {"style": "brief"}, "single phrasing"),
    ("trajectory", "babyai/goto", {"unseen": "plan"}, "unseen must be one of"),
    ("trajectory", "babyai/goto", {"colour": "red"}, "unexpected keyword"),
    ("expert", "minihack/room", {}, "no scripted expert"),
    ("expert", "babaisai/goto_win", {"style": "brief"}, "single phrasing"),
    ("expert", "keydoor", {"unseen": "search"}, "BabyAI.s reflectors only"),
    ("expert", "babyai/goto", {"style": "shouting"}, "style must be one of"),
])
def test_make_reflector_refuses_what_does_not_apply(name, env_id, options, message):
    with pytest.raises(ValueError, match=message):
        make_reflector(name, env_id, **options)


def test_the_example_config_parses_and_names_the_trajectory_reflector():
    from ricol_trl.cli import train_config_values

    values = train_config_values(EXAMPLE)   # inherit resolved: the main job's options, then this file's
    assert values["reflector"] == "trajectory" and values["env"] == "babyai/goto"
    assert values["reflector_style"] is None and values["reflector_unseen"] is None   # the reflector's defaults
    # the same job as the main one otherwise
    main_job = train_config_values(ROOT / "examples" / "train_babyai_goto.yaml")
    changed = {k for k in set(values) | set(main_job) if values.get(k) != main_job.get(k)}
    assert changed == {"reflector", "reflector_style", "reflector_unseen", "output_dir"}


# ---------------------------------------------------------------------------------------------
# (d) the example config runs end to end (tiny model, shrunk sizes)
# ---------------------------------------------------------------------------------------------


def test_the_trajectory_example_config_runs_as_written(tmp_path, capsys):
    # every option of the example is accepted; only the model and the sizes are shrunk here (the
    # held-out agreement is then measured against this reflector's own labels)
    run_example_shrunk(EXAMPLE, tmp_path / "run", capsys, max_episode_steps=6)
    rows = datasets.load_from_disk(str(tmp_path / "run" / "trajectories" / "iteration-0000" / "rows"))
    feedback = [f[0] for f in rows["feedback"]]
    assert any(feedback) and all(f == "" or f.endswith("is the best action here.") for f in feedback)
    # what the reflector said is what it says on the same rows stripped of the hidden columns
    again = reflect_dataset(rows.select_columns([c for c in READ_COLUMNS if c in rows.column_names]),
                            BabyAITrajectoryReflector(), progress=False)
    assert [f[0] for f in again["feedback"]] == feedback


def test_the_command_line_refuses_the_trajectory_reflector_outside_babyai(tmp_path, capsys):
    from ricol_trl.cli import main

    assert main(["train", "--model", "tiny", "--env", "babyai/goto,keydoor", "--reflector", "trajectory",
                 "--output_dir", str(tmp_path / "run"), "--use_cpu", "true"]) == 1
    assert "BabyAI-Text episodes only" in capsys.readouterr().err


def test_unseen_advance_goes_forward_where_the_cell_ahead_is_free_and_turns_where_it_is_blocked():
    free = "a wall 3 steps forward\na wall 1 step left"
    blocked = "a wall 1 step forward\na wall 2 steps right"
    rows = _episode("go to the red ball", [(free, "turn left"), (free, "turn left"), (blocked, "turn right")],
                    "a wall 4 steps forward\na red ball 2 steps right")
    advance = make_reflector("trajectory", "babyai/goto", unseen="advance")
    labels = advance.reflect([rows])[0]
    # out of view and free ahead: "go forward", also where the agent turned (spinning in place is
    # not labelled with another turn); blocked ahead: the search's "turn left"
    assert [r.recommended_action for r in labels] == ["go forward", "go forward", "turn left"]
    assert [r.optimal_actions for r in labels] == [["go forward"], ["go forward"], ["turn left"]]
    assert labels[0].feedback == "'go forward' is the best action here."
    searching = make_reflector("trajectory", "babyai/goto", unseen="search").reflect([rows])[0]
    assert [r.recommended_action for r in searching] == ["turn left"] * 3
    # the target in view: planned as with the other rules
    seen = _episode("go to the red ball", [("a red ball 2 steps forward", "go forward")], "a red ball 1 step forward")
    assert advance.reflect([seen])[0] == BabyAITrajectoryReflector().reflect([seen])[0]
    assert len({BabyAITrajectoryReflector(unseen=u).fingerprint() for u in BabyAITrajectoryReflector.UNSEEN}) == 3
