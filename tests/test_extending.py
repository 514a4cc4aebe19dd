"""docs/extending.md runs as written: its fenced Python blocks, executed top to bottom in one
namespace (in a fresh folder, with the tiny model the page uses), build the environment, check it,
roll it out, reflect on it through the cache and train on it."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PAGE = ROOT / "docs" / "extending.md"


def python_blocks(text: str) -> list[str]:
    """The ```python fenced blocks of a Markdown page, in order."""
    return re.findall(r"^```python\n(.*?)^```$", text, flags=re.S | re.M)


@pytest.fixture
def page_namespace(tmp_path, monkeypatch):
    from ricol_trl.envs import _CUSTOM

    monkeypatch.chdir(tmp_path)
    saved = dict(_CUSTOM)
    namespace = {"__name__": "extending_page"}
    yield namespace
    _CUSTOM.clear()
    _CUSTOM.update(saved)


def test_the_page_has_its_examples():
    blocks = python_blocks(PAGE.read_text())
    assert len(blocks) == 8
    assert "class NumberLine(TextEnv)" in blocks[0] and "class NumberLineExpert(Reflector)" in blocks[4]
    assert "class GuessTheNumber:" in blocks[3]   # an environment written for TRL's GRPOTrainer


def test_every_code_block_of_extending_md_runs(page_namespace, tmp_path):
    for index, block in enumerate(python_blocks(PAGE.read_text())):
        try:
            exec(compile(block, f"docs/extending.md, block {index + 1}", "exec"), page_namespace)
        except Exception as error:   # name the block that broke
            raise AssertionError(f"docs/extending.md, block {index + 1} failed: {type(error).__name__}: {error}") from error
    ns = page_namespace
    # the environment: registered, checked, rolled out with its true state recorded
    ns["check_text_env"](ns["make_env"]("numberline", length=4))   # raises naming a broken rule
    assert len(set(ns["trajectories"]["episode_id"])) == 4 and all(ns["trajectories"]["env_state"])
    # the TRL environment: its tools are the actions, its get_reward() the reward of each episode's last step
    guesses = ns["guesses"]
    assert ns["game"].actions == ["higher", "lower", "submit"] and set(guesses["action_played"]) <= {"higher", "lower", "submit"}
    assert len(set(guesses["episode_id"])) == 4 and set(guesses["env_id"]) == {"GuessTheNumber"}
    for row in guesses:
        last = row["terminated"] or row["truncated"]
        assert row["reward"] == 0.0 or (last and row["action_played"] == "submit")
    # the reflector: feedback and optimal actions on every step, and a cache that answers them all again
    reflected = ns["reflected"]
    assert all(f[0].endswith("is the best action here.") for f in reflected["feedback"])
    assert all(o == [a[0]] for o, a in zip(reflected["optimal_actions"], reflected["feedback_action"]))
    assert (tmp_path / "numberline-reflections.jsonl").stat().st_size > 0
    assert ns["reloaded"].hits == len(reflected)
    # the trainer: one iteration on the custom environment, all of it with feedback
    records = ns["trainer"].iteration_records()
    assert len(records) == 1 and records[0]["feedback_fraction"] == 1.0 and records[0]["update_steps"] >= 1
    assert (tmp_path / "numberline-run/trajectories/iteration-0000/rows").is_dir()
    assert "agreement/argmax" in records[0]
