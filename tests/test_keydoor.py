"""Tests of the 1-D key-door corridor (ricol_trl.envs.keydoor): mechanics, and its exact solution
(ricol_trl.experts.keydoor)."""

from __future__ import annotations

import re

import numpy as np
import pytest
import torch

from ricol_trl.envs import is_text_env, make_env
from ricol_trl.envs.base import invalid_action_notice
from ricol_trl.envs.keydoor import ENV_IDS, GYM_ID, MISSION, KeyDoorEnv, make, success_reward_at, transition
from ricol_trl.experts.keydoor import (
    KeyDoorValues,
    advantage_of,
    enumerate_states,
    exact_advantages,
    exact_values,
    optimal_policy,
    state_distribution,
    uniform_policy,
)


def play(env, actions):
    """Play a list of action texts; return the list of step results."""
    return [env.step(a) for a in actions]


# ---------------------------------------------------------------------------------------------
# Registry and protocol
# ---------------------------------------------------------------------------------------------


def test_make_env_and_protocol():
    env = make_env("keydoor")
    assert isinstance(env.unwrapped, KeyDoorEnv) and is_text_env(env)
    assert ENV_IDS == [""]
    assert env.env_id == "keydoor"
    assert env.actions == ["go left", "go right"]
    assert len(env.action_descriptions) == 2 and all(env.action_descriptions)
    assert env.mission == MISSION == "fetch the key on the left, then open the door on the right"
    assert (env.length, env.max_steps, env.start) == (7, 21, 3)
    env = make_env("keydoor", length=5, max_steps=8)
    assert (env.length, env.max_steps, env.start) == (5, 8, 2)
    assert isinstance(make("", length=4), KeyDoorEnv)
    with pytest.raises(ValueError, match="unknown keydoor environment 'nope'"):
        make("nope")


def test_instruction_layout():
    env = KeyDoorEnv()
    text = env.instruction
    lines = text.splitlines()
    assert lines[0].startswith("You are in a corridor of 7 cells")
    assert "- go left: move one cell to the left" in lines
    assert "- go right: move one cell to the right" in lines
    assert "Tips:" in lines
    assert lines[-1] == f"Your goal: {MISSION}."
    assert text.index("Actions:") < text.index("Tips:") < text.index("Your goal:")
    assert "21 steps" in text
    pickup = KeyDoorEnv(pickup_action=True).instruction
    assert "- pick up: pick up the key if it lies in your cell" in pickup


def test_gymnasium_registration():
    import gymnasium

    env = gymnasium.make(GYM_ID, length=3, max_steps=4)
    observation, info = env.reset(seed=0)
    assert observation.startswith("You are in cell 2 of 3.")
    assert info["mission"] == MISSION
    rewards = [env.step(a)[1] for a in (0, 1, 1)]  # left, right, right: solved in 3 steps
    assert rewards[-1] == pytest.approx(1 - 0.9 * 3 / 4)
    env.close()


# ---------------------------------------------------------------------------------------------
# Mechanics
# ---------------------------------------------------------------------------------------------


def test_reset_observation_and_info():
    env = KeyDoorEnv()
    observation, info = env.reset(seed=1)
    assert observation == "You are in cell 4 of 7. The key is 3 steps to your left. The door is 3 steps to your right."
    assert info == {
        "state": {"pos": 3, "has_key": False, "t": 0},
        "action_played": None,
        "valid_action": True,
        "success": False,
        "step": 0,
    }


def test_key_pickup_and_door_opens_with_key():
    env = make_env("keydoor")   # OrderEnforcing: a step after the end raises
    env.reset()
    results = play(env, ["go left"] * 3)
    observation, reward, terminated, truncated, info = results[-1]
    assert observation == "You pick up the key. You carry the key. You are in cell 1 of 7. The door is 6 steps to your right."
    assert info["state"] == {"pos": 0, "has_key": True, "t": 3}
    assert reward == 0.0 and not terminated and not truncated
    # left wall
    observation, *_ , info = env.step("go left")
    assert observation.startswith("You bump into the wall at the left end.")
    assert info["state"] == {"pos": 0, "has_key": True, "t": 4}
    results = play(env, ["go right"] * 6)
    for observation, reward, terminated, truncated, info in results[:-1]:
        assert reward == 0.0 and not terminated
    observation, reward, terminated, truncated, info = results[-1]
    assert terminated and not truncated and info["success"]
    assert info["state"] == {"pos": 6, "has_key": True, "t": 10}
    assert reward == pytest.approx(1 - 0.9 * 10 / 21)
    assert "open the door" in observation
    with pytest.raises(RuntimeError, match=re.escape("the episode is over; call reset()")):
        env.step("go left")


def test_door_locked_without_key():
    env = KeyDoorEnv()
    env.reset()
    results = play(env, ["go right"] * 4)
    observation, reward, terminated, truncated, info = results[1]
    assert observation == "You are in cell 6 of 7. The key is 5 steps to your left. The door is 1 step to your right."
    for observation, reward, terminated, truncated, info in results[2:]:
        assert observation.startswith("The door is locked: you need the key.")
        assert info["state"] == {"pos": 5, "has_key": False, "t": info["step"]}
        assert reward == 0.0 and not terminated and not truncated and not info["success"]


def test_shortest_solution_reward_and_constant_reward():
    for time_penalty, success_reward, expected in [(0.9, 1.0, 1 - 0.9 * 9 / 21), (0.0, 1.0, 1.0), (0.5, 2.0, 2 * (1 - 0.5 * 9 / 21))]:
        env = KeyDoorEnv(time_penalty=time_penalty, success_reward=success_reward)
        env.reset()
        *_, (observation, reward, terminated, truncated, info) = play(env, ["go left"] * 3 + ["go right"] * 6)
        assert terminated and info["success"] and info["step"] == 9
        assert reward == pytest.approx(expected)
    assert success_reward_at(9, max_steps=21) == pytest.approx(1 - 0.9 * 9 / 21)


def test_truncation_and_success_on_the_last_step():
    env = make_env("keydoor", max_steps=5)
    env.reset()
    results = play(env, ["go right"] * 5)
    assert [r[3] for r in results] == [False] * 4 + [True]
    observation, reward, terminated, truncated, info = results[-1]
    assert reward == 0.0 and not terminated and observation.endswith("You are out of steps.")
    with pytest.raises(RuntimeError, match=re.escape("the episode is over; call reset()")):
        env.step("go right")
    # solving on exactly the last allowed step is a success (terminated, not truncated)
    env = KeyDoorEnv(max_steps=9)
    env.reset()
    *_, (observation, reward, terminated, truncated, info) = play(env, ["go left"] * 3 + ["go right"] * 6)
    assert terminated and not truncated and reward == pytest.approx(0.1)


def test_step_before_reset_raises():
    with pytest.raises(RuntimeError, match="call reset"):
        make_env("keydoor").step("go left")


def test_invalid_action_plays_fallback_with_notice():
    env = KeyDoorEnv()
    env.reset()
    observation, reward, terminated, truncated, info = env.step("jump")
    assert observation.startswith(invalid_action_notice("jump", "go left") + "\n")
    assert observation.endswith("You are in cell 3 of 7. The key is 2 steps to your left. The door is 4 steps to your right.")
    assert info["action_played"] == "go left" and info["valid_action"] is False
    # a chatty but valid answer is parsed
    observation, *_, info = env.step("I think I should go right.")
    assert info["action_played"] == "go right" and info["valid_action"] is True
    assert not observation.startswith("Your previous output")
    env = KeyDoorEnv(fallback_action="go right")
    env.reset()
    assert env.step("??")[4]["action_played"] == "go right"
    env = KeyDoorEnv(fallback_action=None)
    env.reset()
    with pytest.raises(ValueError, match=re.escape("'??' is not one of the actions ['go left', 'go right']")):
        env.step("??")
    with pytest.raises(ValueError, match="fallback_action 'pick up' is not one of"):
        KeyDoorEnv(fallback_action="pick up")


def test_pickup_action_variant():
    env = KeyDoorEnv(length=4, pickup_action=True)
    assert env.actions == ["go left", "go right", "pick up"]
    observation, info = env.reset()
    assert info["state"]["pos"] == 2
    observation, *_ , info = env.step("pick up")
    assert observation.startswith("There is nothing to pick up here.") and not info["state"]["has_key"]
    play(env, ["go left", "go left"])
    observation, *_ , info = env.step("go left")
    assert info["state"] == {"pos": 0, "has_key": False, "t": 4}
    assert "The key is here." in observation
    observation, *_ , info = env.step("pick up")
    assert observation.startswith("You pick up the key. You carry the key.") and info["state"]["has_key"]
    *_, (observation, reward, terminated, truncated, info) = play(env, ["go right"] * 3)
    assert terminated and reward == pytest.approx(1 - 0.9 * 8 / 12)


def test_seeding_random_start():
    env = KeyDoorEnv(length=9, start="random")
    starts = []
    for seed in range(40):
        _, info = env.reset(seed=seed)
        starts.append(info["state"]["pos"])
    assert set(starts) <= set(range(1, 8)) and len(set(starts)) >= 4
    again = [KeyDoorEnv(length=9, start="random").reset(seed=seed)[1]["state"]["pos"] for seed in range(40)]
    assert again == starts
    # reset without a seed continues the generator: reproducible after a seeded reset
    a, b = KeyDoorEnv(length=9, start="random"), KeyDoorEnv(length=9, start="random")
    a.reset(seed=7), b.reset(seed=7)
    assert [a.reset()[1]["state"]["pos"] for _ in range(10)] == [b.reset()[1]["state"]["pos"] for _ in range(10)]
    assert KeyDoorEnv(start=5).reset(seed=0)[1]["state"]["pos"] == 5


@pytest.mark.parametrize(
    "kwargs,message",
    [({"length": 2}, "length must be an integer >= 3"), ({"length": 7.0}, "length must be an integer >= 3"),
     ({"max_steps": 0}, "max_steps must be a positive integer"), ({"start": 0}, "start cell must be in 1..5"),
     ({"start": 6}, "start cell must be in 1..5"), ({"start": "left"}, "start must be 'middle', 'random' or a cell index"),
     ({"time_penalty": 1.5}, "time_penalty must be in [0, 1]")],
)
def test_invalid_configuration(kwargs, message):
    with pytest.raises(ValueError, match=re.escape(message)):
        KeyDoorEnv(**kwargs)


def test_transition_function():
    assert transition(3, False, 0, length=7) == (2, False, False, "moved")
    assert transition(1, False, 0, length=7) == (0, True, False, "picked_key")
    assert transition(0, True, 0, length=7) == (0, True, False, "bumped_wall")
    assert transition(5, False, 1, length=7) == (5, False, False, "door_locked")
    assert transition(5, True, 1, length=7) == (6, True, True, "opened_door")
    assert transition(1, False, 0, length=7, pickup_action=True) == (0, False, False, "moved")
    assert transition(0, False, 2, length=7, pickup_action=True) == (0, True, False, "picked_key")
    with pytest.raises(ValueError, match="action index 2 is not valid for this action set"):
        transition(3, False, 2, length=7)


# ---------------------------------------------------------------------------------------------
# Exact values
# ---------------------------------------------------------------------------------------------


def test_optimal_policy_values_by_hand():
    # L = 7, H = 21, start cell 3: the shortest solution is 3 x left then 6 x right = 9 steps.
    values = exact_values(optimal_policy())
    assert isinstance(values, KeyDoorValues)
    assert values.V.shape == (22, 7, 2) and values.Q.shape == (21, 7, 2, 2) and values.A.shape == (21, 7, 2, 2)
    assert np.all(values.V[21] == 0)
    assert values.initial_value() == pytest.approx(1 - 0.9 * 9 / 21)
    start = {"pos": 3, "has_key": False, "t": 0}
    assert advantage_of(values, start, "go left") == pytest.approx(0.0)
    # going right first wastes 2 steps (one right, one back): 11 steps in all, A = -0.9 * 2 / 21
    assert advantage_of(values, start, "go right") == pytest.approx(-0.9 * 2 / 21)
    assert advantage_of(values, start, 1) == values.advantage(start, "go right")
    # with the key at cell 0 after 3 steps: "go left" bumps the wall, wasting 1 step
    with_key = {"pos": 0, "has_key": True, "t": 3}
    assert values.advantage(with_key, "go right") == pytest.approx(0.0)
    assert values.advantage(with_key, "go left") == pytest.approx(-0.9 / 21)
    # one step before the door with the key: "go left" costs 2 steps
    assert values.advantage({"pos": 5, "has_key": True, "t": 8}, "go left") == pytest.approx(-0.9 * 2 / 21)
    assert values.q_value({"pos": 5, "has_key": True, "t": 8}, "go right") == pytest.approx(1 - 0.9 * 9 / 21)
    # no time left to succeed: every action is worth 0
    assert values.Q[20, 3, 0] == pytest.approx([0.0, 0.0])
    # discounting: the only reward arrives on step 9
    discounted = exact_values(optimal_policy(gamma=0.9), gamma=0.9)
    assert discounted.initial_value() == pytest.approx(0.9**8 * (1 - 0.9 * 9 / 21))


def test_optimal_policy_tie_breaks_and_dominates():
    first = optimal_policy()
    uniform = optimal_policy(tie_break="uniform")
    # feasible states: a unique optimal action (left without the key, right with it)
    assert first[0, 3, 0] == pytest.approx([1, 0]) and uniform[0, 3, 0] == pytest.approx([1, 0])
    assert first[3, 0, 1] == pytest.approx([0, 1])
    # infeasible (last step, far from the door): all actions tie
    assert first[20, 3, 0] == pytest.approx([1, 0]) and uniform[20, 3, 0] == pytest.approx([0.5, 0.5])
    best = exact_values(first).V
    rng = np.random.default_rng(0)
    for _ in range(5):
        other = exact_values(rng.dirichlet([1, 1], size=(21, 7, 2))).V
        assert np.all(best >= other - 1e-12)
    with pytest.raises(ValueError, match="tie_break must be 'first' or 'uniform', got 'random'"):
        optimal_policy(tie_break="random")


def test_uniform_policy_tiny_corridor_by_hand():
    # L = 3: cell 0 key, cell 1 start, cell 2 door; H = 4; reward on step n: 1 - 0.9 n / 4,
    # i.e. r(2) = 0.55, r(3) = 0.325, r(4) = 0.1. Uniform policy, actions [left, right].
    # Moves: (1,F): L -> (0,T), R -> (1,F) (door locked);  (0,T): L -> (0,T) (wall), R -> (1,T);
    #        (1,T): L -> (0,T), R -> door opens.
    # t=3 (n=4): (1,T) Q=[0, 0.1]      V=0.05   (0,T) Q=[0, 0]            V=0      (1,F) Q=[0, 0] V=0
    # t=2 (n=3): (1,T) Q=[0, 0.325]    V=0.1625 (0,T) Q=[0, 0.05]         V=0.025  (1,F) Q=[0, 0] V=0
    # t=1 (n=2): (1,T) Q=[0.025, 0.55] V=0.2875 (0,T) Q=[0.025, 0.1625]   V=0.09375
    #            (1,F) Q=[0.025, 0]    V=0.0125
    # t=0:       (1,F) Q=[0.09375, 0.0125]  V=0.053125  A=[+0.040625, -0.040625]
    # Check of V0 by paths: LRR (prob 1/8, reward 0.325) + LLRR, RLRR (prob 1/16 each, 0.1) = 0.053125.
    values = exact_values(uniform_policy(3, 4), length=3, max_steps=4)
    V, Q, A = values.V, values.Q, values.A
    T, F = 1, 0
    np.testing.assert_allclose(V[4], 0.0)
    np.testing.assert_allclose(Q[3, 1, T], [0, 0.1]); np.testing.assert_allclose(V[3, 1, T], 0.05)
    np.testing.assert_allclose(Q[3, 0, T], [0, 0]); np.testing.assert_allclose(Q[3, 1, F], [0, 0])
    np.testing.assert_allclose(Q[2, 1, T], [0, 0.325]); np.testing.assert_allclose(V[2, 1, T], 0.1625)
    np.testing.assert_allclose(Q[2, 0, T], [0, 0.05]); np.testing.assert_allclose(V[2, 0, T], 0.025)
    np.testing.assert_allclose(Q[2, 1, F], [0, 0])
    np.testing.assert_allclose(Q[1, 1, T], [0.025, 0.55]); np.testing.assert_allclose(V[1, 1, T], 0.2875)
    np.testing.assert_allclose(Q[1, 0, T], [0.025, 0.1625]); np.testing.assert_allclose(V[1, 0, T], 0.09375)
    np.testing.assert_allclose(Q[1, 1, F], [0.025, 0]); np.testing.assert_allclose(V[1, 1, F], 0.0125)
    np.testing.assert_allclose(Q[0, 1, F], [0.09375, 0.0125]); np.testing.assert_allclose(V[0, 1, F], 0.053125)
    np.testing.assert_allclose(A[0, 1, F], [0.040625, -0.040625])
    assert values.initial_value() == pytest.approx(0.053125)
    # door cell: terminal, all zeros
    assert np.all(V[:, 2] == 0) and np.all(Q[:, 2] == 0)

    # Constant reward 1 (time_penalty = 0), H = 3: only L R R succeeds, prob 1/8.
    # t=2: (1,T) Q=[0, 1] V=0.5;  t=1: (0,T) Q=[0, 0.5] V=0.25;  t=0: (1,F) Q=[0.25, 0] V=0.125.
    const = exact_values(uniform_policy(3, 3), length=3, max_steps=3, time_penalty=0.0)
    np.testing.assert_allclose(const.Q[2, 1, T], [0, 1])
    np.testing.assert_allclose(const.Q[1, 0, T], [0, 0.5])
    np.testing.assert_allclose(const.Q[0, 1, F], [0.25, 0])
    np.testing.assert_allclose(const.A[0, 1, F], [0.125, -0.125])


def test_policy_weighted_advantages_are_zero_everywhere():
    rng = np.random.default_rng(1)
    for pickup in (False, True):
        n_actions = 3 if pickup else 2
        table = rng.dirichlet(np.ones(n_actions), size=(15, 5, 2))
        values = exact_values(table, length=5, max_steps=15, pickup_action=pickup, gamma=0.95)
        np.testing.assert_allclose((values.policy * values.A).sum(-1), 0.0, atol=1e-12)
        # the Bellman equation holds: V = sum_a pi Q
        np.testing.assert_allclose((values.policy * values.Q).sum(-1), values.V[:15], atol=1e-12)


def test_callable_stationary_and_table_policies_agree():
    rng = np.random.default_rng(2)
    stationary = rng.dirichlet([1, 1], size=(6, 2))
    from_table = exact_values(stationary, length=6, max_steps=10)
    from_broadcast = exact_values(np.broadcast_to(stationary, (10, 6, 2, 2)), length=6, max_steps=10)
    seen = []

    def policy(state):
        seen.append(state)
        return stationary[state["pos"], int(state["has_key"])]

    from_callable = exact_values(policy, length=6, max_steps=10)
    np.testing.assert_allclose(from_table.V, from_broadcast.V)
    np.testing.assert_allclose(from_table.A, from_callable.A)
    assert all(s["pos"] < 5 for s in seen) and {"pos", "has_key", "t"} == set(seen[0])

    def as_dict(state):
        p = stationary[state["pos"], int(state["has_key"])]
        return {"go left": p[0], "go right": p[1]}

    np.testing.assert_allclose(exact_values(as_dict, length=6, max_steps=10).Q, from_table.Q)
    env = KeyDoorEnv(length=6, max_steps=10)
    np.testing.assert_allclose(exact_values(stationary, **env.dynamics_kwargs()).V, from_table.V)


def test_policy_validation_errors():
    good = uniform_policy(5, 6)
    with pytest.raises(ValueError, match="shape"):
        exact_values(good[:, :4], length=5, max_steps=6)
    with pytest.raises(ValueError, match="shape"):
        exact_values(good, length=5, max_steps=7)
    bad = good.copy()
    bad[2, 1, 0] = [1.5, -0.5]
    with pytest.raises(ValueError, match="negative"):
        exact_values(bad, length=5, max_steps=6)
    bad = good.copy()
    bad[2, 1, 0] = [0.5, 0.6]
    with pytest.raises(ValueError, match="sum to 1.1"):
        exact_values(bad, length=5, max_steps=6)
    bad = good.copy()
    bad[0, 0, 1, 0] = np.nan
    with pytest.raises(ValueError, match="non-finite"):
        exact_values(bad, length=5, max_steps=6)
    with pytest.raises(ValueError, match="expected 2 probabilities"):
        exact_values(lambda s: [1.0], length=5, max_steps=6)
    with pytest.raises(ValueError, match="unknown actions"):
        exact_values(lambda s: {"jump": 1.0}, length=5, max_steps=6)
    with pytest.raises(ValueError, match="gamma"):
        exact_values(good, length=5, max_steps=6, gamma=1.5)
    with pytest.raises(TypeError, match="policy must be a probability table"):
        exact_values("uniform", length=5, max_steps=6)
    # door-cell rows are ignored (they may be anything)
    door_zero = good.copy()
    door_zero[:, 4] = 0.0
    np.testing.assert_allclose(exact_values(door_zero, length=5, max_steps=6).V, exact_values(good, length=5, max_steps=6).V)
    values = exact_values(good, length=5, max_steps=6)
    with pytest.raises(ValueError, match=re.escape("t 6 outside 0..5")):
        values.advantage({"pos": 1, "has_key": False, "t": 6}, 0)
    with pytest.raises(ValueError, match="'jump' is not one of the actions"):
        values.advantage({"pos": 1, "has_key": False, "t": 0}, "jump")
    with pytest.raises(ValueError, match="state must be a dict with keys 'pos', 'has_key', 't'"):
        values.advantage({"pos": 1}, 0)


def test_state_distribution_and_enumerate_states():
    d = state_distribution(optimal_policy())
    # deterministic 9-step solution: one state per step, then the episode is over
    assert d.shape == (21, 7, 2)
    assert [d[t].sum() for t in range(21)] == [1.0] * 9 + [0.0] * 12
    assert d[3, 0, 1] == 1.0 and d[8, 5, 1] == 1.0
    u = state_distribution(uniform_policy(3, 4), length=3, max_steps=4)
    # P(still running): t=1: 1; t=2: 1; t=3: 1 - P(LRR) = 7/8
    np.testing.assert_allclose(u.sum(axis=(1, 2)), [1, 1, 1, 7 / 8])
    r = state_distribution(uniform_policy(), start="random")
    np.testing.assert_allclose(r[0, 1:6, 0], 0.2)
    assert len(enumerate_states(3, 4)) == 4 * 2 * 2
    reachable = enumerate_states(3, 4, start=1)
    # t=0: (1,F); t=1: (0,T), (1,F); t=2 and t=3: (0,T), (1,F), (1,T)
    assert len(reachable) == 9
    assert reachable[0] == {"pos": 1, "has_key": False, "t": 0}
    assert {"pos": 0, "has_key": False, "t": 1} not in reachable


def _monte_carlo(env, table, episodes, rng, first_action=None):
    """Average return of ``episodes`` episodes played in ``env`` with the policy ``table``."""
    returns = []
    for _ in range(episodes):
        _, info = env.reset()
        total, done, first = 0.0, False, True
        while not done:
            s = info["state"]
            if first and first_action is not None:
                a = first_action
            else:
                cumulative = table[s["t"], s["pos"], int(s["has_key"])].cumsum()
                a = min(int(np.searchsorted(cumulative, rng.random(), side="right")), len(env.actions) - 1)
            first = False
            _, reward, terminated, truncated, info = env.step(env.actions[a])
            total += reward
            done = terminated or truncated
        returns.append(total)
    returns = np.array(returns)
    return returns.mean(), returns.std(ddof=1) / np.sqrt(len(returns))


def test_monte_carlo_returns_match_exact_values():
    rng = np.random.default_rng(3)
    env = KeyDoorEnv(length=5, max_steps=12)
    # a noisy optimal policy: successes at many different times, so the time-dependent reward and
    # the truncation both matter (one step less of horizon would be off by ~11 standard errors)
    table = 0.6 * optimal_policy(5, 12) + 0.4 * uniform_policy(5, 12)
    values = exact_values(table, **env.dynamics_kwargs())
    mean, se = _monte_carlo(env, table, 2000, rng)
    assert abs(mean - values.initial_value()) < 4 * se + 1e-3
    assert abs(exact_values(table[:11], 5, 11).initial_value() - values.initial_value()) > 8 * se
    start = {"pos": 2, "has_key": False, "t": 0}
    for a in range(2):  # Q of each first action, through the env
        mean, se = _monte_carlo(env, table, 1000, rng, first_action=a)
        assert abs(mean - values.q_value(start, a)) < 4 * se + 1e-3
    # a random time-dependent policy, pickup variant, random start
    env = KeyDoorEnv(length=4, max_steps=10, pickup_action=True, start="random")
    env.reset(seed=0)
    table = rng.dirichlet([2, 2, 1], size=(10, 4, 2))
    values = exact_values(table, **env.dynamics_kwargs())
    mean, se = _monte_carlo(env, table, 2000, rng)
    assert abs(mean - values.initial_value("random")) < 4 * se + 1e-3


def test_advantage_of_with_env_states():
    env = KeyDoorEnv()
    values = exact_values(optimal_policy(**env.dynamics_kwargs()), **env.dynamics_kwargs())
    _, info = env.reset()
    total = 0.0
    for action in ["go right", "go left"] + ["go left"] * 3 + ["go right"] * 6:
        state = info["state"]
        total += advantage_of(values, state, action)
        _, _, terminated, _, info = env.step(action)
    # the detour (right then back) cost exactly its advantage: sum of A = return - V(start)
    assert terminated
    assert total == pytest.approx((1 - 0.9 * 11 / 21) - values.initial_value())


def test_exact_advantages():
    values = exact_values(optimal_policy(length=7), length=7)
    states = enumerate_states(length=7, start="middle")[:20]
    actions = [i % 2 for i in range(len(states))]
    A = exact_advantages(values, states, actions)
    assert A.shape == (20,) and A.dtype == torch.float64
    for a_hat, s, a in zip(A.tolist(), states, actions):
        assert a_hat == values.A[s["t"], s["pos"], int(s["has_key"]), a]
    # action names work, and the full vectors are the rows of values.A
    names = [values.actions[a] for a in actions]
    assert torch.equal(exact_advantages(values, states, names), A)
    full = exact_advantages(values, states)
    assert full.shape == (20, 2)
    for row, s in zip(full, states):
        assert row.tolist() == values.A[s["t"], s["pos"], int(s["has_key"])].tolist()
    # documented example: under the optimal policy A(start, "go right") = -2 * 0.9 / 21
    start = {"pos": 3, "has_key": False, "t": 0}
    assert exact_advantages(values, [start], ["go right"]).item() == pytest.approx(-2 * 0.9 / 21)
    with pytest.raises(ValueError, match="2 states but 1 actions"):
        exact_advantages(values, states[:2], [0])
