"""ExpertStart: training episodes that start part-way along the planner's shortest solution
(``RICOLConfig.expert_start``), on real BabyAI environments."""

from __future__ import annotations

import pytest

from ricol_trl.envs import make_env
from ricol_trl.envs.wrappers import ExpertStart, TimeLimit
from ricol_trl.experts import expert_start, plan_babyai


def test_an_episode_starts_k_planner_steps_along_a_shortest_solution():
    plain, started = make_env("babyai/putnext"), expert_start(0.9, seed=0)(make_env("babyai/putnext"))
    ks = []
    for seed in range(12):
        _, reset_info = plain.reset(seed=seed)
        length = plan_babyai(reset_info["state"]).distance
        observation, info = started.reset(seed=seed)
        k = info["expert_start_steps"]
        assert 0 <= k <= min(int(0.9 * length), length - 1)
        # every planner step shortened the solution by one: the policy takes over on a shortest path
        assert plan_babyai(info["state"]).distance == length - k
        assert info["state"]["step"] == k and not info["state"]["targets"][-1]["completed"]
        assert started.reset(seed=seed) == (observation, info)   # the same reset seed, the same start
        ks.append(k)
    assert len(set(ks)) > 3 and max(ks) > 5   # spread over the solution, not one fixed depth
    # another seed of the wrapper draws other depths; fraction 0 is the plain reset
    other = expert_start(0.9, seed=1)(make_env("babyai/putnext"))
    assert [other.reset(seed=s)[1]["expert_start_steps"] for s in range(12)] != ks
    off = expert_start(0.0)(make_env("babyai/putnext"))
    assert off.reset(seed=3)[0] == plain.reset(seed=3)[0] and off.reset(seed=3)[1]["expert_start_steps"] == 0


def test_the_step_cap_outside_counts_only_the_policys_steps():
    env = TimeLimit(expert_start(0.9, seed=0)(make_env("babyai/putnext")), max_episode_steps=3)
    seed = next(s for s in range(20) if env.reset(seed=s)[1]["expert_start_steps"] > 3)
    env.reset(seed=seed)
    truncated = [env.step("turn left")[3] for _ in range(3)]
    assert truncated == [False, False, True]


def test_wrong_input_is_refused():
    with pytest.raises(ValueError, match="fraction must lie in"):
        expert_start(1.5)
    with pytest.raises(ValueError, match="planner for \\['babyai'\\] environments only"):
        expert_start(0.5)(make_env("keydoor"))

    class NoState:
        env_id, actions = "babyai/none", ["go"]

        def reset(self, seed=None):
            return "a view", {}

    with pytest.raises(ValueError, match="needs the true state"):
        ExpertStart(NoState(), lambda state: (None, []), 0.5).reset(seed=0)
