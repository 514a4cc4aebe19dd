"""The LLM reflectors' trajectory-only hindsight prompt (HINDSIGHT_TEMPLATE): built from exactly
the trajectory text BabyAITrajectoryReflector reads, sent to a real HTTP server on 127.0.0.1 that
answers like a model (well and badly), parsed back into the trajectory reflector's per-step
feedback; and the same prompt through HFReflector with a tiny model."""

from __future__ import annotations

import json
import re

import pytest
from fake_openai import GARBAGE_ANSWER, FakeOpenAI

from ricol_trl.reflectors import (
    DEFAULT_TEMPLATE,
    HINDSIGHT_TEMPLATE,
    BabyAITrajectoryReflector,
    HFReflector,
    OpenAIReflector,
    PromptTemplate,
    hindsight_views,
    parse_action,
    parse_episode_actions,
    parse_episode_feedback,
    reflect_dataset,
)
from ricol_trl.reflectors.trajectory import READ_COLUMNS
from ricol_trl.rollout import RandomPolicy, RolloutSettings, collect_rollouts
from ricol_trl.trajectories import episodes

ACTIONS = ["turn left", "turn right", "go forward", "pick up", "drop", "toggle"]


@pytest.fixture(scope="module")
def goto_ds():
    return collect_rollouts(RandomPolicy(1), "babyai/goto", num_episodes=3, num_envs=1,
                            settings=RolloutSettings(max_episode_steps=8, progress=False))


@pytest.fixture(scope="module")
def goto(goto_ds):
    """Three random goto episodes (rows) and BabyAITrajectoryReflector's reflections of them."""
    eps = [goto_ds.select(ix).to_list() for ix in episodes(goto_ds).values()]
    labels = BabyAITrajectoryReflector().reflect(eps)
    assert any(r.feedback is None for r in labels[0]) and any(r.feedback for r in labels[0])   # both kinds
    return eps, labels


@pytest.fixture
def server():
    with FakeOpenAI() as fake:
        yield fake


def _client(server, **kwargs):
    options = dict(model="stand-in", base_url=server.url, api_key="sk-test", max_retries=1, timeout=5,
                   prompt_template=HINDSIGHT_TEMPLATE, mode="per_episode", temperature=0)
    options.update(kwargs)
    return OpenAIReflector(**options)


def _labels_for(messages, eps, labels):
    """``[(step, the trajectory reflector's action or "unknown")]`` for the steps an episode
    prompt asks about: what a model that reasons as well as the script would write."""
    user = messages[-1]["content"]
    first, last = map(int, re.search(r"For every step from (\d+) to (\d+)", user).groups())
    for rows, reflections in zip(eps, labels):
        if HINDSIGHT_TEMPLATE.trajectory(rows[first:]) in user:
            return [(k, reflections[k].recommended_action or "unknown") for k in range(first, last + 1)]
    raise AssertionError("the prompt shows no episode's trajectory")


def _lines(pairs):
    return "\n".join(f"Step {k}: {action}" for k, action in pairs)


def test_the_prompt_is_exactly_the_trajectory_text(goto):
    eps, _ = goto
    rows = eps[0]
    system, user = HINDSIGHT_TEMPLATE.episode_messages(hindsight_views([rows])[0][0])
    text = user["content"]
    assert text.startswith(f"The agent's goal: {rows[0]['mission']}\nActions: {', '.join(ACTIONS)}")
    for row in rows:
        observation = "; ".join(row["observation"].splitlines())
        assert f"Step {row['step']}: observation: {observation} / action: {row['action_played']} / reward: 0" in text
    assert "Final observation: " + "; ".join(rows[-1]["next_observation"].splitlines()) in text
    assert "Outcome: the agent failed: the step limit ended the episode after 8 steps" in text
    assert f"For every step from 0 to {len(rows) - 1}" in text and '"Step k: <action>"' in text
    assert "hindsight" in system["content"]
    # only what the trajectory reflector reads (and the action set the policy is shown) goes in
    public = [{key: row[key] for key in (*READ_COLUMNS, "actions")} for row in rows]
    assert HINDSIGHT_TEMPLATE.episode_messages(hindsight_views([public])[0][0]) == [system, user]
    assert rows[0]["env_state"] and rows[0]["env_state"] not in text
    # the per-step prompt shows every later step too (no elision)
    long = collect_rollouts(RandomPolicy(2), "babyai/goto", num_episodes=1, num_envs=1,
                            settings=RolloutSettings(max_episode_steps=20, progress=False)).to_list()
    assert len(long) == 20
    _, step_user = HINDSIGHT_TEMPLATE.messages(hindsight_views([long])[0][3])
    assert "Step 3:" in step_user["content"] and "Step 19:" in step_user["content"]
    assert "Step 2:" not in step_user["content"] and "not shown" not in step_user["content"]


def test_good_answers_give_the_trajectory_reflectors_feedback(server, goto):
    eps, labels = goto
    server.mode, server.respond = "model", lambda messages: _lines(_labels_for(messages, eps, labels))
    client = _client(server)
    out = client.reflect(eps)
    assert len(server.requests) == len(eps)   # one request per episode
    for got, want in zip(out, labels):
        assert [r.feedback for r in got] == [r.feedback for r in want]
        assert [r.recommended_action for r in got] == [r.recommended_action for r in want]
        assert all(r.error is None and r.raw.startswith("Step 0:") for r in got)
    assert out[1][0].feedback == f"'{labels[1][0].recommended_action}' is the best action here."
    sent = sorted((r["body"]["messages"][1]["content"], r["body"]["max_tokens"]) for r in server.requests)
    asked = sorted((HINDSIGHT_TEMPLATE.episode_messages(views[0])[1]["content"], 64 * len(views)) for views in
                   hindsight_views(eps))
    assert sent == asked and all(r["body"]["temperature"] == 0 for r in server.requests)


def test_per_step_mode_asks_each_step_and_reads_its_one_action(server, goto):
    eps, labels = goto
    by_step = {}
    for rows, reflections in zip(eps, labels):
        for t, reflection in enumerate(reflections):
            by_step[HINDSIGHT_TEMPLATE.messages(hindsight_views([rows])[0][t])[1]["content"]] = reflection

    def respond(messages):
        action = by_step[messages[-1]["content"]].recommended_action
        return f"'{action}' is the best action here." if action else "unknown"

    server.mode, server.respond = "model", respond
    out = _client(server, mode="per_step").reflect(eps)
    assert len(server.requests) == sum(len(rows) for rows in eps)
    assert [[r.feedback for r in o] for o in out] == [[r.feedback for r in o] for o in labels]


def _cut(text):
    return text[: text.rindex(":") + 3]   # into the name of the last step's action


# (what the stand-in model writes from the right lines, the steps that keep their feedback)
BAD_ANSWERS = {
    "garbage": (lambda pairs: GARBAGE_ANSWER, lambda n: set()),
    "empty": (lambda pairs: "", lambda n: set()),
    "refusal": (lambda pairs: "I'm sorry, but I can't help with judging this episode.", lambda n: set()),
    "prose, no step lines": (lambda pairs: "The agent should have gone forward more often.", lambda n: set()),
    "missing steps": (lambda pairs: _lines(pairs[::2]), lambda n: set(range(0, n, 2))),
    "shifted by one": (lambda pairs: _lines((k + 1, a) for k, a in pairs), lambda n: set()),
    "a step past the end": (lambda pairs: _lines(pairs + [(len(pairs), "turn left")]), lambda n: set(range(n))),
    "a step answered twice differently": (
        lambda pairs: _lines(pairs) + "\nStep 0: " + ("toggle" if pairs[0][1] != "toggle" else "drop"),
        lambda n: set(range(1, n))),
    "truncated": (lambda pairs: _cut(_lines(pairs)), lambda n: set(range(n - 1))),
    "echoed step lines": (lambda pairs: "\n".join(f"Step {k}: observation: a wall 1 step forward / action: {a} / "
                                                  "reward: 0" for k, a in pairs), lambda n: set()),
    "not an action": (lambda pairs: _lines((k, "jump over the wall") for k, _ in pairs), lambda n: set()),
    "two actions offered": (lambda pairs: _lines((k, "turn left or turn right") for k, _ in pairs), lambda n: set()),
    "format variants and prose": (
        lambda pairs: "Here is my analysis of the episode.\n\n" + "\n".join(
            [f"**Step {k}:** '{a}'" if k % 4 == 0 else f"- step {k} - {a.capitalize()}." if k % 4 == 1
             else f"{k}. The best action is \"{a}\": it follows from later steps." if k % 4 == 2
             else f"Step {k}) {a} (seen later)" for k, a in pairs]) + "\n\nI hope this helps! Step",
        lambda n: set(range(n))),
}


@pytest.mark.parametrize("case", list(BAD_ANSWERS))
def test_bad_answers_cost_only_feedback_never_a_wrong_steps(server, goto, case):
    eps, labels = goto
    write, kept = BAD_ANSWERS[case]
    server.mode, server.respond = "model", lambda messages: write(_labels_for(messages, eps, labels))
    out = _client(server).reflect(eps)
    for got, want in zip(out, labels):
        keep = kept(len(want))
        for t, (r, w) in enumerate(zip(got, want)):
            assert r.error is None and r.raw is not None   # the answer is kept for inspection
            assert r.feedback == (w.feedback if t in keep else None), (case, t, r.raw)


def test_http_500_then_success(server, goto):
    eps, labels = goto
    server.mode, server.fail_first = "model", 1
    server.respond = lambda messages: _lines(_labels_for(messages, eps, labels))
    client = _client(server, max_retries=2)
    out = client.reflect(eps)
    assert [[r.feedback for r in o] for o in out] == [[r.feedback for r in o] for o in labels]
    assert client.stats["retries"] == len(eps) and client.stats["failures"] == 0


def test_a_timeout_costs_only_feedback_in_the_dataset(server, goto_ds):
    server.mode, server.hang_seconds = "hang", 2.0
    client = _client(server, timeout=0.3, max_retries=0)
    with pytest.warns(UserWarning, match="timeout"):
        out = reflect_dataset(goto_ds, client, progress=False)
    assert len(out) == len(goto_ds) and all(f == [""] for f in out["feedback"])
    assert all(n == 1 for n in out["reflector_errors"]) and client.stats["failures"] == 3


def test_the_trainer_learns_from_the_hindsight_answers(server, tmp_path):
    from peft import LoraConfig

    from ricol_trl import RICOLConfig, RICOLTrainer
    from ricol_trl.models import make_tiny_model

    def respond(messages):   # a model that always finds "go forward" best
        first, last = map(int, re.search(r"For every step from (\d+) to (\d+)", messages[-1]["content"]).groups())
        return _lines((k, "go forward") for k in range(first, last + 1))

    server.mode, server.respond = "model", respond
    model, tokenizer = make_tiny_model()
    args = RICOLConfig(output_dir=str(tmp_path / "out"), num_iterations=1, episodes_per_iteration=2, num_envs=2,
                       updates_per_iteration=1, max_episode_steps=4, per_device_train_batch_size=2, eval_episodes=0,
                       learning_rate=5e-3, disable_tqdm=True, use_cpu=True, seed=0)
    trainer = RICOLTrainer(model, args=args, env="babyai/goto", reflector=_client(server), processing_class=tokenizer,
                           peft_config=LoraConfig(r=4, lora_alpha=8, target_modules="all-linear", lora_dropout=0.0))
    trainer.train()
    record = trainer.iteration_records()[0]
    assert record["feedback_fraction"] == 1.0 and record["reflector_failures"] == 0
    assert len(server.requests) == 2   # one per episode


def test_an_action_answer_needs_an_action_set(goto):
    rows = [dict(row, actions=[]) for row in goto[0][0]]
    reflector = OpenAIReflector(model="m", base_url="http://127.0.0.1:9/v1", prompt_template=HINDSIGHT_TEMPLATE,
                                mode="per_episode")
    with pytest.raises(ValueError, match="has none: use a free-text template"):
        reflector.reflect([rows])


def test_hf_reflector_same_prompt_garbage_parses_to_no_feedback(goto):
    from ricol_trl.models import make_tiny_model

    model, tokenizer = make_tiny_model(seed=0)
    eps, _ = goto
    reflector = HFReflector(model, tokenizer, prompt_template=HINDSIGHT_TEMPLATE, mode="per_episode",
                            max_new_tokens=3, temperature=0.0)
    prompts = []
    original = model.generate

    def spy(**kwargs):
        prompts.append([tokenizer.decode(ids, skip_special_tokens=True) for ids in kwargs["input_ids"]])
        return original(**kwargs)

    model.generate = spy
    try:
        out = reflector.reflect(eps)
    finally:
        del model.generate
    assert len(prompts) == 1 and len(prompts[0]) == len(eps)   # one prompt per episode, in one batch
    for views in hindsight_views(eps):
        trajectory = HINDSIGHT_TEMPLATE.trajectory(views[0].rows)
        assert sum(trajectory in prompt for prompt in prompts[0]) == 1
    flat = [r for o in out for r in o]
    assert all(isinstance(r.raw, str) and r.error is None for r in flat)
    # a random model's text names no step's action: no feedback, rather than a wrong one
    assert all(r.feedback is None and r.recommended_action is None for r in flat)
    assert reflector.fingerprint() != HFReflector(model, tokenizer, mode="per_episode").fingerprint()


def test_parse_action_and_episode_actions():
    good = {"'go forward' is the best action here.": "go forward", "Go forward.": "go forward",
            'The best action is "turn left".': "turn left", "**Action:** pick up": "pick up",
            "You should turn right": "turn right", "Answer: drop<|im_end|>turn left": "drop",
            "toggle the door": "toggle", "assistant\nturn left": "turn left"}
    for text, action in good.items():
        assert parse_action(text, ACTIONS) == action, text
    for text in ("Do not go forward", "turn left or go forward", "unknown", "tu", "turn", "turn lefts", "", None,
                 "I cannot judge this step.", "\x00\x07 ####"):
        assert parse_action(text, ACTIONS) is None, text
    assert parse_action("turn left", []) is None
    answer = "Steps 0-2: turn left\nStep 3:\ngo forward\n\nStep 4 is unclear.\nStep 5: drop"
    assert parse_episode_actions(answer, ACTIONS, range(6)) == {0: "turn left", 1: "turn left", 2: "turn left",
                                                                3: "go forward", 5: "drop"}
    # the same rules for free-text feedback
    assert parse_episode_feedback("Step 1: go left now.\nStep 2: go right now.", steps=range(3)) == {
        1: "go left now.", 2: "go right now."}
    assert parse_episode_feedback("Step 1: go left now.\nStep 3: go right now.", steps=range(3)) == {}


def test_templates_answer_and_fingerprints():
    assert HINDSIGHT_TEMPLATE.answer == "action" and HINDSIGHT_TEMPLATE.max_future_steps is None
    assert DEFAULT_TEMPLATE.answer == "feedback"
    assert HINDSIGHT_TEMPLATE.fingerprint() != HINDSIGHT_TEMPLATE.replace(answer="feedback").fingerprint()
    # the field leaves the free-text templates' cache keys as they were
    # (the value before the field existed: cached free-text answers keep their keys)
    assert DEFAULT_TEMPLATE.fingerprint() == "830812c35d841efbdaa9f24e9ddcb4a5f34aa70f5e7a09d681d279844c3a9163"
    with pytest.raises(ValueError, match="answer must be one of"):
        PromptTemplate(answer="json")


def test_the_command_line_sends_the_hindsight_prompt(server, tmp_path, monkeypatch, capsys):
    from ricol_trl.cli import main

    def respond(messages):
        first, last = map(int, re.search(r"For every step from (\d+) to (\d+)", messages[-1]["content"]).groups())
        return _lines((k, "turn left") for k in range(first, last + 1))

    server.mode, server.respond = "model", respond
    monkeypatch.setenv("OPENAI_API_KEY", "sk-test")
    assert main(["train", "--model", "tiny", "--env", "babyai/goto", "--reflector", "openai", "--reflector_model", "stand-in",
                 "--reflector_base_url", server.url, "--reflector_prompt", "hindsight", "--output_dir", str(tmp_path / "run"),
                 "--num_iterations", "1", "--episodes_per_iteration", "2", "--num_envs", "2", "--max_episode_steps", "3",
                 "--eval_episodes", "0", "--agreement_states", "0", "--per_device_train_batch_size", "2",
                 "--disable_tqdm", "true", "--use_cpu", "true"]) == 0
    assert len(server.requests) == 2   # one per episode, not one per step
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert summary["iterations"][0]["feedback_fraction"] == 1.0
    with pytest.raises(SystemExit, match="--reflector_prompt must be"):
        main(["train", "--model", "tiny", "--reflector", "openai", "--reflector_model", "m",
              "--reflector_prompt", "other", "--output_dir", str(tmp_path / "bad")])
