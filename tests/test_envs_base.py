import random

import gymnasium
import pytest

from ricol_trl.envs import (
    GymnasiumTextEnv,
    TextEnvCheckError,
    check_text_env,
    is_text_env,
    list_envs,
    make_env,
    parse_action,
    register_env,
    resolve_action,
    validate_action_set,
)

LAKE_ACTIONS = ["go left", "go down", "go right", "go up"]


def lake(fallback="go down"):
    return GymnasiumTextEnv(
        gymnasium.make("FrozenLake-v1", is_slippery=False),
        actions=LAKE_ACTIONS,
        observation_to_text=lambda obs, env: f"You are on tile {obs} of 16.",
        mission=lambda obs, env: f"reach tile 15 from tile {obs}",
        fallback_action=fallback,
        env_id="lake",
    )


def test_gymnasium_adapter_plays_an_episode_to_the_goal():
    env = lake()
    assert is_text_env(env)
    observation, info = env.reset(seed=0)
    assert observation == "You are on tile 0 of 16." and env.mission == "reach tile 15 from tile 0"
    total = 0.0
    for action in ["go right", "go right", "go down", "go down", "go down", "go right"]:
        observation, reward, terminated, truncated, info = env.step(action)
        total += reward
        assert info["valid_action"] and info["action_played"] == action
    assert terminated and total == 1.0 and observation == "You are on tile 15 of 16."
    assert "go left" in env.instruction and "reach tile 15" in env.instruction


def test_gymnasium_adapter_invalid_text_plays_fallback_with_notice():
    env = lake()
    env.reset(seed=0)
    observation, _, _, _, info = env.step("jump over the lake")
    assert not info["valid_action"] and info["action_played"] == "go down"
    first, rest = observation.split("\n", 1)
    assert "'jump over the lake' is not a valid action" in first and "'go down' was played" in first
    assert rest == "You are on tile 4 of 16."
    strict = lake(fallback=None)
    strict.reset(seed=0)
    with pytest.raises(ValueError, match="not one of the actions"):
        strict.step("jump")


def test_gymnasium_adapter_argument_errors():
    with pytest.raises(ValueError, match="4 action names|3 action names"):
        GymnasiumTextEnv(gymnasium.make("FrozenLake-v1"), LAKE_ACTIONS[:3], lambda o, e: str(o))
    with pytest.raises(ValueError, match="fallback_action"):
        GymnasiumTextEnv(gymnasium.make("FrozenLake-v1"), LAKE_ACTIONS, lambda o, e: str(o), fallback_action="fly")
    with pytest.raises(TypeError, match="Discrete"):
        GymnasiumTextEnv(gymnasium.make("Pendulum-v1"), LAKE_ACTIONS, lambda o, e: str(o))


@pytest.mark.parametrize(
    "text, expected",
    [
        ("turn left", 0),
        ("  Turn Left. ", 0),
        ("I will go forward now", 2),
        ("pick up the key, then turn right", 3),  # the first action named wins
        ("toggle", 5),
        ("fly", None),
        ("", None),
    ],
)
def test_parse_action(text, expected):
    actions = ["turn left", "turn right", "go forward", "pick up", "drop", "toggle"]
    assert parse_action(text, actions) == expected


def test_resolve_action_and_action_set_validation():
    assert resolve_action("drop", ["drop", "toggle"], None) == (0, True)
    assert resolve_action("??", ["drop", "toggle"], "toggle") == (1, False)
    with pytest.raises(ValueError, match="empty"):
        validate_action_set([])
    with pytest.raises(ValueError, match="non-empty strings"):
        validate_action_set(["go", " "])
    with pytest.raises(ValueError, match="duplicate"):
        validate_action_set(["go", "Go."])


def test_registry_custom_env_and_unknown_ids():
    register_env("test/lake", lambda **kw: lake(**kw))
    assert "test/lake" in list_envs()
    assert make_env("test/lake").env_id == "lake"
    with pytest.raises(ValueError, match="babyai/goto"):
        make_env("babyai/gotoo")
    with pytest.raises(ValueError, match="unknown environment id"):
        make_env("nothing-like-it")
    assert {"babyai/goto", "keydoor", "babaisai/goto_win"} <= set(list_envs())


def test_gymnasium_view_of_a_text_env():
    import ricol_trl.envs.keydoor  # noqa: F401  (registers its Gymnasium id)

    env = gymnasium.make("ricol_trl/KeyDoor-Text-v0")
    observation, info = env.reset(seed=0)
    assert isinstance(observation, str) and info["mission"] and info["instruction"]
    observation, reward, terminated, truncated, info = env.step(0)  # index into the action set
    assert info["action_played"] == "go left"
    assert env.action_space.n == 2


# ------------------------------------------------------------------------------ check_text_env
@pytest.mark.parametrize("env_id", list_envs())
def test_every_registered_environment_passes_check_text_env(env_id):
    env = make_env(env_id)
    # BabaIsAI restarts a level's step count when the YOU rule breaks (BALROG's rule), which random
    # play in the make_you levels does: an episode can then outlast one level's 100 steps
    cap = 1000 if "make_you" in env_id else None
    try:
        check_text_env(env, seeds=(0, 1), max_episode_steps=cap)
    finally:
        env.close()


class _Sloppy:
    """A text environment that forgets rules the rollout relies on, one at a time."""

    actions = ["go left", "go right"]
    mission = "reach the end"
    instruction = "Your goal: reach the end. Actions: go left, go right."

    def __init__(self, forget: str):
        self.forget, self.t, self.started = forget, 0, False

    def reset(self, seed=None):
        self.t, self.started = 0, True
        observation = f"start {random.random()}" if self.forget == "determinism" else "start"
        return observation, {"state": {"t": 0}}

    def step(self, action):
        if not self.started and self.forget != "order":
            raise RuntimeError("call reset() before step()")
        if self.t >= 3 and self.forget != "after_end":
            raise RuntimeError("the episode is over")
        valid = action in self.actions
        self.t += 1
        text = "moved" if valid or self.forget == "notice" else f"'{action}' is not a valid action"
        return text, 0.0, False, self.t >= 3, {"valid_action": valid, "action_played": action if valid else "go left"}

    def close(self):
        pass


@pytest.mark.parametrize("forget, message", [
    ("order", "step before reset must raise"),
    ("determinism", "reset must be deterministic"),
    ("notice", "must say the answer was not a valid action"),
    ("after_end", "step after the episode ended must raise"),
])
def test_check_text_env_names_the_broken_rule(forget, message):
    check_text_env(_Sloppy("none"))
    with pytest.raises(TextEnvCheckError, match=message):
        check_text_env(_Sloppy(forget))


# ------------------------------------------------------------------------------------- wrappers
def test_order_enforcing_and_time_limit_wrap_any_text_env():
    from ricol_trl.envs import OrderEnforcing, TimeLimit
    from ricol_trl.envs.keydoor import KeyDoorEnv

    raw = KeyDoorEnv(max_steps=6)
    env = OrderEnforcing(raw)
    assert env.unwrapped is raw and env.actions == raw.actions and env.max_steps == 6 and env.env_id == "keydoor"
    with pytest.raises(RuntimeError, match="call reset"):
        env.step("go left")
    env.reset(seed=0)
    for _ in range(6):
        *_, terminated, truncated, _ = env.step("go right")
    assert truncated and not terminated
    with pytest.raises(RuntimeError, match="episode is over"):
        env.step("go right")
    env.reset(seed=0)            # a new episode may step again
    env.step("go left")
    # TimeLimit: truncated after its cap, on top of the environment's own
    limited = TimeLimit(OrderEnforcing(KeyDoorEnv(max_steps=50)), max_episode_steps=3)
    limited.reset(seed=0)
    flags = [limited.step("go right")[3] for _ in range(3)]
    assert flags == [False, False, True] and limited.unwrapped.t == 3
    limited.reset(seed=1)        # and counts again from the next reset
    assert [limited.step("go right")[3] for _ in range(3)] == [False, False, True]
    with pytest.raises(ValueError, match="max_episode_steps"):
        TimeLimit(KeyDoorEnv(), 0)


def test_step_cap_reads_the_environments_own_cap():
    from ricol_trl.envs import step_cap
    from ricol_trl.envs.babyai import MAX_STEPS
    from ricol_trl.envs.keydoor import KeyDoorEnv

    assert step_cap("babyai/goto") == 64 and step_cap("babyai/pickup") == 64 and step_cap("babyai/open") == 128
    assert all(step_cap(f"babyai/{task}") == cap for task, cap in MAX_STEPS.items())
    assert step_cap("keydoor") == 21 and step_cap("keydoor", length=5) == 15 and step_cap("keydoor", max_steps=9) == 9
    assert step_cap("babaisai/goto_win") == 100
    with pytest.raises(ValueError, match=r"unknown environment id 'babyai/gotoo'.*Did you mean: babyai/goto"):
        step_cap("babyai/gotoo")
    # an instance (or a factory) is read, not built: its max_steps, or None without one
    assert step_cap(KeyDoorEnv(max_steps=6)) == 6 and step_cap(make_env("keydoor", length=4)) == 12
    assert step_cap(lake()) is None and step_cap(KeyDoorEnv) is None

    closed = []

    class Closing(KeyDoorEnv):
        def close(self):
            closed.append(self.max_steps)

    register_env("test/capped", lambda **kw: Closing(**kw))
    assert step_cap("test/capped", max_steps=7) == 7 and closed == [7]   # an id's environment is built, read, closed
    assert step_cap(Closing(max_steps=8)) == 8 and closed == [7]         # an instance given is left open

    class Factory:   # a factory with its cap as a class attribute
        max_steps = 30

        def __call__(self, **kwargs):
            raise AssertionError("step_cap builds nothing from a factory")

    assert step_cap(Factory) == 30 and step_cap(Factory()) == 30
