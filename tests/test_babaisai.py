"""Tests for the BabaIsAI environment (engine, levels, BALROG text, env, expert, renderer)."""

from __future__ import annotations

import json

import gymnasium
import numpy as np
import pytest

from ricol_trl.envs import TextEnv, is_text_env, list_envs, make_env
from ricol_trl.envs.base import invalid_action_notice
from ricol_trl.envs.babaisai import (
    ENV_IDS,
    GYM_IDS,
    BabaIsAIEnv,
    BabaIsAIGame,
    generate_level,
    gym_id,
    level_config,
    observation_text,
    render_png,
)
from ricol_trl.experts.babaisai import explain_plan, lower_bound, plan, search
from ricol_trl.reflectors import BabaIsAIReflector
from ricol_trl.envs.babaisai.text import NO_YOU_NOTICE, describe_offset, objects_text, rules_text

SPEC_EXAMPLE = """Active rules:
door is win
baba is you

Objects on the map:
rule `door` 2 step to the left and 2 step up
rule `is` 1 step to the left and 2 step up
rule `win` 2 step up
door 2 step to the left
rule `baba` 2 step to the left and 3 steps down
rule `is` 1 step to the left and 3 steps down
rule `you` 3 steps down"""


def rule(noun: str, word: str, x: int, y: int, vertical: bool = False) -> dict:
    """Objects for ``noun is word`` starting at (x, y), horizontal or vertical."""
    dx, dy = (0, 1) if vertical else (1, 0)
    return {(x, y): f"rule:{noun}", (x + dx, y + dy): "rule:is", (x + 2 * dx, y + 2 * dy): f"rule:{word}"}


def game(objects: dict, width: int = 10, height: int = 10, **kwargs) -> BabaIsAIGame:
    """A bordered grid holding ``objects`` ({(x, y): name or [names bottom first]})."""
    return BabaIsAIGame.from_objects(width, height, objects, **kwargs)


def with_you(objects: dict | None = None, **kwargs) -> BabaIsAIGame:
    """A 10 x 10 grid with BABA IS YOU in the bottom row plus ``objects``."""
    objs = dict(rule("baba", "you", 1, 8))
    objs.update(objects or {})
    return game(objs, **kwargs)


def rule_strings(g: BabaIsAIGame) -> list[str]:
    return [str(r) for r in g.rules]


# -- the engine ---------------------------------------------------------------------------------


def test_push_chain_of_any_length():
    g = with_you({(2, 3): "baba", (3, 3): "rule:key", (4, 3): "rule:is", (5, 3): "rule:door", (6, 3): "rule:win"})
    g.step("right")
    assert [g.top(x, 3) for x in range(2, 9)] == [None, "baba", "rule:key", "rule:is", "rule:door", "rule:win", None]
    g.step("right")
    g.step("right")  # the chain reaches the border: nothing moves
    assert [g.top(x, 3) for x in range(4, 9)] == ["baba", "rule:key", "rule:is", "rule:door", "rule:win"]
    assert g.top(3, 3) is None


def test_blocked_push_by_stop_and_unblocked_onto_an_object():
    objs = {(2, 3): "baba", (3, 3): "rule:ball", (4, 3): "wall"}
    g = with_you({**objs, **rule("wall", "stop", 1, 1)})
    g.step("right")  # the block cannot enter the STOP wall, so baba cannot move either
    assert g.top(2, 3) == "baba" and g.top(3, 3) == "rule:ball" and g.stack(4, 3) == ["wall"]
    g = with_you(objs)  # without WALL IS STOP the block lands on the wall and hides it
    g.step("right")
    assert g.stack(4, 3) == ["wall", "rule:ball"] and g.top(3, 3) == "baba"
    assert "rule `ball` 1 step to the right" in objects_text(g).splitlines()


def test_pushed_block_hides_an_object_until_pushed_off():
    g = with_you({(2, 3): "baba", (3, 3): "rule:ball", (4, 3): "door"})
    g.step("right")
    assert g.stack(4, 3) == ["door", "rule:ball"]
    assert "door" not in objects_text(g).split("\n")
    g.step("right")
    assert g.stack(4, 3) == ["door", "baba"] and g.top(5, 3) == "rule:ball"
    g.step("right")  # pushes the block again; baba leaves the door visible behind it
    assert g.stack(4, 3) == ["door"] and g.stack(5, 3) == ["baba"]


def test_border_is_never_entered_nor_pushed():
    g = with_you({(1, 1): "baba"})
    g.step("up")
    g.step("left")
    assert g.top(1, 1) == "baba" and g.top(0, 1) == "border" and g.top(1, 0) == "border"


def test_stop_blocks_and_breaking_it_opens_the_way():
    g = with_you({(2, 4): "baba", (3, 4): "wall", **rule("wall", "stop", 1, 1)})
    g.step("right")
    assert g.top(2, 4) == "baba"
    g = with_you({(2, 4): "baba", (3, 4): "wall"})
    g.step("right")
    assert g.stack(3, 4) == ["wall", "baba"]


def test_forming_and_breaking_rules_horizontally_and_vertically():
    # horizontal: push WIN into line under "door is"
    g = with_you({(1, 2): "rule:door", (2, 2): "rule:is", (3, 3): "rule:win", (3, 4): "baba"})
    assert "door is win" not in rule_strings(g)
    g.step("up")
    assert rule_strings(g) == ["door is win", "baba is you"]
    g.step("left")  # baba moves under IS... and breaking it: push IS up
    g.step("up")
    assert "door is win" not in rule_strings(g)
    # vertical: push IS into the column between DOOR and WIN
    g = with_you({(5, 1): "rule:door", (5, 3): "rule:win", (3, 2): "baba", (4, 2): "rule:is"})
    g.step("right")
    assert rule_strings(g)[0] == "door is win" and g.top(5, 2) == "rule:is"
    g.step("up")  # baba at (4, 1)
    g.step("right")  # pushes DOOR to (6, 1): vertical rule broken
    assert "door is win" not in rule_strings(g)


def test_reading_order_horizontal_first_then_vertical_row_by_row():
    objs = {
        (3, 2): "rule:key", (4, 2): "rule:is", (5, 2): "rule:win",
        (4, 1): "rule:door", (4, 3): "rule:stop",
        (1, 1): "rule:ball", (1, 2): "rule:is", (1, 3): "rule:you",
    }  # fmt: skip
    g = with_you(objs)
    # IS blocks in row-major order: (1, 2), (4, 2), (2, 8); at (4, 2) horizontal before vertical
    assert rule_strings(g) == ["ball is you", "key is win", "door is stop", "baba is you"]
    assert rules_text(g) == "ball is you\nkey is win\ndoor is stop\nbaba is you"


def test_noun_is_noun_stacks_the_new_object_and_is_not_listed():
    g = with_you({(2, 2): "rule:ball", (3, 2): "rule:is", (4, 3): "rule:key", (4, 4): "baba", (6, 6): "ball"})
    g.step("up")  # pushes KEY to (4, 2): BALL IS KEY forms, then every ball gets a key on top
    assert "ball is key" in rule_strings(g)
    assert g.stack(6, 6) == ["ball", "key"]
    assert rules_text(g) == "baba is you"
    assert "key 2 steps to the right and 3 steps down" in objects_text(g).split("\n")
    g.step("idle")  # idle does not transform again
    assert g.stack(6, 6) == ["ball", "key"]
    g.step("left")  # a non-idle step: the top is a key now, nothing to transform
    assert g.stack(6, 6) == ["ball", "key"]


def test_no_you_means_nothing_moves():
    g = game({(2, 2): "baba", (4, 4): "rule:baba", (5, 4): "rule:is"})
    before = g.key()
    reward, done, won = g.step("right")
    assert g.key() == before and (reward, done, won) == (0.0, False, False) and g.step_count == 1
    assert g.reference_position() is None and objects_text(g) is None


def test_win_uses_the_rules_at_the_start_of_the_step():
    # baba 1 breaks DOOR IS WIN while baba 2 (the last mover) enters the door: still a win
    objs = {**rule("door", "win", 2, 3), (4, 4): "baba", (6, 4): "door", (6, 5): "baba"}
    g = with_you(objs)
    reward, done, won = g.step("up")
    assert won and done and reward == pytest.approx(0.991)
    assert "door is win" not in rule_strings(g)
    # forming DOOR IS WIN in the same step as entering the door does not win yet
    objs = {(2, 3): "rule:door", (3, 3): "rule:is", (4, 4): "rule:win", (4, 5): "baba", (6, 4): "door", (6, 5): "baba"}
    g = with_you(objs)
    reward, done, won = g.step("up")
    assert not won and "door is win" in rule_strings(g) and g.stack(6, 4) == ["door", "baba"]


def test_only_the_last_mover_counts():
    win_rule = rule("door", "win", 1, 1)
    # the first mover (row 3) enters the WIN door, the last one (row 5) walks on empty floor
    g = with_you({**win_rule, (3, 3): "baba", (4, 3): "door", (3, 5): "baba"})
    assert g.step("right")[2] is False
    # reversed: the last mover enters the door
    g = with_you({**win_rule, (3, 3): "baba", (3, 5): "baba", (4, 5): "door"})
    assert g.step("right")[2] is True


def test_blocked_mover_checks_its_own_cell():
    g = with_you({**rule("baba", "win", 1, 1), (1, 3): "baba"})
    reward, done, won = g.step("left")  # into the border: blocked, its own cell is WIN (itself)
    assert won and reward == pytest.approx(0.991)


def test_you_objects_move_in_row_major_order_at_most_once():
    g = with_you({(2, 3): "baba", (3, 3): "baba"})
    g.step("right")  # the first baba steps onto the second, which is then covered and stays
    assert g.stack(3, 3) == ["baba", "baba"] and g.top(2, 3) is None and g.top(4, 3) is None
    g = with_you({(2, 3): "baba", (3, 3): "baba"})
    g.step("left")
    assert g.top(1, 3) == "baba" and g.top(2, 3) == "baba" and g.top(3, 3) is None
    g = with_you({(2, 3): "baba"})
    g.step("down")  # a mover that lands on a later cell is not moved again
    assert g.top(2, 4) == "baba" and g.top(2, 5) is None


def test_reward_and_step_limit():
    g = with_you({**rule("door", "win", 1, 1), (3, 3): "baba", (5, 3): "door"})
    assert g.step("right")[:2] == (0.0, False)
    reward, done, won = g.step("right")
    assert won and done and reward == pytest.approx(1 - 0.9 * 2 / 100)
    g = with_you({(3, 3): "baba"}, max_steps=100)
    for _ in range(99):
        assert g.step("idle")[1] is False
    assert g.step("idle") == (0.0, True, False)


def test_state_round_trip_is_json():
    g = with_you({(2, 3): ["door", "baba"], (5, 5): "rule:is"}, colors={"door": "red"}, level=None)
    state = json.loads(json.dumps(g.to_state()))
    again = BabaIsAIGame.from_state(state)
    assert again.key() == g.key() and again.colors == {"door": "red"}
    assert state["grid"][3][2] == ["door", "baba"] and state["grid"][0][0] == ["border"]


# -- text ---------------------------------------------------------------------------------------


def test_describe_offset_quirks():
    assert describe_offset("key", 2, 3) == "key 2 steps to the right and 3 steps down"
    assert describe_offset("key", -3, -2) == "key 3 step to the left and 2 step up"
    assert describe_offset("key", 1, 0) == "key 1 step to the right"
    assert describe_offset("key", 0, 1) == "key 1 step down"
    assert describe_offset("key", 0, 0) == ""


def test_you_object_of_a_listed_type_has_an_empty_line():
    g = game({**rule("key", "you", 1, 1), (3, 4): "key", (5, 4): "baba", (6, 4): "ball"})
    text = observation_text(g)
    assert text.endswith("Objects on the map:\nrule `key` 2 step to the left and 3 step up\n"
                         "rule `is` 1 step to the left and 3 step up\nrule `you` 3 step up\n\nball 3 steps to the right")
    assert not text.endswith("\n")


def test_reference_is_the_last_you_rule():
    g = game({**rule("key", "you", 1, 1), **rule("baba", "you", 1, 8), (3, 4): "key", (5, 4): "baba"})
    assert g.reference_position() == (5, 4)
    assert "key 2 step to the left" in objects_text(g).split("\n")


def test_spec_example_goto_win_seed_0():
    env = make_env("babaisai/goto_win")
    observation, info = env.reset(seed=0)
    assert observation == SPEC_EXAMPLE
    assert env.game.find("door") == [(1, 3)] and env.game.find("baba") == [(3, 3)]
    observation, reward, terminated, truncated, info = env.step("left")
    assert (reward, terminated, truncated) == (0.0, False, False)
    observation, reward, terminated, truncated, info = env.step("left")
    assert reward == pytest.approx(0.982) and terminated and not truncated and info["success"]


# -- levels -------------------------------------------------------------------------------------


def test_the_40_balrog_ids():
    assert len(ENV_IDS) == 40 and len(set(ENV_IDS)) == 40
    assert sum(i.startswith("two_room") for i in ENV_IDS) == 30
    for name in ("goto_win-distr_obj-irrelevant_rule", "two_room-make_win-distr_win_rule", "two_room-make_wall_win"):
        assert name in ENV_IDS
    assert {f"babaisai/{i}" for i in ENV_IDS} <= set(list_envs())


@pytest.mark.parametrize("name", ENV_IDS)
def test_every_level_generates_as_its_family_says(name):
    config = level_config(name)
    g = generate_level(name, np.random.RandomState(3))
    rules = rule_strings(g)
    two_room = name.startswith("two_room")
    assert (g.width, g.height) == ((13, 9) if two_room else (8, 8))
    assert "baba is you" in rules and len(g.find("baba")) == 1
    if two_room:
        assert all(g.stack(6, y) == ["wall"] for y in range(1, 8))
        assert ("wall is stop" in rules) == (not config.break_stop)
    win_rules = [r for r in rules if r.endswith("is win")]
    assert len(win_rules) == (0 if config.break_win else 1) + int(config.distr_win_rule)
    objects = [g.top(x, y) for y in range(g.height) for x in range(g.width) if g.top(x, y) in ("ball", "key", "door")]
    assert len(objects) == 1 + int(config.distr_obj)
    assert observation_text(g).startswith("Active rules:\n")


def test_generation_uses_its_own_rng_only():
    np.random.seed(123)
    before = np.random.get_state()
    env = make_env("babaisai/two_room-make_win-distr_win_rule")
    env.reset(seed=5)
    env.step("up")
    after = np.random.get_state()
    assert before[0] == after[0] and np.array_equal(before[1], after[1]) and before[2:] == after[2:]


def test_seeding_is_reproducible():
    env = make_env("babaisai/two_room-maybe_break_stop-goto_win-distr_obj_rule")
    first = [env.reset(seed=s)[0] for s in range(6)]
    again = [env.reset(seed=s)[0] for s in range(6)]
    assert first == again and len(set(first)) > 1
    assert make_env("babaisai/goto_win").reset(seed=0)[0] == generate_level_text("goto_win", 0)


def generate_level_text(name: str, seed: int) -> str:
    return observation_text(generate_level(name, np.random.RandomState(seed)))


# -- the text environment -----------------------------------------------------------------------


def test_make_env_and_protocol():
    env = make_env("babaisai/make_win")
    assert isinstance(env.unwrapped, TextEnv) and is_text_env(env)
    assert env.env_id == "babaisai/make_win" and env.actions == ["idle", "up", "right", "down", "left"]
    assert len(env.action_descriptions) == 5 and all("\n" not in d for d in env.action_descriptions)
    assert env.mission and env.instruction.endswith(f"Your goal: {env.mission}.")
    assert make_env("babaisai/goto_win").instruction == env.instruction  # generic prefix shared
    observation, info = env.reset(seed=1)
    assert set(info) >= {"state", "action_played", "valid_action", "success", "step"}
    json.dumps(info)
    with pytest.raises(ValueError, match="unknown environment id 'babaisai/nope'"):
        make_env("babaisai/nope")


def test_invalid_action_plays_idle_with_a_notice():
    env = make_env("babaisai/goto_win")
    observation, _ = env.reset(seed=0)
    text, reward, terminated, truncated, info = env.step("jump!")
    assert info["action_played"] == "idle" and info["valid_action"] is False and info["step"] == 1
    assert text == invalid_action_notice("jump!", "idle") + "\n" + observation
    text, *_, info = env.step("I think I should go left")
    assert info["action_played"] == "left" and info["valid_action"] is True


def test_restore_from_recorded_state():
    env = make_env("babaisai/two_room-break_stop-goto_win")
    env.reset(seed=2)
    *_, info = env.step("up")
    other = BabaIsAIEnv.from_state(json.loads(json.dumps(info["state"])))
    assert other.level == env.level and other.game.key() == env.game.key() and other.game.step_count == 1
    assert other.step("down")[0] == env.step("down")[0]


def test_breaking_you_resets_the_level_with_balrogs_notice():
    env = make_env("babaisai/goto_win")
    env.reset(seed=0)
    state = game({**rule("baba", "you", 1, 5), (2, 4): "baba"}, width=8, height=8, level="goto_win").to_state()
    env.restore(state)
    text, reward, terminated, truncated, info = env.step("down")  # pushes IS out of BABA IS YOU
    assert info["you_reset"] and info["step"] == 0 and not terminated and not truncated
    assert text.startswith(NO_YOU_NOTICE + "Active rules:\n\n\nObjects on the map:\nActive rules:\n")
    assert text.endswith(observation_text(env.game))
    assert info["broken_state"]["grid"][6][2] == ["rule:is"]


def test_gymnasium_ids():
    assert gym_id("two_room-make_you") == "ricol_trl/BabaIsAI-two_room-make_you-v0"
    assert len(GYM_IDS) == 40 and all(g in gymnasium.registry for g in GYM_IDS)
    env = gymnasium.make("ricol_trl/BabaIsAI-goto_win-v0")
    observation, info = env.reset(seed=0)
    assert observation == SPEC_EXAMPLE and "instruction" in info
    observation, reward, terminated, truncated, info = env.step(4)
    observation, reward, terminated, truncated, info = env.step("left")
    assert terminated and reward == pytest.approx(0.982)


# -- expert and reflector -----------------------------------------------------------------------


def test_plan_spec_example_and_methods_agree():
    env = make_env("babaisai/goto_win")
    env.reset(seed=0)
    assert plan(env) == ["left", "left"]
    result = search(env.game, method="bfs")
    assert result.actions == ["left", "left"] and result.first_actions == ["left"]
    for name, seed in [("make_win", 1), ("two_room-break_stop-goto_win", 1), ("two_room-make_you", 0)]:
        g = generate_level(name, np.random.RandomState(seed))
        push, bfs = search(g), search(g, method="bfs")
        assert push.actions is not None and len(push.actions) == len(bfs.actions)


HARD = ("two_room-make_win", "two_room-break_stop-make_win")  # up to minutes each: see the benchmark


@pytest.mark.parametrize("name", [i for i in ENV_IDS if not i.startswith(HARD)])
def test_expert_plans_win_in_the_env(name):
    env = make_env(f"babaisai/{name}")
    env.reset(seed=7)
    actions = plan(env, max_nodes=20_000)
    assert actions is not None
    for action in actions:
        text, reward, terminated, truncated, info = env.step(action)
    assert terminated and reward == pytest.approx(1 - 0.9 * len(actions) / 100)


@pytest.mark.slow
@pytest.mark.parametrize("name,seed", [("two_room-make_win", 10), ("two_room-break_stop-make_win", 0)])
def test_expert_plans_win_on_hard_families(name, seed):
    env = make_env(f"babaisai/{name}")
    env.reset(seed=seed)
    actions = plan(env)
    for action in actions:
        text, reward, terminated, truncated, info = env.step(action)
    assert terminated and info["success"]


def test_lower_bound_is_admissible_along_optimal_plans():
    for name, seed in [("make_win", 1), ("two_room-break_stop-goto_win", 0), ("two_room-make_you-make_win", 0),
                       ("two_room-make_wall_win", 1), ("two_room-goto_win-distr_win_rule", 0)]:
        g = generate_level(name, np.random.RandomState(seed))
        actions = plan(g)
        assert len(search(g, heuristic=False).actions) == len(actions)
        for i, action in enumerate(actions):
            assert 1 <= lower_bound(g.cells, g.width, g.ruleset) <= len(actions) - i, (name, seed, i)
            g.step(action)


def test_plan_respects_budget_and_depth():
    g = generate_level("make_win", np.random.RandomState(1))
    assert search(g, max_nodes=3).actions is None and search(g, max_nodes=3).exhausted is False
    assert search(g, max_depth=5).actions is None and search(g, max_depth=5).exhausted is True


def test_reflector_feedback():
    env = make_env("babaisai/goto_win")
    _, info = env.reset(seed=0)
    reflector = BabaIsAIReflector(max_nodes=10_000)
    good = reflector.feedback_for_state(info["state"], "left")
    assert good.startswith("Good move: 'left'") and "door, which is WIN" in good
    bad = reflector.feedback_for_state(info["state"], "right")
    assert "'left' leads toward a win" in bad and "door, which is WIN" in bad
    assert "wastes a step" in reflector.feedback_for_state(info["state"], "idle")
    *_, info = env.step("left")
    assert "moving left reaches the door, which is WIN" in reflector.feedback_for_state(info["state"], "up")
    g = generate_level("make_win", np.random.RandomState(0))
    words = explain_plan(g, plan(g))
    assert "makes '" in words and "which is WIN" in words
    assert reflector.feedback_for_state(g.to_state(), plan(g)[0]).startswith("Good move")


def test_reflector_says_none_without_a_plan():
    g = game({(2, 2): "baba", **rule("baba", "you", 1, 8)})  # nothing can ever be WIN
    assert BabaIsAIReflector(max_nodes=1000).feedback_for_state(g.to_state(), "up") is None


# -- renderer -----------------------------------------------------------------------------------


def test_render_png(tmp_path):
    env = make_env("babaisai/two_room-make_win-distr_win_rule")
    _, info = env.reset(seed=0)
    path = tmp_path / "level.png"
    data = render_png(info["state"], str(path))
    assert data.startswith(b"\x89PNG") and path.read_bytes() == data
    from PIL import Image

    assert Image.open(path).size == (13 * 32, 9 * 32)
    assert env.render_png() == render_png(env.game)
