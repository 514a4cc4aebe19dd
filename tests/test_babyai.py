"""Tests for ricol_trl.envs.babyai: BALROG's observation text, the five tasks, the registry."""

from __future__ import annotations

import json
import re

import gymnasium
import numpy as np
import pytest
from minigrid.core.constants import COLOR_TO_IDX, OBJECT_TO_IDX, STATE_TO_IDX
from minigrid.core.world_object import Ball
from minigrid.envs.babyai.core.verifier import pos_next_to
from minigrid.utils.baby_ai_bot import BabyAIBot

import ricol_trl.envs as envs
from ricol_trl.envs import is_text_env, make_env
from ricol_trl.envs.babyai import (
    ACTIONS,
    ENV_IDS,
    HELD_OUT_SUBSTRINGS,
    MAX_STEPS,
    BabyAITextEnv,
    describe,
    is_held_out,
    make,
)
from ricol_trl.envs.base import invalid_action_notice

# ------------------------------------------------------------------------------------------
# describe() on hand-built views
# ------------------------------------------------------------------------------------------


def view(fill: str = "empty") -> np.ndarray:
    """A 7x7x3 egocentric view filled with unseen or empty cells (agent cell empty)."""
    image = np.zeros((7, 7, 3), dtype=np.uint8)
    image[:, :, 0] = OBJECT_TO_IDX[fill]
    image[3, 6] = (OBJECT_TO_IDX["empty"], 0, 0)
    return image


def put(image, x, y, kind, color="grey", state=None):
    code = STATE_TO_IDX[state] if state else 0
    image[x, y] = (OBJECT_TO_IDX[kind], COLOR_TO_IDX[color], code)
    return image


def test_empty_and_unseen_views_describe_nothing():
    assert describe(view("empty")) == ""
    assert describe(view("unseen")) == ""


def test_wall_forward_distances():
    assert describe(put(view(), 3, 5, "wall")) == "a wall 1 step forward"
    assert describe(put(view(), 3, 3, "wall")) == "a wall 3 steps forward"
    assert describe(put(view(), 3, 0, "wall")) == "a wall 6 steps forward"


def test_wall_left_and_right_distances():
    assert describe(put(view(), 2, 6, "wall")) == "a wall 1 step left"
    assert describe(put(view(), 0, 6, "wall")) == "a wall 3 steps left"
    assert describe(put(view(), 4, 6, "wall")) == "a wall 1 step right"
    assert describe(put(view(), 5, 6, "wall")) == "a wall 2 steps right"


def test_wall_scans_in_order_forward_left_right_and_first_wall_only():
    image = view()
    for x in range(7):
        put(image, x, 6, "wall") if x != 3 else None
        put(image, x, 1, "wall")
    put(image, 3, 0, "wall")
    image[3, 6] = (OBJECT_TO_IDX["empty"], 0, 0)
    assert describe(image) == "a wall 5 steps forward\na wall 1 step left\na wall 1 step right"


def test_wall_scan_skips_unseen_and_empty_cells():
    image = view("unseen")
    image[3, 4] = (OBJECT_TO_IDX["empty"], 0, 0)
    put(image, 3, 2, "wall")
    image[1, 6] = (OBJECT_TO_IDX["empty"], 0, 0)
    put(image, 0, 6, "wall")
    assert describe(image) == "a wall 4 steps forward\na wall 3 steps left"


def test_wall_scan_stopped_by_an_object():
    image = put(put(view(), 3, 4, "ball", "red"), 3, 1, "wall")
    assert describe(image) == "a red ball 2 steps forward"
    image = put(put(view(), 1, 6, "key", "blue"), 0, 6, "wall")
    assert describe(image) == "a blue key 2 steps left"
    image = put(put(view(), 5, 6, "box", "purple"), 6, 6, "wall")
    assert describe(image) == "a purple box 2 steps right"


def test_open_door_ends_a_scan_silently():
    image = put(put(view(), 3, 3, "door", "green", "open"), 3, 0, "wall")
    assert describe(image) == "a open green door 3 steps forward"


def test_door_states():
    assert describe(put(view(), 3, 4, "door", "red", "open")) == "a open red door 2 steps forward"
    assert describe(put(view(), 2, 6, "door", "blue", "closed")) == "a closed blue door 1 step left"
    text = describe(put(view(), 5, 0, "door", "yellow", "locked"))
    assert text == "a locked yellow door 2 steps right and 6 steps forward"


def test_straight_sideways_and_diagonal_objects_step_vs_steps():
    assert describe(put(view(), 3, 5, "key", "red")) == "a red key 1 step forward"
    assert describe(put(view(), 3, 2, "key", "red")) == "a red key 4 steps forward"
    assert describe(put(view(), 4, 6, "ball", "green")) == "a green ball 1 step right"
    assert describe(put(view(), 0, 6, "ball", "green")) == "a green ball 3 steps left"
    assert describe(put(view(), 2, 5, "box", "grey")) == "a grey box 1 step left and 1 step forward"
    assert describe(put(view(), 6, 0, "box", "grey")) == "a grey box 3 steps right and 6 steps forward"
    assert describe(put(view(), 1, 5, "box", "grey")) == "a grey box 2 steps left and 1 step forward"
    assert describe(put(view(), 4, 3, "box", "grey")) == "a grey box 1 step right and 3 steps forward"


def test_objects_ordered_by_x_then_y():
    image = view()
    put(image, 5, 2, "ball", "blue")
    put(image, 1, 4, "key", "red")
    put(image, 1, 0, "box", "green")
    put(image, 3, 2, "ball", "purple")
    put(image, 3, 5, "key", "yellow")
    assert describe(image).split("\n") == [
        "a green box 2 steps left and 6 steps forward",
        "a red key 2 steps left and 2 steps forward",
        "a purple ball 4 steps forward",
        "a yellow key 1 step forward",
        "a blue ball 2 steps right and 4 steps forward",
    ]


def test_walls_outside_the_scans_are_not_described():
    image = view()
    for x in range(7):
        put(image, x, 0, "wall")
    put(image, 0, 3, "wall")
    put(image, 6, 2, "wall")
    assert describe(image) == "a wall 6 steps forward"


def test_carried_object_read_from_agent_cell_and_never_described_as_seen():
    image = put(view(), 3, 6, "key", "red")
    assert describe(image) == "You carry a red key"
    image = put(put(view(), 3, 6, "ball", "green"), 3, 4, "wall")
    assert describe(image) == "You carry a green ball\na wall 2 steps forward"


def test_carried_object_given_explicitly():
    assert describe(view(), carrying=("box", "yellow")) == "You carry a yellow box"
    image = put(view(), 3, 6, "box", "yellow")
    assert describe(image, carrying=("box", "yellow")) == "You carry a yellow box"
    assert describe(image, carrying=Ball("purple")) == "You carry a purple ball"


def test_full_view_line_order():
    image = view("unseen")
    for y in range(7):
        image[3, y] = (OBJECT_TO_IDX["empty"], 0, 0)
    put(image, 3, 1, "wall")
    put(image, 1, 6, "wall")
    put(image, 2, 6, "empty")
    put(image, 6, 6, "wall")
    put(image, 0, 2, "door", "purple", "locked")
    put(image, 4, 4, "ball", "red")
    put(image, 3, 6, "key", "blue")
    assert describe(image) == (
        "You carry a blue key\n"
        "a wall 5 steps forward\n"
        "a wall 2 steps left\n"
        "a wall 3 steps right\n"
        "a locked purple door 3 steps left and 4 steps forward\n"
        "a red ball 1 step right and 2 steps forward"
    )


def test_describe_rejects_bad_shapes():
    with pytest.raises(ValueError, match=re.escape("expected an (n, n, 3) egocentric image, got shape (7, 7)")):
        describe(np.zeros((7, 7)))


# ------------------------------------------------------------------------------------------
# The environments
# ------------------------------------------------------------------------------------------


def play_bot(env: BabyAITextEnv, seed: int):
    """Reset and play minigrid's BabyAI bot to the end; return (steps, last step's results)."""
    env.reset(seed=seed)
    bot = BabyAIBot(env.minigrid_env)
    history = []
    while True:
        action = ACTIONS[int(bot.replan())]
        result = env.step(action)
        history.append((action, *result))
        if result[2] or result[3]:
            return history


def test_actions_and_descriptions():
    env = make("goto")
    assert env.actions == ["turn left", "turn right", "go forward", "pick up", "drop", "toggle"]
    assert len(env.action_descriptions) == 6 and all(d.strip() for d in env.action_descriptions)
    assert env.fallback_action == "go forward"
    assert is_text_env(env)
    assert {t: make(t).max_steps for t in ENV_IDS} == MAX_STEPS
    assert MAX_STEPS == {"goto": 64, "pickup": 64, "open": 128, "putnext": 128, "pick_up_seq_go_to": 128}


def test_describe_matches_real_observations():
    env = make("pickup")
    text, info = env.reset(seed=3)
    level = env.minigrid_env
    assert text == describe(level.gen_obs()["image"])
    assert "You carry" not in text
    for line in text.split("\n"):
        assert line.startswith("a ")
    # the bot's run: every observation is describe() of the current view, carrying included
    history = play_bot(env, seed=3)
    assert history[-1][0] == "pick up"
    last_text = history[-1][1]
    carried = level.carrying
    assert last_text.split("\n")[0] == f"You carry a {carried.color} {carried.type}"
    assert last_text == describe(level.gen_obs()["image"])


@pytest.mark.parametrize("task", ENV_IDS)
def test_bot_solves_each_task_with_the_documented_reward(task):
    env = make(task)
    for seed in (0, 3):
        history = play_bot(env, seed)
        action, text, reward, terminated, truncated, info = history[-1]
        steps = len(history)
        assert terminated and info["success"] and info["step"] == steps
        assert reward == pytest.approx(1 - 0.9 * steps / MAX_STEPS[task])
        for _, _, r, term, trunc, inf in history[:-1]:
            assert r == 0 and not term and not trunc and not inf["success"]
        state = info["state"]
        targets = state["targets"]
        assert all(t["completed"] for t in targets)
        level = env.minigrid_env
        front = list(level.front_pos)
        if task == "goto":
            assert front in targets[0]["positions"]
        elif task == "pickup":
            assert action == "pick up" and targets[0]["carried"]
            assert state["carrying"][0] == targets[0]["type"]
        elif task == "open":
            assert action == "toggle"
            door = level.grid.get(*front)
            assert door.type == "door" and door.is_open
            assert front in targets[0]["positions"]
        elif task == "putnext":
            assert action == "drop"
            move, fixed = targets
            assert [t["role"] for t in targets] == ["move", "next_to"]
            assert front in move["positions"]
            assert any(pos_next_to(front, p) for p in fixed["positions"])
        else:
            assert [t["role"] for t in targets] == ["pickup", "goto"]
            assert front in targets[1]["positions"]  # (the bot may drop the key on its way)
            assert any(a == "pick up" for a, *_ in history)


def test_seq_same_description_follows_minigrid_verifier():
    # "go to a yellow key after you pick up a yellow key" (two yellow keys): minigrid's GoToInstr
    # checks the objects' positions at reset, so facing the cell of the key just picked up counts.
    env = make("pick_up_seq_go_to")
    history = play_bot(env, seed=1)
    assert env.mission == "go to a yellow key after you pick up a yellow key"
    assert history[-1][0] == "pick up" and history[-1][5]["success"]


def test_pickup_is_not_won_by_facing_the_target():
    env = make("pickup")
    history = play_bot(env, seed=5)
    # the step before the final pick up faced the target already and did not end the episode
    assert history[-1][0] == "pick up" and len(history) >= 2
    assert not history[-2][3] and not history[-2][5]["success"]


def test_pick_up_seq_go_to_needs_the_pick_up_first():
    env = make("pick_up_seq_go_to")
    env.reset(seed=0)
    assert env.mission == "pick up the green key, then go to the yellow key"
    targets = env.state()["targets"]
    assert [t["role"] for t in targets] == ["pickup", "goto"]
    # walk to face the yellow key without picking up the green key: no success
    level = env.minigrid_env
    goal = targets[1]["positions"][0]
    for _ in range(40):
        if list(level.front_pos) == goal:
            break
        bot_action = _greedy_face(level, goal)
        _, reward, terminated, _, info = env.step(bot_action)
        assert not terminated and reward == 0
    assert list(level.front_pos) == goal and not info["success"]
    assert not env.state()["targets"][0]["completed"]


def _greedy_face(level, goal):
    """One action of a simple planner that walks in front of ``goal`` in an empty room."""
    from collections import deque

    start = (tuple(level.agent_pos), level.agent_dir)
    dirs = [(1, 0), (0, 1), (-1, 0), (0, -1)]
    parents = {start: None}
    queue = deque([start])
    while queue:
        pos, d = queue.popleft()
        if (pos[0] + dirs[d][0], pos[1] + dirs[d][1]) == tuple(goal):
            node = (pos, d)
            while parents[node] is not None and parents[node][0] != start:
                node = parents[node][0]
            return parents[node][1]
        for action, nxt in (
            ("turn left", (pos, (d - 1) % 4)),
            ("turn right", (pos, (d + 1) % 4)),
            ("go forward", ((pos[0] + dirs[d][0], pos[1] + dirs[d][1]), d)),
        ):
            cell = level.grid.get(*nxt[0])
            if nxt not in parents and (cell is None or cell.can_overlap()):
                parents[nxt] = ((pos, d), action)
                queue.append(nxt)
    raise AssertionError("goal unreachable")


def test_truncation_at_max_steps_gives_zero_reward():
    env = make_env("babyai/goto")   # OrderEnforcing: a step after the end raises
    env.reset(seed=2)
    for step in range(1, 65):
        text, reward, terminated, truncated, info = env.step("turn left")
        assert reward == 0 and not terminated and not info["success"]
        assert truncated == (step == 64)
        assert info["step"] == step
    with pytest.raises(RuntimeError, match=re.escape("the episode is over; call reset()")):
        env.step("turn left")


def test_invalid_action_plays_go_forward_with_a_notice():
    env, twin = make("goto"), make("goto")
    env.reset(seed=4)
    twin.reset(seed=4)
    text, reward, terminated, truncated, info = env.step("dance a jig")
    twin_text, *_, twin_info = twin.step("go forward")
    assert info["valid_action"] is False and info["action_played"] == "go forward"
    notice = invalid_action_notice("dance a jig", "go forward")
    assert text == notice + "\n" + twin_text
    assert info["state"] == twin_info["state"]
    assert twin_info["valid_action"] is True
    # the notice is only for the next observation
    text, *_, info = env.step("turn left")
    assert info["valid_action"] and not text.startswith("Your previous output")
    # chatty but parseable text is valid
    _, _, _, _, info = env.step("I will turn right.")
    assert info["valid_action"] and info["action_played"] == "turn right"


def test_info_contents_are_json_serialisable():
    env = make("open")
    text, info = env.reset(seed=7)
    assert info["action_played"] is None and info["valid_action"] and not info["success"]
    assert info["step"] == 0
    json.dumps(info)
    state = info["state"]
    level = env.minigrid_env
    assert state["agent_pos"] == list(level.agent_pos) and state["agent_dir"] == level.agent_dir
    assert state["carrying"] is None and state["mission"] == env.mission
    assert (state["width"], state["height"]) == (15, 8)
    assert np.array_equal(np.array(state["grid"]), level.grid.encode())
    doors = [o for o in state["objects"] if o["type"] == "door"]
    assert len(doors) == 1 and doors[0]["state"] == "locked"
    keys = [o for o in state["objects"] if o["type"] == "key"]
    assert keys and keys[0]["color"] == doors[0]["color"]
    (target,) = state["targets"]
    assert target["role"] == "open" and target["positions"] == [doors[0]["pos"]]
    _, _, _, _, info = env.step("toggle")
    assert {"state", "action_played", "valid_action", "success", "step"} <= set(info)
    json.dumps(info)


def test_seeding_is_reproducible():
    for task in ENV_IDS:
        a, b = make(task), make(task)
        first = a.reset(seed=11)
        assert b.reset(seed=11) == first and a.mission == b.mission
        a.reset(seed=12)
        assert a.reset(seed=11) == first
    env = make("putnext")
    missions = {env.reset(seed=s) and env.mission for s in range(6)}
    assert len(missions) > 1


def test_held_out_missions():
    assert HELD_OUT_SUBSTRINGS == ("yellow box", "red key", "red door", "green ball", "grey door")
    for task in ENV_IDS:
        excluded, only = make(task), make(task, held_out="only")
        for seed in range(8):
            excluded.reset(seed=seed)
            assert not is_held_out(excluded.mission), excluded.mission
            only.reset(seed=seed)
            assert is_held_out(only.mission), only.mission
    allowed = make("goto", held_out="allow")
    seen = {is_held_out(allowed.reset(seed=s) and allowed.mission) for s in range(60)}
    assert seen == {True, False}
    opened = make("open", held_out="only")
    opened.reset(seed=0)
    assert opened.mission in ("open the red door", "open the grey door")
    with pytest.raises(ValueError, match="held_out must be one of .*, got 'sometimes'"):
        make("goto", held_out="sometimes")


def test_reset_prints_nothing(capsys):
    for task in ENV_IDS:
        env = make(task, held_out="only", num_dists=2)  # many rejected samples
        for seed in range(3):
            env.reset(seed=seed)
            env.step("go forward")
    assert capsys.readouterr().out == ""


def test_instruction_generic_prefix_and_mission_last():
    env = make("goto")
    env.reset(seed=0)
    first_mission, first = env.mission, env.instruction
    env.reset(seed=1)
    assert env.mission != first_mission
    assert first.endswith(f"Your goal: {first_mission}")
    assert env.instruction.endswith(f"Your goal: {env.mission}")
    prefix = first[: -len(first_mission)]
    assert env.instruction.startswith(prefix)
    for action, description in zip(env.actions, env.action_descriptions):
        assert f"- {action}: {description}" in first


def test_registry_and_unknown_ids(monkeypatch):
    env = make_env("babyai/goto")
    assert isinstance(env.unwrapped, BabyAITextEnv) and env.env_id == "babyai/goto"
    assert make_env("babyai/putnext", num_dists=2).env_id == "babyai/putnext"
    monkeypatch.setattr(envs, "_FAMILIES", {"babyai": ".babyai"})  # other families may be absent
    with pytest.raises(ValueError, match="babyai/goto"):
        make_env("babyai/gotoo")
    with pytest.raises(ValueError, match="unknown BabyAI task 'fly'"):
        make("fly")


def test_gymnasium_make():
    env = gymnasium.make("ricol_trl/BabyAI-Text-goto-v0")
    observation, info = env.reset(seed=5)
    reference = make("goto")
    assert observation == reference.reset(seed=5)[0]
    assert info["mission"] == reference.mission and info["instruction"] == reference.instruction
    assert env.action_space.n == 6
    observation, reward, terminated, truncated, info = env.step(2)
    assert info["action_played"] == "go forward"
    for task in ENV_IDS:
        assert f"ricol_trl/BabyAI-Text-{task}-v0" in gymnasium.registry
    env.close()
