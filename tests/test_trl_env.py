"""Environments written for TRL's ``GRPOTrainer(environment_factory=...)`` play as text environments:
``TRLEnvironmentAdapter`` (its action set, observations, termination on ``done``, the reward read
from ``get_reward()`` at the episode's end however it ends, the refusal of tool arguments, tool
errors), ``as_text_env`` where specs become environments (rollout, ``make_env``), and one
``RICOLTrainer`` iteration on such an environment."""

from __future__ import annotations

import asyncio
import random
import re

import datasets
import pytest
from peft import LoraConfig

from ricol_trl import RICOLConfig, RICOLTrainer
from ricol_trl.envs import (
    OrderEnforcing,
    TextEnv,
    TimeLimit,
    TRLEnvironmentAdapter,
    as_text_env,
    check_text_env,
    make_env,
    register_env,
)
from ricol_trl.models import make_tiny_model
from ricol_trl.rollout import Decision, RolloutSettings, collect_rollouts

ACTIONS = ["decrement", "increment", "submit"]   # the tool methods, sorted by name as TRL lists them


class CounterGame:
    """Bring the counter to the target number and submit it."""

    def __init__(self):
        self.reward_reads = 0

    def reset(self, seed: int | None = None, **kwargs) -> str:
        self.target = random.Random(seed).randint(1, 3)
        self.count = 0
        self.done = False
        return f"The counter is at 0. The target is {self.target}."

    def increment(self) -> str:
        """Add one to the counter.

        Returns:
            The new value of the counter.
        """
        self.count += 1
        return f"The counter is at {self.count}."

    def decrement(self) -> str:
        """Subtract one from the counter."""
        self.count -= 1
        return f"The counter is at {self.count}."

    def submit(self) -> str:
        """Submit the counter: this ends the game."""
        self.done = True
        return "Submitted."

    def get_reward(self) -> float:
        self.reward_reads += 1
        return float(self.count == self.target)

    def close(self) -> None:   # a lifecycle method, not an action
        self.closed = True

    def _clip(self) -> None:   # private: not an action
        self.count = max(self.count, 0)

    @property
    def distance(self) -> int:   # a property: not an action, and never evaluated to list the tools
        raise AssertionError("listing the tools must not evaluate properties")


class GuessGame(CounterGame):
    """The counter game with a tool that takes an argument."""

    def guess(self, number: int) -> str:
        """Guess the target."""
        self.done = True
        return "right" if number == self.target else "wrong"


class Always:
    """A policy that always names ``action``."""

    def __init__(self, action: str):
        self.action = action

    def act(self, prompts, action_sets, greedy=False):
        return [Decision(self.action, actions.index(self.action), [0.0] * len(actions)) for actions in action_sets]


def target_of(seed: int) -> int:
    return random.Random(seed).randint(1, 3)


def play(env, actions, seed=0):
    env.reset(seed=seed)
    return [env.step(action) for action in actions]


# --------------------------------------------------------------------------------- the action set
def test_the_actions_are_the_public_methods_without_arguments_sorted_by_name():
    env = TRLEnvironmentAdapter(CounterGame())
    assert env.actions == ACTIONS
    assert env.action_descriptions == ["Subtract one from the counter.", "Add one to the counter.",
                                       "Submit the counter: this ends the game."]
    assert env.env_id == "CounterGame" and env.fallback_action == "decrement"
    assert env.mission == "Bring the counter to the target number and submit it"   # the class docstring
    assert env.instruction == ("Your goal: Bring the counter to the target number and submit it.\nActions:\n"
                               "- decrement: Subtract one from the counter.\n- increment: Add one to the counter.\n"
                               "- submit: Submit the counter: this ends the game.")
    assert TRLEnvironmentAdapter(CounterGame(), mission="reach 3", env_id="counter").instruction.startswith(
        "Your goal: reach 3.\n")


def test_explicit_actions_keep_their_order_and_skip_the_others():
    env = TRLEnvironmentAdapter(GuessGame(), actions=["submit", "increment"])
    assert env.actions == ["submit", "increment"] and env.fallback_action == "submit"


def test_a_tool_method_with_arguments_is_refused_naming_it_and_the_fix():
    with pytest.raises(ValueError, match=r"GuessGame\.guess\(\) takes the argument\(s\) number: tool methods with "
                                         r"arguments are not supported.*ignore_methods_with_arguments=True.*actions="):
        TRLEnvironmentAdapter(GuessGame())
    assert TRLEnvironmentAdapter(GuessGame(), ignore_methods_with_arguments=True).actions == ACTIONS
    with pytest.raises(ValueError, match=r"GuessGame\.guess\(\) takes the argument\(s\) number: tool arguments are "
                                         r"not supported"):
        TRLEnvironmentAdapter(GuessGame(), actions=["guess", "submit"])


def test_unusable_action_lists_and_environments_are_refused():
    with pytest.raises(ValueError, match=r"actions: 'jump' is not a public tool method of CounterGame"):
        TRLEnvironmentAdapter(CounterGame(), actions=["jump"])
    with pytest.raises(ValueError, match=r"actions: 'get_reward' is not a public tool method"):
        TRLEnvironmentAdapter(CounterGame(), actions=["get_reward"])
    with pytest.raises(ValueError, match=r"fallback_action 'jump' is not one of the actions"):
        TRLEnvironmentAdapter(CounterGame(), fallback_action="jump")

    class OnlyArguments:
        def reset(self, **kwargs):
            return "go"

        def move(self, direction: str) -> str:
            return direction

    with pytest.raises(ValueError, match=r"OnlyArguments has no public method without required arguments to play as "
                                         r"an action \(move take arguments\)"):
        TRLEnvironmentAdapter(OnlyArguments(), ignore_methods_with_arguments=True)
    with pytest.raises(TypeError, match=r"has no reset\(\) method"):
        TRLEnvironmentAdapter(object())


# ------------------------------------------------------------------------ observations and the end
def test_observations_are_what_reset_and_the_tools_return():
    env = TRLEnvironmentAdapter(CounterGame())
    assert env.reset(seed=3) == (f"The counter is at 0. The target is {target_of(3)}.", {})
    observation, reward, terminated, truncated, info = env.step("increment")
    assert (observation, reward, terminated, truncated) == ("The counter is at 1.", 0.0, False, False)
    assert info == {"action_played": "increment", "valid_action": True}
    # text naming no action plays the fallback (the first action) and says so
    observation, _, _, _, info = env.step("jump over the moon")
    assert observation == ("Your previous output 'jump over the moon' is not a valid action, so 'decrement' was "
                           "played instead.\nThe counter is at 0.")
    assert info["valid_action"] is False and info["action_played"] == "decrement"

    class Quiet:
        """Say nothing."""

        def reset(self):          # no seed parameter: called without one
            return None

        def wait(self):
            return None

        def count(self):
            return 7

    env = TRLEnvironmentAdapter(Quiet())
    assert env.reset(seed=0) == ("", {})
    assert env.step("wait")[0] == "" and env.step("count")[0] == "7"


def test_done_terminates_with_get_reward_read_once_at_the_end():
    game = CounterGame()
    env = TRLEnvironmentAdapter(game)
    target = target_of(0)
    steps = play(env, ["increment"] * target + ["submit"])
    assert [s[1] for s in steps] == [0.0] * target + [1.0]
    assert [s[2] for s in steps] == [False] * target + [True] and not any(s[3] for s in steps)
    assert steps[-1][4]["success"] is True and all("success" not in s[4] for s in steps[:-1])
    assert game.reward_reads == 1   # once per episode, as TRL calls it once per rollout

    steps = play(env, ["increment"] * (target + 1) + ["submit"])
    assert [s[1] for s in steps] == [0.0] * (target + 2) and steps[-1][2] is True
    assert steps[-1][4]["success"] is False and game.reward_reads == 2


def test_the_adapters_step_cap_truncates_and_reads_the_reward_then():
    game = CounterGame()
    env = TRLEnvironmentAdapter(game, max_steps=3)
    for seed in range(6):
        target = target_of(seed)
        # the counter passes the target and leaves it: the reward is read at the end, not on the way
        steps = play(env, ["increment"] * 3, seed=seed)
        assert [s[3] for s in steps] == [False, False, True] and not any(s[2] for s in steps)
        assert [s[1] for s in steps] == [0.0, 0.0, float(target == 3)]
        assert steps[-1][4]["success"] is (target == 3)
    assert game.reward_reads == 6


def test_a_step_cap_outside_the_adapter_reads_the_reward_on_the_step_it_cuts():
    game = CounterGame()
    for wrap in (lambda e: TimeLimit(e, 2), lambda e: TimeLimit(OrderEnforcing(e), 2)):
        for seed in range(6):
            env = wrap(TRLEnvironmentAdapter(game))
            steps = play(env, ["increment", "increment"], seed=seed)
            assert [s[3] for s in steps] == [False, True]
            assert [s[1] for s in steps] == [0.0, float(target_of(seed) == 2)]
            assert steps[-1][4]["success"] is (target_of(seed) == 2)
    assert game.reward_reads == 12
    # the adapter's own cap came first: TimeLimit adds nothing
    env = TimeLimit(TRLEnvironmentAdapter(game, max_steps=1), 1)
    assert play(env, ["decrement"], seed=0)[-1][1] == 0.0 and game.reward_reads == 13


def test_step_outside_an_episode_raises():
    env = TRLEnvironmentAdapter(CounterGame())
    with pytest.raises(RuntimeError, match=r"call reset\(\) before step\(\)"):
        env.step("increment")
    play(env, ["submit"])
    with pytest.raises(RuntimeError, match="the episode is over"):
        env.step("increment")
    assert env.on_truncation() == (0.0, {})   # scored already: nothing more


def test_check_text_env_passes_on_a_trl_environment():
    check_text_env(TRLEnvironmentAdapter(CounterGame()), seeds=range(5))
    check_text_env(TRLEnvironmentAdapter(CounterGame(), max_steps=4), seeds=range(5))


# ------------------------------------------------------------------------------ tool errors, rewards
class Fragile(CounterGame):
    """The counter game whose `explode` tool raises."""

    def explode(self) -> str:
        """Raise."""
        raise ValueError("Game over")


def test_a_tool_error_is_the_next_observation_as_trl_shows_it():
    env = TRLEnvironmentAdapter(Fragile())
    env.reset(seed=0)
    observation, reward, terminated, truncated, info = env.step("explode")
    assert observation == "{'error': 'Game over'}" and (reward, terminated, truncated) == (0.0, False, False)
    assert info["tool_error"] == "ValueError: Game over"
    assert env.step("increment")[0] == "The counter is at 1."   # the episode goes on
    env = TRLEnvironmentAdapter(Fragile(), raise_tool_errors=True)
    env.reset(seed=0)
    with pytest.raises(ValueError, match="Game over"):
        env.step("explode")


def test_reward_fn_success_attribute_no_reward_and_a_bad_reward():
    class Scored(CounterGame):
        """Counter."""

        success = True

        def get_reward(self):
            return -1.0

    env = TRLEnvironmentAdapter(Scored(), reward_fn=lambda game: 10.0 * game.count)
    assert play(env, ["increment", "submit"])[-1][1:3] == (10.0, True)
    last = play(TRLEnvironmentAdapter(Scored()), ["submit"])[-1]
    assert last[1] == -1.0 and last[4]["success"] is True   # the environment's own success flag

    class Unscored:
        """No reward."""

        def reset(self):
            self.done = False

        def stop(self):
            self.done = True

    assert play(TRLEnvironmentAdapter(Unscored()), ["stop"])[-1][1:3] == (0.0, True)
    env = TRLEnvironmentAdapter(CounterGame(), reward_fn=lambda game: float("nan"))
    env.reset(seed=0)
    with pytest.raises(ValueError, match=r"CounterGame: the episode's reward must be a finite number, got nan from "
                                         r"reward_fn"):
        env.step("submit")


def test_async_methods_run_on_one_event_loop_even_inside_a_running_one():
    class AsyncGame:
        """Async."""

        async def reset(self, seed=None):
            self.loop, self.done = asyncio.get_running_loop(), False   # e.g. a client session opened here
            return "ready"

        async def finish(self) -> str:
            """Finish."""
            await asyncio.sleep(0)
            self.done = True
            return "finished" if asyncio.get_running_loop() is self.loop else "another loop"

        async def get_reward(self) -> float:
            return 0.5

    env = TRLEnvironmentAdapter(AsyncGame())
    assert env.reset(seed=0)[0] == "ready"
    assert env.step("finish")[:3] == ("finished", 0.5, True)

    async def inside_a_loop():   # a notebook: a loop already runs in this thread
        env.reset(seed=1)
        return env.step("finish")[:3]

    assert asyncio.run(inside_a_loop()) == ("finished", 0.5, True)
    env.close()
    assert env._loop is None


# ------------------------------------------------------------------ where specs become environments
def test_as_text_env_wraps_only_what_is_not_a_text_env():
    class Line(TextEnv):
        mission, actions = "walk", ["go"]

    line = Line()
    assert as_text_env(line) is line
    wrapped = as_text_env(CounterGame(), max_steps=5)
    assert isinstance(wrapped, TRLEnvironmentAdapter) and wrapped.max_steps == 5
    with pytest.raises(TypeError, match=r"got the class CounterGame, not an instance: call it \(CounterGame\(\)\)"):
        as_text_env(CounterGame)
    with pytest.raises(TypeError, match=r"int is not an environment"):
        as_text_env(3)


def test_make_env_wraps_a_registered_trl_environment():
    from ricol_trl.envs import _CUSTOM

    register_env("test/counter-game", CounterGame)
    try:
        env = make_env("test/counter-game")
        assert isinstance(env, OrderEnforcing) and isinstance(env.unwrapped, TRLEnvironmentAdapter)
        assert env.actions == ACTIONS and env.env_id == "CounterGame"
    finally:
        _CUSTOM.pop("test/counter-game")


@pytest.mark.parametrize("spec", [CounterGame, lambda: CounterGame(), CounterGame()], ids=["class", "factory", "instance"])
def test_rollouts_record_the_actions_and_the_reward_read_at_the_step_cap(spec):
    rows = collect_rollouts(Always("increment"), spec, num_episodes=4, num_envs=2, seed=0,
                            settings=RolloutSettings(max_episode_steps=2, progress=False))
    assert len(rows) == 8
    for episode in sorted(set(rows["episode_id"])):
        steps = [r for r in rows if r["episode_id"] == episode]
        reward = float(target_of(steps[0]["seed"]) == 2)
        assert [r["actions"] for r in steps] == [ACTIONS, ACTIONS] and [r["action_played"] for r in steps] == ["increment"] * 2
        assert steps[0]["env_id"] == "CounterGame"
        # each slot plays its own environment: an instance is copied for the second slot
        assert [r["next_observation"] for r in steps] == ["The counter is at 1.", "The counter is at 2."]
        assert [r["reward"] for r in steps] == [0.0, reward] and [r["return_to_go"] for r in steps] == [reward, reward]
        assert steps[-1]["truncated"] and steps[-1]["episode_success"] is (reward > 0)
    assert 0 < sum(rows["episode_success"]) < 4   # both outcomes occur on these seeds


def test_an_instance_that_cannot_be_copied_is_refused_naming_the_fix():
    game = CounterGame()
    game.lock = __import__("threading").Lock()   # not deep-copyable
    with pytest.raises(TypeError, match=r"CounterGame plays in several slots.*give its class or a factory"):
        collect_rollouts(Always("increment"), game, num_episodes=2, num_envs=2,
                         settings=RolloutSettings(max_episode_steps=2, progress=False))
    rows = collect_rollouts(Always("increment"), game, num_episodes=2, num_envs=1,
                            settings=RolloutSettings(max_episode_steps=2, progress=False))
    assert len(rows) == 4


def test_the_rollout_closes_what_it_built_not_the_instance_it_was_given():
    game = CounterGame()
    collect_rollouts(Always("increment"), game, num_episodes=2, num_envs=2,
                     settings=RolloutSettings(max_episode_steps=1, progress=False))
    assert not hasattr(game, "closed") and game.reward_reads == 1   # played one episode, still open
    built = []

    class Recorded(CounterGame):
        def __init__(self):
            super().__init__()
            built.append(self)

    collect_rollouts(Always("increment"), Recorded, num_episodes=2, num_envs=2,
                     settings=RolloutSettings(max_episode_steps=1, progress=False))
    assert len(built) == 2 and all(g.closed for g in built)


# ------------------------------------------------------------------------------------- the trainer
@pytest.mark.parametrize("spec", [CounterGame, CounterGame()], ids=["class", "instance"])
def test_one_trainer_iteration_on_a_trl_environment(tmp_path, spec):
    model, tokenizer = make_tiny_model()
    args = RICOLConfig(output_dir=str(tmp_path / "out"), num_iterations=1, episodes_per_iteration=4, num_envs=2,
                       updates_per_iteration=1, max_episode_steps=4, per_device_train_batch_size=2, eval_episodes=2,
                       advantage_estimator="monte_carlo", loss_type="token_awr", learning_rate=5e-3,
                       disable_tqdm=True, use_cpu=True, seed=0)
    trainer = RICOLTrainer(model, args=args, env=spec, processing_class=tokenizer,
                           peft_config=LoraConfig(r=4, lora_alpha=8, target_modules="all-linear", lora_dropout=0.0))
    trainer.train()
    rows = datasets.load_from_disk(str(tmp_path / "out/trajectories/iteration-0000/rows"))
    assert len(set(rows["episode_id"])) == 4 and set(rows["env_id"]) == {"CounterGame"}
    assert all(actions == ACTIONS for actions in rows["actions"]) and set(rows["action_played"]) <= set(ACTIONS)
    won = []
    for episode in sorted(set(rows["episode_id"])):
        steps = sorted((r for r in rows if r["episode_id"] == episode), key=lambda r: r["step"])
        # replay the episode: the reward of its last step is get_reward() at its end, every other is 0
        target = int(re.search(r"target is (\d)", steps[0]["observation"]).group(1))
        count, submitted = 0, False
        for row in steps:
            count += {"increment": 1, "decrement": -1}.get(row["action_played"], 0)
            submitted = row["action_played"] == "submit"
            if submitted:
                break
        reward = float(count == target)
        assert [r["reward"] for r in steps] == [0.0] * (len(steps) - 1) + [reward]
        assert steps[0]["return_to_go"] == reward and steps[-1]["episode_success"] is (reward > 0)
        assert steps[-1]["terminated"] is submitted and steps[-1]["truncated"] is (not submitted)
        assert len(steps) == 4 or submitted
        won.append(reward > 0)
    assert any(won) and not all(won)   # these seeds give both outcomes: the reward reached the rows
    assert trainer.iteration_records()[0]["success_rate"] == sum(won) / len(won)
    assert trainer.state.global_step == 1
