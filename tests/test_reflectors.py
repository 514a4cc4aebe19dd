"""Tests of ricol_trl.reflectors: protocol, cache, dataset columns, the HF / OpenAI-compatible /
scripted / noisy reflectors."""

from __future__ import annotations

import asyncio
import json
import time

import pytest
from fake_openai import FakeOpenAI

from ricol_trl.envs import make_env
from ricol_trl.experts.babyai import BABYAI_ACTIONS, in_view, plan_babyai
from ricol_trl.reflectors import (
    DEFAULT_TEMPLATE,
    FEEDBACK_COLUMNS,
    BabyAIHindsightReflector,
    HFReflector,
    KeyDoorHindsightReflector,
    NoisyReflector,
    OpenAIReflector,
    PromptedReflector,
    Reflection,
    ReflectionCache,
    Reflector,
    hindsight_views,
    parse_episode_feedback,
    parse_feedback,
    reflect_dataset,
)
from ricol_trl.rollout import RandomPolicy, RolloutSettings, collect_rollouts
from ricol_trl.trajectories import FEATURES, episodes, state_json

# ---------------------------------------------------------------------------------------------
# Helpers
# ---------------------------------------------------------------------------------------------


def _rows(episode_id="e0", n=3, success=True):
    rows = []
    for t in range(n):
        rows.append(
            {
                "episode_id": episode_id,
                "env_id": "toy",
                "step": t,
                "mission": "reach the door",
                "observation": f"obs {t}\nline two",
                "next_observation": f"obs {t + 1}",
                "prompt": [{"role": "system", "content": "the rules"}, {"role": "user", "content": "?"}],
                "actions": ["left", "right"],
                "action": "left" if t % 2 == 0 else "right",
                "action_played": "left" if t % 2 == 0 else "right",
                "valid_action": True,
                "reward": 1.0 if (success and t == n - 1) else 0.0,
                "return_to_go": 1.0 if success else 0.0,
                "terminated": success and t == n - 1,
                "truncated": (not success) and t == n - 1,
                "episode_success": success,
                "env_state": "",
            }
        )
    return rows


class CountingReflector(Reflector):
    """Feedback 'ep/step/sample', counting the views it is asked about."""

    name = "counting"

    def __init__(self, deterministic=True, fail_steps=()):
        self.deterministic = deterministic
        self.fail_steps = set(fail_steps)
        self.calls = []

    def reflect_views(self, views, sample=0):
        self.calls.append(len(views))
        out = []
        for v in views:
            if v.step in self.fail_steps:
                out.append(Reflection(feedback=None, error="boom"))
            else:
                out.append(Reflection(feedback=f"{v.episode_id}/{v.step}/{sample}", raw=f"raw {v.step}"))
        return out


class FixedAnswers(PromptedReflector):
    """A prompted reflector whose 'model' returns fixed strings (tests parsing and raw)."""

    name = "fixed"

    def __init__(self, answers, **kwargs):
        super().__init__(**kwargs)
        self.answers = list(answers)
        self.seen = []

    def complete(self, requests, sample=0, max_tokens=None):
        self.seen.extend(requests)
        return [(self.answers[i % len(self.answers)], None) for i in range(len(requests))]


@pytest.fixture(scope="module")
def tiny():
    from ricol_trl.models import make_tiny_model

    return make_tiny_model(seed=0)


@pytest.fixture(scope="module")
def keydoor_ds():
    return collect_rollouts(RandomPolicy(3), "keydoor", num_episodes=4, num_envs=4,
                            settings=RolloutSettings(max_episode_steps=4, progress=False))


# ---------------------------------------------------------------------------------------------
# Protocol, views, parsing, prompt
# ---------------------------------------------------------------------------------------------


def test_hindsight_view_properties():
    views = hindsight_views([_rows(n=3), _rows("e1", n=2, success=False)])
    assert [len(v) for v in views] == [3, 2]
    v = views[0][1]
    assert (v.episode_id, v.step, v.mission, v.instruction) == ("e0", 1, "reach the door", "the rules")
    assert len(v.rows) == 2 and v.row["step"] == 1
    assert v.observation == "obs 1\nline two" and v.action == "right"
    assert v.future_actions == ["left"] and v.future_rewards == [1.0] and v.rewards == [0.0, 1.0]
    assert v.future_observations == ["obs 2", "obs 3"] and v.final_observation == "obs 3"
    assert v.success and v.terminated and not v.truncated and v.total_return == 1.0 and v.last_step == 2
    assert v.actions == ["left", "right"] and v.env_state is None
    failed = views[1][0]
    assert not failed.success and failed.truncated and failed.total_return == 0.0


def test_parse_feedback_fixed_strings():
    assert parse_feedback("Feedback: Turn left to face the key.") == "Turn left to face the key."
    assert parse_feedback("assistant\n**Feedback:** \"Go forward twice.\"<|im_end|>junk") == "Go forward twice."
    assert parse_feedback("<|im_start|>assistant\nReflection - pick up the key now.") == "pick up the key now."
    assert parse_feedback("'go forward' was right, not 'turn left'.") == "'go forward' was right, not 'turn left'."
    assert parse_feedback("Turn right.\nuser: what next?") == "Turn right."
    assert parse_feedback("  Feedback for step 3: go   left\n now. ") == "go left now."
    long = "Go left. " * 100
    cut = parse_feedback(long, max_chars=50)
    assert len(cut) <= 50 and cut.endswith(".")
    assert parse_feedback("word " * 200, max_chars=40).endswith("...")
    for garbage in (None, "", "   ", "<|im_end|>", "!!!! ???? 1234", "a", "x\x04\ufffd", "Feedback:"):
        assert parse_feedback(garbage) is None, garbage
    parsed = parse_episode_feedback("Step 0: go left.\nStep 1: **go right** now\n  and fast\nStep 2: ???\n<|im_end|>Step 3: no")
    assert parsed == {0: "go left.", 1: "go right now and fast"}


def test_prompt_contents_and_truncation():
    rows = _rows(n=20, success=False)
    view = hindsight_views([rows])[0][2]
    system, user = DEFAULT_TEMPLATE.messages(view)
    assert system["role"] == "system" and "Reflector" in system["content"]
    text = user["content"]
    assert "The agent's goal: reach the door" in text and "Actions: left, right" in text
    assert "Step 2: observation: obs 2; line two / action: left / reward: 0" in text
    assert "Step 1:" not in text  # only the hindsight from step t on
    shown = DEFAULT_TEMPLATE.max_future_steps
    assert f"Step {2 + shown - 1}:" in text and f"Step {2 + shown}:" not in text
    assert f"({18 - shown} more steps not shown)" in text and "Final observation: obs 20" in text
    assert "step limit ended the episode after 20 steps" in text
    assert 'chose "left"' in text and "what the agent should do in the situation of step 2" in text
    custom = DEFAULT_TEMPLATE.replace(system="Rules: {instruction}", max_future_steps=None)
    s2, u2 = custom.messages(view)
    assert s2["content"] == "Rules: the rules" and "Step 19:" in u2["content"]
    assert custom.fingerprint() != DEFAULT_TEMPLATE.fingerprint()


def test_prompted_reflector_parses_and_keeps_raw():
    reflector = FixedAnswers(["Feedback: go left!<|im_end|>", "%%%", "assistant: 'Go right, then left.'"])
    out = reflector.reflect([_rows(n=3)])
    assert [r.feedback for r in out[0]] == ["go left!", None, "Go right, then left."]
    assert [r.raw for r in out[0]] == ["Feedback: go left!<|im_end|>", "%%%", "assistant: 'Go right, then left.'"]
    assert all(r.error is None for r in out[0])
    episode = FixedAnswers(["Step 0: go left.\nStep 2: go right."], mode="per_episode")
    out = episode.reflect([_rows(n=3), _rows("e1", n=2)])
    assert len(episode.seen) == 2  # one prompt per episode
    assert [r.feedback for r in out[0]] == ["go left.", None, "go right."]
    assert out[0][1].raw == "Step 0: go left.\nStep 2: go right."
    assert "Step k: <feedback>" in episode.seen[0][1]["content"]


# ---------------------------------------------------------------------------------------------
# Cache and dataset columns
# ---------------------------------------------------------------------------------------------


def test_cache_memory_file_reload_and_errors(tmp_path):
    path = tmp_path / "cache" / "reflections.jsonl"
    reflector = CountingReflector(fail_steps={1})
    cache = ReflectionCache(path)
    first = reflector.reflect([_rows(n=3)], cache=cache)
    assert reflector.calls == [3] and len(cache) == 2  # the failed step is not cached
    second = reflector.reflect([_rows(n=3)], cache=cache)
    assert reflector.calls == [3, 1] and cache.hits == 2
    assert [r.feedback for r in second[0]] == [r.feedback for r in first[0]]
    with open(path, "a") as handle:
        handle.write('{"key": "trunc')  # an interrupted write
    reloaded = ReflectionCache(path)
    assert len(reloaded) == 2
    fresh = CountingReflector()
    fresh.reflect([_rows(n=3)], cache=reloaded)
    assert fresh.calls == [1]  # only the step that had failed
    # a different trajectory is a different key
    changed = _rows(n=3)
    changed[2]["observation"] = "something else"
    fresh.reflect([changed], cache=reloaded)
    assert fresh.calls[-1] == 3  # every view of step <= 2 sees the change


def test_cache_key_depends_on_fingerprint_and_sample():
    rows = _rows(n=2)
    view = hindsight_views([rows])[0][0]
    a = FixedAnswers(["x"])
    b = FixedAnswers(["x"], prompt_template=DEFAULT_TEMPLATE.replace(system="other"))
    assert a.cache_key(view) != b.cache_key(view)
    sampler = CountingReflector(deterministic=False)
    assert sampler.cache_key(view, 0) != sampler.cache_key(view, 1)
    assert CountingReflector().cache_key(view, 0) == CountingReflector().cache_key(view, 1)


def test_reflect_dataset_columns(keydoor_ds):
    ds = keydoor_ds
    out = reflect_dataset(ds, CountingReflector(deterministic=False, fail_steps={2}), num_samples=2, progress=False)
    assert len(out) == len(ds) and set(FEEDBACK_COLUMNS) <= set(out.column_names)
    for name, feature in FEEDBACK_COLUMNS.items():
        assert out.features[name] == feature
    for row in out:
        assert len(row["feedback"]) == 2 and len(row["feedback_raw"]) == 2
        if row["step"] == 2:
            assert row["feedback"] == ["", ""] and row["reflector_errors"] == 2
        else:
            assert row["feedback"] == [f"{row['episode_id']}/{row['step']}/{k}" for k in range(2)]
            assert row["reflector_errors"] == 0
    assert list(out.features)[: len(FEATURES)] == list(FEATURES)
    again = reflect_dataset(out, KeyDoorHindsightReflector(), progress=False)  # replaces the columns
    assert all(len(f) == 1 and f[0] for f in again["feedback"])
    assert all(a in row for row, a in zip(again["actions"], [x[0] for x in again["feedback_action"]]))


def test_reflect_dataset_uses_cache_path(tmp_path, keydoor_ds):
    path = tmp_path / "c.jsonl"
    reflector = CountingReflector()
    reflect_dataset(keydoor_ds, reflector, cache=str(path), progress=False)
    calls = sum(reflector.calls)
    reflect_dataset(keydoor_ds, reflector, cache=str(path), progress=False)
    assert sum(reflector.calls) == calls  # everything came from the file


# ---------------------------------------------------------------------------------------------
# HFReflector (tiny model: garbage text, real plumbing)
# ---------------------------------------------------------------------------------------------


def test_hf_reflector_batches_prompt_and_raw(tiny, keydoor_ds):
    model, tokenizer = tiny
    reflector = HFReflector(model, tokenizer, max_new_tokens=6, temperature=1.0, batch_size=3)
    calls = []
    original = model.generate

    def spy(**kwargs):
        calls.append(kwargs["input_ids"].shape[0])
        mask = kwargs["attention_mask"]
        assert bool((mask[:, -1] == 1).all())  # left padding: every prompt ends at the same place
        return original(**kwargs)

    model.generate = spy
    try:
        eps = [keydoor_ds.select(rows).to_list() for rows in list(episodes(keydoor_ds).values())[:2]]
        n = sum(len(e) for e in eps)
        out = reflector.reflect(eps)
    finally:
        del model.generate
    assert [len(o) for o in out] == [len(e) for e in eps]
    assert sum(calls) == n and max(calls) <= 3 and len(calls) == -(-n // 3)
    flat = [r for o in out for r in o]
    assert all(isinstance(r.raw, str) and r.raw for r in flat)  # raw kept, even when unparseable
    assert all(r.error is None for r in flat)
    assert all(r.feedback is None or r.feedback == parse_feedback(r.raw) for r in flat)
    prompt = reflector.render(DEFAULT_TEMPLATE.messages(hindsight_views(eps)[0][0]))
    assert prompt.startswith("<|im_start|>system") and prompt.endswith("<|im_start|>assistant\n")
    assert "fetch the key on the left" in prompt


def test_hf_reflector_samples_seeded_and_cached(tiny, keydoor_ds):
    model, tokenizer = tiny
    eps = [keydoor_ds.select(list(episodes(keydoor_ds).values())[0]).to_list()]
    a = HFReflector(model, tokenizer, max_new_tokens=5, temperature=1.0, seed=1)
    b = HFReflector(model, tokenizer, max_new_tokens=5, temperature=1.0, seed=1)
    s0, s0_again, s1 = a.reflect(eps, sample=0), b.reflect(eps, sample=0), a.reflect(eps, sample=1)
    raws = lambda out: [r.raw for r in out[0]]  # noqa: E731
    assert raws(s0) == raws(s0_again) and raws(s0) != raws(s1)
    assert a.fingerprint() == b.fingerprint() and "weights" in a.fingerprint()
    greedy = HFReflector(model, tokenizer, max_new_tokens=5, temperature=0.0)
    assert greedy.deterministic and raws(greedy.reflect(eps, 0)) == raws(greedy.reflect(eps, 1))
    cache = ReflectionCache()
    ds = keydoor_ds.select(list(episodes(keydoor_ds).values())[0])
    first = reflect_dataset(ds, a, num_samples=2, cache=cache, progress=False)
    assert first["feedback_raw"][0][0] != first["feedback_raw"][0][1]
    second = reflect_dataset(ds, a, num_samples=2, cache=cache, progress=False)
    assert second["feedback_raw"] == first["feedback_raw"] and cache.hits == 2 * len(ds)


# ---------------------------------------------------------------------------------------------
# OpenAIReflector against a real HTTP server on 127.0.0.1
# ---------------------------------------------------------------------------------------------


KEY = "sk-test-secret-123"


@pytest.fixture
def fake_openai():
    with FakeOpenAI() as server:
        yield server


def _client(server, **kwargs):
    options = dict(model="fake-model", base_url=server.url, api_key=KEY, max_retries=2, timeout=5)
    options.update(kwargs)
    return OpenAIReflector(**options)


def test_openai_success_auth_and_concurrency(fake_openai):
    # the server holds the requests until two are in flight at once (so two workers overlap
    # however loaded the machine), then answers each after 0.3 s (time for a third to show up
    # were the client to send more than max_concurrency at once)
    fake_openai.gather, fake_openai.delay = 2, 0.3
    client = _client(fake_openai, max_concurrency=2)
    out = client.reflect([_rows(n=3), _rows("e1", n=3)])
    assert [r.feedback for r in out[0]] == [f"at step {t}, go left." for t in range(3)]
    assert all(r.raw.startswith("Feedback:") and r.error is None for o in out for r in o)
    assert fake_openai.gathered.is_set()   # two requests were in flight together...
    assert len(fake_openai.requests) == 6 and fake_openai.max_in_flight == 2   # ...and never more
    request = fake_openai.requests[0]
    assert request["path"] == "/v1/chat/completions" and request["auth"] == f"Bearer {KEY}"
    assert request["body"]["model"] == "fake-model" and request["body"]["messages"][0]["role"] == "system"
    assert KEY not in repr(client) and KEY not in client.fingerprint()


def test_openai_env_configuration(fake_openai, monkeypatch):
    monkeypatch.setenv("OPENAI_BASE_URL", fake_openai.url)
    monkeypatch.setenv("OPENAI_API_KEY", "sk-from-env")
    client = OpenAIReflector(model="m")
    assert client.url == fake_openai.url + "/chat/completions"
    client.reflect([_rows(n=1)])
    assert fake_openai.requests[-1]["auth"] == "Bearer sk-from-env"
    monkeypatch.delenv("OPENAI_API_KEY")
    OpenAIReflector(model="m").reflect([_rows(n=1)])
    assert fake_openai.requests[-1]["auth"] is None


def test_openai_retries_429_then_succeeds(fake_openai):
    fake_openai.mode = "429"
    client = _client(fake_openai)
    out = client.reflect([_rows(n=3)])
    assert all(r.feedback and r.error is None for r in out[0])
    assert len(fake_openai.requests) == 6 and client.stats["retries"] == 3 and client.stats["failures"] == 0


def test_openai_gives_up_on_500(fake_openai):
    fake_openai.mode = "500"
    client = _client(fake_openai, max_retries=2)
    out = client.reflect([_rows(n=2)])
    for r in out[0]:
        assert r.feedback is None and "gave up after 3 attempts" in r.error and "HTTP 500" in r.error
        assert KEY not in r.error  # the server echoed the header; the error hides it
    assert len(fake_openai.requests) == 6 and client.stats["failures"] == 2
    cache = ReflectionCache()
    client.reflect([_rows(n=2)], cache=cache)
    assert len(cache) == 0  # errors are not cached


def test_openai_timeout(fake_openai):
    fake_openai.mode = "slow"
    client = _client(fake_openai, timeout=0.2, max_retries=1)
    out = client.reflect([_rows(n=1)])
    # the server answers each attempt after 1 s: a client that waited past its 0.2 s timeout would
    # have the answer, not a timeout error
    assert out[0][0].feedback is None and "timeout" in out[0][0].error
    assert len(fake_openai.requests) == 2


def test_openai_malformed_json_not_retried(fake_openai):
    fake_openai.mode = "malformed"
    client = _client(fake_openai)
    out = client.reflect([_rows(n=1)])
    r = out[0][0]
    assert r.feedback is None and "malformed" in r.error and r.raw.startswith('{"choices"')
    assert len(fake_openai.requests) == 1


def test_openai_retry_after_is_honoured_up_to_the_clients_cap(fake_openai):
    fake_openai.mode, fake_openai.retry_after = "429", "1.2"   # a wait longer than the client's own backoff
    client = _client(fake_openai)
    start = time.monotonic()
    r = client.reflect([_rows(n=1)])[0][0]
    assert time.monotonic() - start >= 1.2
    assert r.feedback and r.error is None and client.stats["retries"] == 1
    # a Retry-After beyond the openai client's cap (minutes) is not waited for
    fake_openai.attempts.clear()
    fake_openai.retry_after = "3600"
    r = client.reflect([_rows(n=1)])[0][0]
    # given up on at once: one attempt, no retry (waited for, a retry would have been answered)
    assert list(fake_openai.attempts.values()) == [1] and len(fake_openai.requests) == 3
    assert r.feedback is None and "HTTP 429" in r.error and KEY not in r.error


def test_openai_inside_a_running_event_loop(fake_openai):
    # a notebook runs an event loop: complete() then runs its own on another thread
    async def main():
        return _client(fake_openai).reflect([_rows(n=2)])

    out = asyncio.run(main())
    assert [r.feedback for r in out[0]] == [f"at step {t}, go left." for t in range(2)]


def test_openai_bad_settings():
    for kwargs, message in [(dict(model=""), "model is required"), (dict(max_concurrency=0), "max_concurrency"),
                            (dict(max_retries=-1), "max_retries"), (dict(timeout=0), "timeout"),
                            (dict(max_tokens=0), "max_tokens"), (dict(base_url="localhost:8000/v1"), "http://")]:
        with pytest.raises(ValueError, match=message):
            OpenAIReflector(**{"model": "m", "base_url": "http://127.0.0.1:9/v1", **kwargs})


def test_openai_connection_refused():
    client = OpenAIReflector(model="m", base_url="http://127.0.0.1:9/v1", api_key=KEY, max_retries=1, timeout=1)
    r = client.reflect([_rows(n=1)])[0][0]
    assert r.feedback is None and "connection error" in r.error and client.stats["requests"] == 2


# ---------------------------------------------------------------------------------------------
# BabyAI scripted expert
# ---------------------------------------------------------------------------------------------


def _state(width=6, height=5, agent=(1, 2), direction=0, objects=(), carrying=None, targets=()):
    """A hand-built BabyAI env_state: walls around, empty inside."""
    grid = [[[2, 5, 0] if x in (0, width - 1) or y in (0, height - 1) else [1, 0, 0] for y in range(height)] for x in range(width)]
    colors = {"red": 0, "green": 1, "blue": 2, "purple": 3, "yellow": 4, "grey": 5}
    kinds = {"door": 4, "key": 5, "ball": 6, "box": 7}
    for kind, color, (x, y), state in objects:
        grid[x][y] = [kinds[kind], colors[color], state]
    return {
        "agent_pos": list(agent),
        "agent_dir": direction,
        "carrying": carrying,
        "grid": grid,
        "targets": [dict(t, completed=False, positions=[], carried=False) for t in targets],
    }


def _row(state, action):
    return {"env_state": json.dumps(state), "action_played": action, "action": action, "actions": list(BABYAI_ACTIONS), "valid_action": True}


def test_babyai_feedback_wording_on_hand_built_states():
    reflector = BabyAIHindsightReflector(style="recommend")
    goto = dict(role="goto", type="key", color="green")
    # agent at (1, 2) facing east; the key two cells ahead at (3, 2)
    state = _state(objects=[("key", "green", (3, 2), 0)], targets=[goto])
    assert plan_babyai(state).distance == 1 and plan_babyai(state).optimal_actions == ["go forward"]
    right = reflector.reflect_row(_row(state, "go forward"))
    assert right.feedback == "'go forward' was right: it brings you right in front of the green key, which completes the mission."
    wrong = reflector.reflect_row(_row(state, "turn left"))
    assert wrong.feedback == "'turn left' was a mistake here: the green key is 2 steps forward; 'go forward' brings you right in front of it, which completes the mission."
    assert wrong.recommended_action == "go forward" and wrong.optimal_actions == ["go forward"]
    assert json.loads(wrong.raw) == {"distance": 1, "optimal_actions": ["go forward"], "subgoal": "go to the green key"}
    # facing north (dir 3) at (1, 3); key at (3, 2): 2 steps right and 1 forward
    state = _state(agent=(1, 3), direction=3, objects=[("key", "green", (3, 2), 0)], targets=[goto])
    r = reflector.reflect_row(_row(state, "go forward"))
    assert r.optimal_actions == ["go forward"] and r.recommended_action == "go forward"
    assert r.feedback == "'go forward' was right: it brings you one step closer to the green key."
    bump = reflector.reflect_row(_row(_state(agent=(4, 2), direction=0, objects=[("key", "green", (2, 2), 0)], targets=[goto]), "go forward"))
    assert bump.feedback.startswith("'go forward' was a mistake here: you bump into the wall, and the green key is 2 steps behind you; ")
    # pickup: the key in front
    pick = _state(objects=[("key", "blue", (2, 2), 0)], targets=[dict(role="pickup", type="key", color="blue")])
    assert reflector.reflect_row(_row(pick, "pick up")).feedback == "'pick up' was right: it picks up the blue key, which completes the mission."
    drop = reflector.reflect_row(_row(pick, "drop"))
    assert drop.feedback == "'drop' was a mistake here: you carry nothing to drop, and the blue key is right in front of you; 'pick up' picks up the blue key, which completes the mission."
    brief = BabyAIHindsightReflector(style="brief").reflect_row(_row(pick, "drop"))
    assert brief.feedback == "'pick up' is the best action here: it picks up the blue key, which completes the mission." and "drop" not in brief.feedback
    # hands full with another object: free them first
    full = _state(objects=[("key", "blue", (2, 2), 0)], carrying=["ball", "red"], targets=[dict(role="pickup", type="key", color="blue")])
    r = reflector.reflect_row(_row(full, "pick up"))
    assert r.feedback == (
        "'pick up' was a mistake here: your hands are full with the red ball and you need them free to pick up "
        "the blue key; 'turn left' turns you to face a free cell."
    )
    assert r.optimal_actions == ["turn left", "turn right"]
    # locked door: the key first
    door = _state(
        objects=[("door", "yellow", (5, 2), 2), ("key", "yellow", (1, 1), 0)],
        agent=(3, 2),
        targets=[dict(role="open", type="door", color="yellow")],
    )
    r = reflector.reflect_row(_row(door, "toggle"))
    assert "the yellow key (to unlock the yellow door) is" in r.feedback and "does not open without the yellow key" not in r.feedback
    assert r.feedback.startswith("'toggle' was a mistake here: there is nothing to open in front of you")
    assert reflector.reflect_row({"env_state": "", "action_played": "drop", "actions": []}).feedback is None


@pytest.mark.parametrize("task", ["goto", "open"])  # open: several rooms, walls and doors occlude
def test_babyai_in_view_is_minigrids_visibility(task):
    env = make_env(f"babyai/{task}")
    compared = 0
    for seed in range(3):
        _, info = env.reset(seed=seed)
        for t in range(20):
            level = env._level
            _, visible = level.gen_obs_grid()
            expected = set()
            for x in range(level.grid.width):
                for y in range(level.grid.height):
                    rel = level.relative_coords(x, y)
                    if rel is not None and visible[rel[0], rel[1]]:
                        expected.add((x, y))
            assert set(in_view(info["state"])) == expected
            compared += 1
            _, _, terminated, truncated, info = env.step(BABYAI_ACTIONS[(seed + t * 7) % 3])
            if terminated or truncated:
                break
    assert compared >= 30


def test_babyai_search_rule_for_an_object_out_of_view():
    goto = dict(role="goto", type="key", color="green")
    # agent at (3, 2) facing east; the key behind it at (1, 3): out of view, "turn right" is the
    # planner's only optimal first action
    behind = _state(width=7, agent=(3, 2), direction=0, objects=[("key", "green", (1, 3), 0)], targets=[goto])
    assert plan_babyai(behind).optimal_actions == ["turn right"]
    plan = BabyAIHindsightReflector(style="action")
    search = BabyAIHindsightReflector(style="action", unseen="search")
    assert plan.reflect_row(_row(behind, "go forward")).recommended_action == "turn right"
    r = search.reflect_row(_row(behind, "go forward"))
    assert r.recommended_action == "turn left" and r.optimal_actions == ["turn left"]
    assert r.feedback == "'turn left' is the best action here."
    assert json.loads(r.raw)["searching"] is True and json.loads(r.raw)["optimal_actions"] == ["turn right"]
    assert BabyAIHindsightReflector(style="brief", unseen="search").reflect_row(_row(behind, "go forward")).feedback == (
        "'turn left' is the best action here: it looks around for the green key, which is not in view.")
    recommend = BabyAIHindsightReflector(style="recommend", unseen="search")
    assert recommend.reflect_row(_row(behind, "turn right")).feedback == (
        "'turn right' was a mistake here: the green key is not in view; 'turn left' looks around for it.")
    assert recommend.reflect_row(_row(behind, "turn left")).feedback == (
        "'turn left' was right: it looks around for the green key, which is not in view.")
    # in view (ahead, to the right): the planner's actions, whichever the rule
    ahead = _state(width=7, agent=(1, 2), direction=0, objects=[("key", "green", (4, 3), 0)], targets=[goto])
    assert search.reflect_row(_row(ahead, "turn left")).optimal_actions == plan.reflect_row(_row(ahead, "turn left")).optimal_actions
    assert "searching" not in json.loads(search.reflect_row(_row(ahead, "turn left")).raw)
    assert search.fingerprint() != plan.fingerprint()
    with pytest.raises(ValueError, match="unseen"):
        BabyAIHindsightReflector(unseen="guess")


def test_babyai_search_rule_computes_visibility_once_per_state(monkeypatch):
    import ricol_trl.reflectors.babyai as babyai

    calls = []
    real = babyai._focus_in_view
    monkeypatch.setattr(babyai, "_focus_in_view", lambda world, state: calls.append(1) or real(world, state))
    goto = dict(role="goto", type="key", color="green")
    behind = _state(width=7, agent=(3, 2), direction=0, objects=[("key", "green", (1, 3), 0)], targets=[goto])
    ahead = _state(width=7, agent=(1, 2), direction=0, objects=[("key", "green", (4, 3), 0)], targets=[goto])
    for style in ("action", "brief", "recommend"):
        reflector = BabyAIHindsightReflector(style=style, unseen="search")
        calls.clear()
        first = [reflector.reflect_row(_row(state, action)) for state in (behind, ahead) for action in ("go forward", "turn right")]
        assert len(calls) == 2   # one visibility check per distinct state, however many rows and uses
        again = [reflector.reflect_row(_row(state, action)) for state in (behind, ahead) for action in ("go forward", "turn right")]
        assert len(calls) == 2 and [r.to_dict() for r in again] == [r.to_dict() for r in first]


def test_babyai_search_rule_is_followable_from_the_observation():
    """Following the search-rule feedback greedily, the agent reaches the goto target (a policy of
    the observation alone can do the same: the rule never depends on what is out of view)."""
    reflector = BabyAIHindsightReflector(style="action", unseen="search")
    env = make_env("babyai/goto")
    successes = searched = 0
    for seed in range(10):
        _, info = env.reset(seed=seed)
        for _ in range(env.max_steps):
            row = _row(info["state"], "go forward")
            reflection = reflector.reflect_row(row)
            searched += json.loads(reflection.raw).get("searching", False)
            _, _, terminated, truncated, info = env.step(reflection.recommended_action)
            if terminated or truncated:
                break
        successes += info["success"]
    assert successes >= 9 and searched > 0


def _replay_check(reflector, env_id, seed, prefix_actions):
    """From reset(seed) play ``prefix_actions``, then follow the recommendations: success must come
    in exactly the planned distance, each recommendation lowering the distance by one."""
    env = make_env(env_id)
    observation, info = env.reset(seed=seed)
    done = False
    for action in prefix_actions:
        observation, _, terminated, truncated, info = env.step(action)
        if terminated or truncated:
            return None
    state = info["state"]
    distance = reflector.plan(state_json(state)).distance
    assert distance is not None and distance > 0
    for k in range(distance):
        row = {"env_state": state_json(state), "action_played": "turn left", "action": "turn left", "actions": list(BABYAI_ACTIONS), "valid_action": True}
        reflection = reflector.reflect_row(row)
        assert reflector.plan(row["env_state"]).distance == distance - k
        assert reflection.recommended_action in reflection.optimal_actions
        observation, reward, terminated, truncated, info = env.step(reflection.recommended_action)
        state = info["state"]
        done = terminated
        if terminated:
            break
    assert done and info["success"] and k + 1 == distance
    return distance


@pytest.mark.parametrize("task", ["goto", "pickup"])
def test_babyai_recommendations_follow_shortest_paths(task):
    ds = collect_rollouts(RandomPolicy(7), f"babyai/{task}", num_episodes=2, num_envs=2,
                          settings=RolloutSettings(max_episode_steps=24, progress=False))
    reflector = BabyAIHindsightReflector(style="recommend")
    brief = reflect_dataset(ds, BabyAIHindsightReflector(), progress=False)  # the default style
    out = reflect_dataset(ds, reflector, progress=False)
    checked = 0
    for rows in episodes(out).values():
        played = [out[i]["action_played"] for i in rows]
        for t in (0, 5, 11, 17):
            if t >= len(rows):
                continue
            row = out[rows[t]]
            plan = reflector.plan(row["env_state"])
            action = row["action_played"]
            # the default (brief) names only the recommended action, never the one taken
            recommended = row["feedback_action"][0]
            assert brief[rows[t]]["feedback"][0].startswith(f"'{recommended}' is the best action here: ")
            assert brief[rows[t]]["feedback_action"] == [recommended]
            if action != recommended:
                assert f"'{action}'" not in brief[rows[t]]["feedback"][0]
            if action in plan.optimal_actions:
                assert row["feedback"][0].startswith(f"'{action}' was right: it ")
                assert row["feedback_action"] == [action]
            else:
                assert row["feedback"][0].startswith(f"'{action}' was a mistake here: ")
                assert f"'{row['feedback_action'][0]}'" in row["feedback"][0]
            if _replay_check(reflector, f"babyai/{task}", row["seed"], played[:t]) is not None:
                checked += 1
    assert checked >= 4


@pytest.mark.parametrize("task,seed", [("open", 3), ("putnext", 4), ("pick_up_seq_go_to", 5)])
def test_babyai_staged_tasks_reach_success(task, seed):
    reflector = BabyAIHindsightReflector()
    assert _replay_check(reflector, f"babyai/{task}", seed, []) > 2


# ---------------------------------------------------------------------------------------------
# Key-door expert
# ---------------------------------------------------------------------------------------------


def test_keydoor_reflector(keydoor_ds):
    brief = reflect_dataset(keydoor_ds, KeyDoorHindsightReflector(), progress=False)  # default style
    for row in brief:
        expected = "go right" if json.loads(row["env_state"])["has_key"] else "go left"
        assert row["feedback"][0].startswith(f"'{expected}' is the best action here: ")
        assert row["feedback_action"] == [expected]
    with pytest.raises(ValueError, match="style"):
        KeyDoorHindsightReflector(style="loud")
    reflector = KeyDoorHindsightReflector(style="recommend")
    out = reflect_dataset(keydoor_ds, reflector, progress=False)
    for row in out:
        state = json.loads(row["env_state"])
        expected = "go right" if state["has_key"] else "go left"
        assert row["feedback_action"] == [expected]
        if row["action_played"] == expected:
            assert row["feedback"][0].startswith(f"'{expected}' was right")
        else:
            assert row["feedback"][0].startswith(f"'{row['action_played']}' was a mistake here")
    base = {"observation": "You are in cell 2 of 7.", "actions": ["go left", "go right"], "valid_action": True}
    row = dict(base, env_state=json.dumps({"pos": 1, "has_key": False, "t": 0}), action_played="go left")
    assert reflector.reflect_row(row).feedback == "'go left' was right: it picks up the key."
    row = dict(base, env_state=json.dumps({"pos": 1, "has_key": False, "t": 0}), action_played="go right")
    assert reflector.reflect_row(row).feedback == "'go right' was a mistake here: the key, which you do not have yet, is 1 step to your left; 'go left' brings you closer to it."
    row = dict(base, env_state=json.dumps({"pos": 4, "has_key": True, "t": 5}), action_played="go left")
    assert reflector.reflect_row(row).feedback == "'go left' was a mistake here: the door is 2 steps to your right and you carry its key; 'go right' brings you closer to it."
    row = dict(base, env_state=json.dumps({"pos": 5, "has_key": True, "t": 5}), action_played="go right")
    assert reflector.reflect_row(row).feedback == "'go right' was right: it opens the door with the key."
    pick = dict(base, actions=["go left", "go right", "pick up"], env_state=json.dumps({"pos": 0, "has_key": False, "t": 3}), action_played="go left")
    r = reflector.reflect_row(pick)
    assert r.recommended_action == "pick up"
    assert r.feedback == "'go left' was a mistake here: you bump into the wall, and the key is here, in your cell; 'pick up' takes it."
    # following the expert from reset wins in the fewest steps
    env = make_env("keydoor", length=7)
    observation, info = env.reset(seed=0)
    for steps in range(1, 20):
        row = {"observation": observation, "env_state": state_json(info["state"]), "actions": env.actions, "action_played": "go right"}
        observation, reward, terminated, truncated, info = env.step(reflector.reflect_row(row).recommended_action)
        if terminated:
            break
    assert info["success"] and steps == 3 + 6


# ---------------------------------------------------------------------------------------------
# Noisy wrapper
# ---------------------------------------------------------------------------------------------


def test_noisy_flip_rate_wrong_actions_and_determinism():
    ds = collect_rollouts(RandomPolicy(11), "keydoor", num_episodes=120, num_envs=16,
                          settings=RolloutSettings(progress=False))
    eps = [ds.select(rows).to_list() for rows in episodes(ds).values()]
    base = KeyDoorHindsightReflector()
    noisy = NoisyReflector(base, accuracy=0.7, seed=5)
    clean = [r for per in base.reflect(eps) for r in per]
    flipped = [r for per in noisy.reflect(eps) for r in per]
    n = len(clean)
    assert n > 1500
    rate = sum(r.flipped for r in flipped) / n
    assert abs(rate - 0.3) < 0.04, rate
    rows = [row for e in eps for row in e]
    for row, c, f in zip(rows, clean, flipped):
        if f.flipped:
            assert f.recommended_action != c.recommended_action and f.recommended_action in row["actions"]
            assert f.feedback == base.feedback_for(row, f.recommended_action)
            assert json.loads(f.raw)["original_feedback"] == c.feedback
        else:
            assert f == c
    # deterministic under the seed, independent of batching, different with another seed / sample
    again = [r for e in eps[:10] for r in noisy.reflect([e])[0]]
    assert [r.feedback for r in again] == [r.feedback for r in flipped[: len(again)]]
    other = [r.flipped for per in NoisyReflector(base, 0.7, seed=6).reflect(eps) for r in per]
    assert other != [r.flipped for r in flipped]
    assert [r.flipped for per in noisy.reflect(eps, sample=1) for r in per] != [r.flipped for r in flipped]
    assert not any(r.flipped for per in NoisyReflector(base, 1.0).reflect(eps[:5]) for r in per)
    assert all(r.flipped for per in NoisyReflector(base, 0.0).reflect(eps[:5]) for r in per)


def test_noisy_babyai_recommends_non_optimal_and_free_text_swaps():
    ds = collect_rollouts(RandomPolicy(2), "babyai/goto", num_episodes=1, num_envs=1,
                          settings=RolloutSettings(max_episode_steps=16, progress=False))
    eps = [ds.to_list()]
    base = BabyAIHindsightReflector()
    out = NoisyReflector(base, accuracy=0.0, seed=1).reflect(eps)[0]
    for row, r in zip(eps[0], out):
        assert r.flipped and r.recommended_action not in r.optimal_actions
        assert r.feedback == base.feedback_for(row, r.recommended_action)
    free = NoisyReflector(CountingReflector(), accuracy=0.0, seed=1).reflect([_rows(n=4), _rows("e1", n=2)])
    texts = {f"{e}/{t}/0" for e, n in (("e0", 4), ("e1", 2)) for t in range(n)}
    for e, per in zip(("e0", "e1"), free):
        for t, r in enumerate(per):
            assert r.flipped and r.feedback in texts and r.feedback != f"{e}/{t}/0"
    # the base's answers are cached under the base's key; the noise is applied on top
    cache = ReflectionCache()
    counting = CountingReflector()
    NoisyReflector(counting, 0.5).reflect([_rows(n=3)], cache=cache)
    NoisyReflector(counting, 0.5).reflect([_rows(n=3)], cache=cache)
    assert counting.calls == [3]


# ---------------------------------------------------------------------------------------------
# BabaIsAI adapter
# ---------------------------------------------------------------------------------------------


def test_babaisai_adapter_on_a_real_episode():
    from ricol_trl.reflectors import BabaIsAIReflector

    ds = collect_rollouts(RandomPolicy(0), "babaisai/goto_win", num_episodes=1, num_envs=1,
                          settings=RolloutSettings(max_episode_steps=6, progress=False))
    reflector = BabaIsAIReflector(max_nodes=20_000)
    out = reflect_dataset(ds, reflector, progress=False)
    for row in out:
        assert row["feedback"][0] and row["feedback_action"][0] in row["actions"]
        if row["action_played"] == row["feedback_action"][0]:
            assert row["feedback"][0].startswith("Good move")
        else:
            assert f"'{row['feedback_action'][0]}'" in row["feedback"][0]
    flipped = NoisyReflector(reflector, accuracy=0.0).reflect([ds.to_list()])[0]
    assert all(r.flipped and r.recommended_action not in (r.optimal_actions or []) for r in flipped)


def test_the_scripted_experts_share_one_base_and_keep_their_cache_keys():
    from ricol_trl.reflectors import BabaIsAIReflector, ScriptedReflector

    experts = [BabyAIHindsightReflector(style="action", unseen="search"), KeyDoorHindsightReflector(), BabaIsAIReflector()]
    assert all(isinstance(e, ScriptedReflector) for e in experts)
    # the fingerprint (part of every cache key) is what each class wrote before the shared base
    assert json.loads(experts[0].fingerprint()) == {"name": "babyai-hindsight", "version": 1, "style": "action",
                                                    "unseen": "search"}
    assert experts[1].fingerprint() == json.dumps({"name": "keydoor-hindsight", "version": 1, "length": None,
                                                   "style": "brief"}, sort_keys=True)
    assert json.loads(experts[2].fingerprint())["expert"]["max_nodes"] > 0
