import json

import datasets
import pytest
import torch

from ricol_trl.envs import make_env
from ricol_trl.models import make_tiny_model
from ricol_trl.prompts import DEFAULT_HISTORY_WINDOW, FEEDBACK_HEADER, ConversationPrompter, WindowedPrompter
from ricol_trl.rollout import (Decision, GenerationPolicy, RandomPolicy, RolloutSettings, ScoringPolicy, collect_rollouts,
                               run_rollouts)
from ricol_trl.scoring import uniform_logprobs
from ricol_trl.trajectories import (
    FEATURES,
    SCHEMA_VERSION,
    TrajectorySchemaError,
    episodes,
    load_trajectories,
    summarize,
    validate_trajectories,
)


#: the paper's BabyAI prompt: the last two steps besides the observation
TWO_STEPS = WindowedPrompter(history_window=2)
QUIET = RolloutSettings(progress=False)


@pytest.fixture(scope="module")
def tiny():
    return make_tiny_model(seed=0)


@pytest.fixture(scope="module")
def babyai_rollout(tiny):
    model, tokenizer = tiny
    policy = ScoringPolicy(model, tokenizer, seed=0)
    return collect_rollouts(policy, "babyai/goto", num_episodes=5, num_envs=3, seed=10, prompter=TWO_STEPS, settings=QUIET)


def test_rollout_schema_and_episode_structure(babyai_rollout):
    ds = babyai_rollout
    validate_trajectories(ds)
    assert ds.features == FEATURES
    groups = episodes(ds)
    assert len(groups) == 5
    assert sorted(set(ds["seed"])) == [10, 11, 12, 13, 14]
    for rows in groups.values():
        steps = [ds[r] for r in rows]
        assert [s["step"] for s in steps] == list(range(len(steps)))
        last = steps[-1]
        assert last["terminated"] or last["truncated"]
        assert not any(s["terminated"] or s["truncated"] for s in steps[:-1])
        # consecutive rows chain: this step's next observation is the next step's observation
        for a, b in zip(steps, steps[1:]):
            assert a["next_observation"] == b["observation"]
        # return-to-go is the reward-sum from each step on (gamma = 1)
        total = 0.0
        for s in reversed(steps):
            total += s["reward"]
            assert s["return_to_go"] == pytest.approx(total, abs=1e-6)
        assert len({s["episode_success"] for s in steps}) == 1
        for s in steps:
            assert s["actions"] == ["turn left", "turn right", "go forward", "pick up", "drop", "toggle"]
            assert s["action"] == s["actions"][s["action_index"]]
            assert sum(torch.tensor(s["action_logprobs"]).exp()) == pytest.approx(1.0, abs=1e-4)
            state = json.loads(s["env_state"])
            assert "agent_pos" in state
            assert s["prompt"][0]["role"] == "system" and s["mission"] in s["prompt"][0]["content"]
            assert s["observation"] in s["prompt"][-1]["content"]


def test_history_window_in_prompts(babyai_rollout):
    ds = babyai_rollout
    row = next(r for r in ds if r["step"] == 4)
    # system + 2 past (user, assistant) pairs + current user message
    assert [m["role"] for m in row["prompt"]] == ["system", "user", "assistant", "user", "assistant", "user"]
    previous = [r for r in ds if r["episode_id"] == row["episode_id"] and r["step"] in (2, 3)]
    assert row["prompt"][2]["content"] == previous[0]["action_played"]
    assert row["prompt"][4]["content"] == previous[1]["action_played"]


def test_summary_matches_rows(babyai_rollout):
    summary = summarize(babyai_rollout)
    assert summary["episodes"] == 5
    lengths = [len(rows) for rows in episodes(babyai_rollout).values()]
    assert summary["mean_length"] == pytest.approx(sum(lengths) / 5)
    assert 0.0 <= summary["success_rate"] <= 1.0
    assert summary["invalid_action_rate"] == 0.0


def test_rollouts_are_reproducible(tiny):
    model, tokenizer = tiny
    runs = [
        collect_rollouts(ScoringPolicy(model, tokenizer, seed=7), "keydoor", num_episodes=3, num_envs=2, prompter=TWO_STEPS,
                         settings=QUIET)
        for _ in range(2)
    ]
    assert runs[0]["action"] == runs[1]["action"]
    assert runs[0]["action_logprobs"] == runs[1]["action_logprobs"]


def test_greedy_rollout_takes_argmax(tiny):
    model, tokenizer = tiny
    ds = collect_rollouts(ScoringPolicy(model, tokenizer), "keydoor", num_episodes=2, num_envs=2, prompter=TWO_STEPS,
                          settings=RolloutSettings(greedy=True, progress=False))
    for row in ds:
        lp = row["action_logprobs"]
        assert row["action_index"] == max(range(len(lp)), key=lp.__getitem__)


def test_random_policy_solves_some_keydoor_episodes_and_rewards_match_env():
    ds = collect_rollouts(RandomPolicy(seed=1), "keydoor", num_episodes=40, num_envs=8, env_kwargs={"length": 4},
                          settings=QUIET)
    summary = summarize(ds)
    assert 0.0 < summary["success_rate"] < 1.0
    for rows in episodes(ds).values():
        last = ds[rows[-1]]
        assert last["episode_success"] == (last["reward"] > 0)


def test_mixed_env_specs_and_factories(tiny):
    model, tokenizer = tiny
    specs = ["keydoor", lambda: make_env("babyai/pickup")]
    ds = collect_rollouts(ScoringPolicy(model, tokenizer), specs, num_episodes=4, num_envs=4, prompter=TWO_STEPS,
                          settings=RolloutSettings(max_episode_steps=5, progress=False))
    env_ids = {r["episode_id"]: r["env_id"] for r in ds}
    assert sorted(env_ids.values()) == ["babyai/pickup", "babyai/pickup", "keydoor", "keydoor"]
    for rows in episodes(ds).values():
        assert len(rows) <= 5


def test_feedback_fn_goes_into_prompt(tiny):
    model, tokenizer = tiny
    ds = collect_rollouts(
        ScoringPolicy(model, tokenizer), "keydoor", num_episodes=1, num_envs=1,
        prompter=WindowedPrompter(history_window=2, feedback_fn=lambda ctx: f"step {ctx['step']}: go left"),
        settings=RolloutSettings(max_episode_steps=3, progress=False),
    )
    for row in ds:
        content = row["prompt"][-1]["content"]
        assert f"{FEEDBACK_HEADER}\nstep {row['step']}: go left" in content
        assert content.index("Observation:") < content.index(FEEDBACK_HEADER)


def test_generation_policy_free_text(tiny):
    model, tokenizer = tiny
    ds = collect_rollouts(GenerationPolicy(model, tokenizer, max_new_tokens=3), "babyai/goto", num_episodes=2,
                          num_envs=2, prompter=TWO_STEPS, settings=RolloutSettings(max_episode_steps=4, progress=False))
    validate_trajectories(ds)
    for row in ds:
        assert row["action_logprobs"] == []
        if not row["valid_action"]:
            assert row["action_played"] == "go forward" and row["action_index"] == -1
    # an invalid action shows the env's notice in the next observation (an untrained tiny model
    # with GenerationPolicy's default seed names no action in 3 tokens: there are invalid rows)
    invalid = [r for r in ds if not r["valid_action"]]
    assert invalid
    assert all("not a valid action" in r["next_observation"] for r in invalid)


def test_invalid_arguments():
    with pytest.raises(ValueError, match="num_episodes"):
        collect_rollouts(RandomPolicy(), "keydoor", num_episodes=0)
    with pytest.raises(ValueError, match="seeds"):
        collect_rollouts(RandomPolicy(), "keydoor", num_episodes=2, seeds=[1])
    with pytest.raises(ValueError, match="unknown environment id"):
        collect_rollouts(RandomPolicy(), "babyai/gotoo", num_episodes=1, settings=QUIET)


def test_settings_are_checked_when_made_naming_the_fix():
    with pytest.raises(ValueError, match="stop_on_repeat needs greedy=True"):
        RolloutSettings(stop_on_repeat=True)
    with pytest.raises(ValueError, match="max_episode_steps must be None .* or >= 1, got 0"):
        RolloutSettings(max_episode_steps=0)
    with pytest.raises(ValueError, match=r"gamma must be in \[0, 1\]"):
        RolloutSettings(gamma=1.5)
    with pytest.raises(ValueError, match="max_env_failures must be >= 0"):
        RolloutSettings(max_env_failures=-1)
    with pytest.raises(ValueError, match="history_window must be an integer >= 0"):
        WindowedPrompter(history_window=-1)
    settings = RolloutSettings(greedy=True, stop_on_repeat=True)
    with pytest.raises(AttributeError):   # frozen: a value, shared safely between calls
        settings.greedy = False
    with pytest.raises(TypeError, match="prompter must have a prompt"):
        collect_rollouts(RandomPolicy(), "keydoor", num_episodes=1, prompter=2, settings=QUIET)
    with pytest.raises(TypeError, match="settings must be a RolloutSettings"):
        collect_rollouts(RandomPolicy(), "keydoor", num_episodes=1, settings={"greedy": True})
    with pytest.raises(TypeError):   # the knobs are the settings' now, and everything after num_episodes is a keyword
        collect_rollouts(RandomPolicy(), "keydoor", 1, greedy=True)
    with pytest.raises(TypeError):
        collect_rollouts(RandomPolicy(), "keydoor", 1, 8)


def test_the_default_prompt_is_the_observation_alone():
    rows = collect_rollouts(RandomPolicy(seed=0), "keydoor", num_episodes=1, settings=RolloutSettings(max_episode_steps=3,
                                                                                                        progress=False))
    assert DEFAULT_HISTORY_WINDOW == 0 and [len(r["prompt"]) for r in rows] == [2, 2, 2]
    two = collect_rollouts(RandomPolicy(seed=0), "keydoor", num_episodes=1, prompter=TWO_STEPS,
                           settings=RolloutSettings(max_episode_steps=3, progress=False))
    assert [len(r["prompt"]) for r in two] == [2, 4, 6] and two["action"] == rows["action"]


def test_progress_bar_counts_episodes(capsys):
    collect_rollouts(RandomPolicy(), "keydoor", num_episodes=3, num_envs=2, settings=RolloutSettings(progress=True))
    err = capsys.readouterr().err
    assert "episodes" in err and "3/3" in err


# ---------------------------------------------------------------- dataset round trip & validation


def test_save_load_round_trip(babyai_rollout, tmp_path):
    path = tmp_path / "trajectories"
    babyai_rollout.save_to_disk(str(path))
    loaded = load_trajectories(str(path))
    assert loaded.to_list() == babyai_rollout.to_list()
    babyai_rollout.to_parquet(str(tmp_path / "t.parquet"))
    from_parquet = load_trajectories(str(tmp_path / "t.parquet"))
    assert from_parquet["action"] == babyai_rollout["action"]
    assert from_parquet["prompt"] == babyai_rollout["prompt"]


def test_validator_rejects_missing_column(babyai_rollout):
    with pytest.raises(TrajectorySchemaError, match=r"missing column\(s\) \['reward'\]"):
        validate_trajectories(babyai_rollout.remove_columns("reward"))


def test_validator_rejects_mistyped_column(babyai_rollout):
    broken = babyai_rollout.cast_column("reward", datasets.Value("string"))
    with pytest.raises(TrajectorySchemaError, match="column 'reward' has type string, expected float32"):
        validate_trajectories(broken)


def test_validator_rejects_newer_schema(babyai_rollout):
    newer = babyai_rollout.map(lambda r: {"schema_version": SCHEMA_VERSION + 1})
    with pytest.raises(TrajectorySchemaError, match="newer than this library"):
        validate_trajectories(newer)


def test_validator_rejects_step_gaps(babyai_rollout):
    gap = babyai_rollout.filter(lambda r: r["step"] != 1)
    with pytest.raises(TrajectorySchemaError, match="has steps"):
        validate_trajectories(gap)


def test_validator_accepts_extra_columns_and_rejects_non_datasets(babyai_rollout):
    validate_trajectories(babyai_rollout.add_column("feedback", [""] * len(babyai_rollout)))
    with pytest.raises(TrajectorySchemaError, match="datasets.Dataset"):
        validate_trajectories(babyai_rollout.to_list())


def test_push_to_hub_and_load_back(babyai_rollout, fake_hub):
    """A trajectory dataset pushed over real HTTP to a local fake Hub loads back validated."""
    babyai_rollout.push_to_hub("user/goto-trajectories")
    files = fake_hub.files("user/goto-trajectories", repo_type="dataset")
    assert any(name.endswith(".parquet") for name in files)
    assert not fake_hub.unhandled
    loaded = load_trajectories("user/goto-trajectories")
    assert loaded.to_list() == babyai_rollout.to_list()


class _FlakyKeyDoor:
    """A key-door env that raises in reset for some seeds and in step at a given step for others."""

    def __init__(self, bad_reset=(), bad_step=()):
        from ricol_trl.envs import make_env

        self.inner = make_env("keydoor")
        self.bad_reset, self.bad_step = set(bad_reset), set(bad_step)
        self.seed, self.steps = None, 0

    def __getattr__(self, name):
        return getattr(self.inner, name)

    def reset(self, seed=None):
        if seed in self.bad_reset:
            raise OSError(f"simulator crashed at reset (seed {seed})")
        self.seed, self.steps = seed, 0
        return self.inner.reset(seed=seed)

    def step(self, action):
        self.steps += 1
        if self.seed in self.bad_step and self.steps == 2:
            raise RuntimeError("simulator crashed mid-episode")
        return self.inner.step(action)


def test_an_environment_that_raises_loses_only_that_episode():
    factory = lambda: _FlakyKeyDoor(bad_reset={1}, bad_step={3})  # noqa: E731
    with pytest.warns(UserWarning, match="dropped"):
        rollout = run_rollouts(RandomPolicy(seed=0), factory, num_episodes=5, num_envs=2, seed=0,
                               settings=RolloutSettings(max_episode_steps=4, progress=False))
    ds = rollout.rows
    assert sorted((d.episode, d.seed) for d in rollout.dropped) == [(1, 1), (3, 3)] and rollout.fallbacks == 0
    assert "OSError" in rollout.dropped[0].error or "RuntimeError" in rollout.dropped[0].error
    seeds = sorted(set(ds["seed"]))
    assert 1 not in seeds and 3 not in seeds
    assert len(seeds) == 5               # replacement episodes keep the quota
    for rows in episodes(ds).values():   # no half episode of a failed env is kept
        steps = [ds[r]["step"] for r in rows]
        assert steps == list(range(len(steps)))
        assert ds[rows[-1]]["terminated"] or ds[rows[-1]]["truncated"]


def test_too_many_environment_failures_stop_with_a_clear_error():
    factory = lambda: _FlakyKeyDoor(bad_reset=set(range(100)))  # noqa: E731
    with pytest.warns(UserWarning), pytest.raises(RuntimeError, match="max_env_failures=2"):
        collect_rollouts(RandomPolicy(seed=0), factory, num_episodes=3, num_envs=1,
                         settings=RolloutSettings(max_env_failures=2, progress=False))


class _ObservationPolicy:
    """A deterministic Markov policy: the action is a function of the observation text alone."""

    def act(self, prompts, action_sets, greedy: bool = False):
        decisions = []
        for prompt, actions in zip(prompts, action_sets):
            text = prompt[-1]["content"]
            index = 2 if "forward" in text.split("\n")[1] and "wall 1 step forward" not in text else len(text) % 2
            decisions.append(Decision(actions[index], index, uniform_logprobs(len(actions)).tolist()))
        return decisions


def test_stop_on_repeat_ends_greedy_cycles_with_the_outcome_of_playing_them_out():
    seeds = list(range(300, 312))
    kwargs = dict(num_episodes=len(seeds), num_envs=4, seeds=seeds, prompter=WindowedPrompter(history_window=0))
    full = collect_rollouts(_ObservationPolicy(), "babyai/goto", settings=RolloutSettings(greedy=True, progress=False), **kwargs)
    cut = collect_rollouts(_ObservationPolicy(), "babyai/goto", **kwargs,
                           settings=RolloutSettings(greedy=True, stop_on_repeat=True, progress=False))
    full_eps, cut_eps = episodes(full), episodes(cut)
    assert sorted(full_eps) == sorted(cut_eps)
    shorter = 0
    for episode in full_eps:
        a, b = full.select(full_eps[episode]), cut.select(cut_eps[episode])
        assert a["episode_success"][0] == b["episode_success"][0]
        assert sum(a["reward"]) == sum(b["reward"])
        assert b["action"] == a["action"][: len(b)]          # the same play, only cut short
        if len(b) < len(a):
            shorter += 1
            assert not b["episode_success"][0] and b["truncated"][-1] and len(a) == 64
    assert shorter > 0                                        # some episode did cycle, and was cut
    assert len(cut) < len(full)
    with pytest.raises(ValueError, match="greedy"):
        RolloutSettings(stop_on_repeat=True)


def test_conversation_prompts_grow_and_decisions_come_back(tiny):
    model, tokenizer = tiny
    policy = ScoringPolicy(model, tokenizer, seed=0)
    rollout = run_rollouts(policy, "keydoor", num_episodes=3, num_envs=2, prompter=ConversationPrompter(),
                           settings=RolloutSettings(max_episode_steps=4, keep_decisions=True, progress=False))
    rows = rollout.rows
    assert sorted(rollout.decisions) == sorted(set(rows["episode_id"]))
    for episode, decisions in rollout.decisions.items():
        steps = [r for r in rows if r["episode_id"] == episode]
        assert len(decisions) == len(steps)
        for step, (row, decision) in enumerate(zip(steps, decisions)):
            # the whole episode so far: system, then a user turn per step and an assistant turn per past action
            assert len(row["prompt"]) == 2 + 2 * step
            if step:
                assert row["prompt"][: len(steps[step - 1]["prompt"])] == steps[step - 1]["prompt"]
                assert row["prompt"][-2] == {"role": "assistant", "content": steps[step - 1]["action_played"]}
            assert decision.text == row["action"] and decision.token_ids == policy.scorer.completion_ids(row["action"])
            assert len(decision.token_logprobs) == len(decision.token_ids) and all(lp <= 0 for lp in decision.token_logprobs)
    assert run_rollouts(policy, "keydoor", num_episodes=1, settings=QUIET).decisions == {}   # only when asked
    with pytest.raises(TypeError, match="feedback_fn"):   # the whole episode as one chat takes no feedback
        ConversationPrompter(feedback_fn=lambda c: "x")


def test_seed_interval_is_the_t_interval_of_the_seed_means():
    from ricol_trl.trajectories import seed_interval

    mean, low, high = seed_interval([0.4, 0.5, 0.6])   # sd 0.1, t(2) = 4.303
    assert mean == pytest.approx(0.5) and high - mean == pytest.approx(4.303 * 0.1 / 3 ** 0.5, abs=1e-9)
    assert mean - low == pytest.approx(high - mean)
    mean, low, high = seed_interval([0.2, 0.4, 0.6, 0.8, 0.5])   # t(4) = 2.776 is wider than the normal 1.96
    sd = (sum((x - 0.5) ** 2 for x in [0.2, 0.4, 0.6, 0.8, 0.5]) / 4) ** 0.5
    assert high - mean == pytest.approx(2.776 * sd / 5 ** 0.5, abs=1e-9)
    assert seed_interval([0.45] * 5) == pytest.approx((0.45, 0.45, 0.45))   # no spread between seeds
    assert seed_interval([0.0, 0.0, 1.0])[1] == 0.0                           # clipped to [0, 1]
    with pytest.raises(ValueError, match="at least two seeds"):
        seed_interval([0.5])
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        seed_interval([0.5, 45.0])   # a percentage, not a rate


def test_paired_seed_difference_is_the_t_interval_of_the_per_seed_differences():
    from ricol_trl.trajectories import paired_seed_difference, seed_interval

    a, b = [0.50, 0.90, 0.73, 0.14, 0.98], [0.60, 0.90, 0.86, 0.13, 0.99]
    mean, low, high = paired_seed_difference(a, b)
    d = [x - y for x, y in zip(a, b)]
    sd = (sum((x - sum(d) / 5) ** 2 for x in d) / 4) ** 0.5
    assert mean == pytest.approx(sum(d) / 5) and high - mean == pytest.approx(2.776 * sd / 5 ** 0.5, abs=1e-9)
    assert low < mean < 0 < high
    # the seeds' shared spread cancels: the unpaired intervals are far wider than the paired one
    assert seed_interval(a)[2] - seed_interval(a)[1] > 4 * (high - low)
    # one condition better on every seed by the same margin: a point interval above 0
    assert paired_seed_difference([0.3, 0.6, 0.9], [0.2, 0.5, 0.8]) == pytest.approx((0.1, 0.1, 0.1))
    with pytest.raises(ValueError, match="two or more pairs"):
        paired_seed_difference([0.5, 0.6], [0.5])
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        paired_seed_difference([0.5, 60.0], [0.5, 0.6])


class _FixedPreferencePolicy:
    """Greedy on fixed log-probabilities, whatever it sees: "turn left" first, then the rest in order
    (a policy of the observation alone at its most stubborn: plain greedy play spins in place);
    with ``usable=k`` only the first k actions have a finite log-probability."""

    def __init__(self, usable: int | None = None):
        self.usable = usable

    def act(self, prompts, action_sets, greedy: bool = False):
        decisions = []
        for actions in action_sets:
            logprobs = [-0.1 - a if self.usable is None or a < self.usable else float("-inf") for a in range(len(actions))]
            decisions.append(Decision(actions[0], 0, logprobs))
        return decisions


def test_loop_escape_takes_the_best_action_least_tried_at_a_seen_observation():
    seeds = list(range(300, 306))
    kwargs = dict(num_episodes=len(seeds), num_envs=3, seeds=seeds, prompter=WindowedPrompter(history_window=0))
    plain = collect_rollouts(_FixedPreferencePolicy(), "babyai/goto", settings=RolloutSettings(greedy=True, progress=False),
                             **kwargs)
    escaped = collect_rollouts(_FixedPreferencePolicy(), "babyai/goto", **kwargs,
                               settings=RolloutSettings(greedy=True, loop_escape=True, progress=False))
    again = collect_rollouts(_FixedPreferencePolicy(), "babyai/goto", **kwargs,
                             settings=RolloutSettings(greedy=True, loop_escape=True, progress=False))
    assert set(plain["action"]) == {"turn left"}                  # plain greedy: spins until the cap
    assert escaped["action"] == again["action"]                   # still deterministic
    for rows in episodes(escaped).values():
        steps = [escaped[r] for r in rows]
        tries: dict[str, list[int]] = {}
        for row in steps:
            counts = tries.setdefault(row["observation"], [0] * len(row["actions"]))
            fewest = min(counts)
            # the most likely (lowest index here) of the actions taken least often at this observation
            assert row["action_index"] == counts.index(fewest)
            assert row["action"] == row["actions"][row["action_index"]]
            counts[row["action_index"]] += 1
        first_sights = {}
        for row in steps:
            first_sights.setdefault(row["observation"], row["action"])
        assert set(first_sights.values()) == {"turn left"}        # a first sight takes the argmax
    def visited(data):   # distinct (episode, pose) pairs: the spin visits 4 per episode
        return len({(r["seed"], json.dumps({k: v for k, v in json.loads(r["env_state"]).items() if k != "step"},
                                           sort_keys=True)) for r in data})

    assert set(escaped["action"]) > {"turn left"} and visited(escaped) > visited(plain)


def test_loop_escape_stops_on_a_repeated_state_and_memory_with_the_outcome_of_playing_it_out():
    seeds = list(range(300, 312))
    kwargs = dict(num_episodes=len(seeds), num_envs=4, seeds=seeds, prompter=WindowedPrompter(history_window=0))
    # the turns only: the agent stays on its cell, and its rounds at the four views come back into step
    policy = _FixedPreferencePolicy(usable=2)
    full = collect_rollouts(policy, "babyai/goto", **kwargs,
                            settings=RolloutSettings(greedy=True, loop_escape=True, progress=False))
    cut = collect_rollouts(policy, "babyai/goto", **kwargs,
                           settings=RolloutSettings(greedy=True, loop_escape=True, stop_on_repeat=True, progress=False))
    full_eps, cut_eps = episodes(full), episodes(cut)
    shorter = 0
    for episode in full_eps:
        a, b = full.select(full_eps[episode]), cut.select(cut_eps[episode])
        assert a["episode_success"][0] == b["episode_success"][0] and sum(a["reward"]) == sum(b["reward"])
        assert b["action"] == a["action"][: len(b)]          # the same play, only cut short
        if len(b) < len(a):
            shorter += 1
            assert not b["episode_success"][0] and b["truncated"][-1] and len(a) == 64
    assert shorter > 0
    # the repeated state alone is not enough: plain stop_on_repeat would cut the escaping agent far sooner
    plain_cut = collect_rollouts(policy, "babyai/goto", **kwargs,
                                 settings=RolloutSettings(greedy=True, stop_on_repeat=True, progress=False))
    assert len(plain_cut) < len(cut)


def test_loop_escape_is_checked_when_made():
    with pytest.raises(ValueError, match="loop_escape needs greedy=True"):
        RolloutSettings(loop_escape=True)
