"""The example configs under ``examples/``: ``inherit`` resolution, every option known, and every
per-task recipe running as written (tiny model, shrunk sizes)."""

from __future__ import annotations

from pathlib import Path

import pytest

from ricol_trl.cli import main, train_config_values
from ricol_trl.envs import step_cap
from ricol_trl.reflectors import make_reflector

from example_runs import run_example_shrunk

ROOT = Path(__file__).resolve().parents[1]
TRAIN_EXAMPLES = sorted((ROOT / "examples").glob("train_*.yaml"))
# one recipe per BabyAI task of BALROG, each named by its task
TASK_EXAMPLES = {f"babyai/{task}": ROOT / "examples" / f"train_babyai_{task}.yaml"
                 for task in ("goto", "pickup", "open", "putnext", "pick_up_seq_go_to")}


def test_every_babyai_task_has_a_recipe_that_trains_on_it():
    for env_id, path in TASK_EXAMPLES.items():
        assert path in TRAIN_EXAMPLES, f"no recipe for {env_id}"
        values = train_config_values(path)
        assert values["env"] == env_id
        assert values["output_dir"] == f"outputs/{path.stem}"
        # the reflector it names can serve its environment (built as the command line builds it)
        make_reflector(values["reflector"], env_id, style=values.get("reflector_style"),
                       unseen=values.get("reflector_unseen"))
        # training episodes are capped below the task's own cap, which evaluation plays to
        assert values["max_episode_steps"] <= step_cap(env_id)


@pytest.mark.parametrize("path", TRAIN_EXAMPLES, ids=lambda p: p.stem)
def test_every_train_example_names_known_options_only(path):
    values = train_config_values(path)   # exits on an unknown option
    assert values["model"] == "default" and values["num_iterations"] >= 1


def write(path: Path, text: str) -> Path:
    path.write_text(text)
    return path


def test_inherit_reads_the_base_first_and_lets_the_file_override_it(tmp_path):
    (tmp_path / "recipes").mkdir()
    write(tmp_path / "base.yaml", "env: babyai/goto\nnum_iterations: 3\nreflector_style: action\nseed: 4\n")
    middle = write(tmp_path / "recipes" / "middle.yaml", "inherit: ../base.yaml\nnum_iterations: 5\n")
    top = write(tmp_path / "recipes" / "top.yaml", "inherit: middle.yaml\nreflector_style: null\nenv: babyai/pickup\n")
    assert train_config_values(middle) == {"env": "babyai/goto", "num_iterations": 5, "reflector_style": "action", "seed": 4}
    # paths are relative to the inheriting file's folder; null sets the option back to its default
    assert train_config_values(top) == {"env": "babyai/pickup", "num_iterations": 5, "reflector_style": None, "seed": 4}


def test_inherit_refuses_cycles_missing_files_and_unknown_options_with_one_line(tmp_path):
    a = write(tmp_path / "a.yaml", "inherit: b.yaml\nseed: 1\n")
    write(tmp_path / "b.yaml", "inherit: a.yaml\n")
    with pytest.raises(SystemExit, match="inherits from itself through"):
        train_config_values(a)
    lost = write(tmp_path / "lost.yaml", "inherit: nowhere.yaml\n")
    with pytest.raises(SystemExit, match=r"no config file .*nowhere.yaml \(inherited by .*lost.yaml\)"):
        train_config_values(lost)
    bad = write(tmp_path / "bad.yaml", "inherit: [a.yaml, b.yaml]\n")
    with pytest.raises(SystemExit, match="'inherit' in .*bad.yaml must name one YAML file"):
        train_config_values(bad)
    write(tmp_path / "typo_base.yaml", "num_iteratoins: 2\n")
    typo = write(tmp_path / "typo.yaml", "inherit: typo_base.yaml\n")
    with pytest.raises(SystemExit, match=r"unknown option\(s\) in .*typo_base.yaml: num_iteratoins"):
        train_config_values(typo)


def test_eval_configs_inherit_too(tmp_path, capsys):
    base = write(tmp_path / "base.yaml", "env: keydoor\nmodel: tiny\nepisodes: 2\nnum_envs: 2\n")
    top = write(tmp_path / "top.yaml", f"inherit: {base.name}\nepisodes: 1\nnum_envs: 1\noutput_dir: {tmp_path / 'out'}\n")
    assert main(["eval", "--config", str(top), "--no-progress"]) == 0
    assert "1 episodes" in capsys.readouterr().out


@pytest.mark.parametrize("task", ["pickup", "open", "putnext", "pick_up_seq_go_to"])
def test_each_task_recipe_runs_as_written(task, tmp_path, capsys):
    summary = run_example_shrunk(TASK_EXAMPLES[f"babyai/{task}"], tmp_path / "run", capsys, max_episode_steps=4)
    assert summary["iterations"][0]["rows"] > 0


def test_the_aggregation_recipe_runs_as_written(tmp_path, capsys):
    path = ROOT / "examples" / "train_babyai_pick_up_seq_go_to_aggregate.yaml"
    values = train_config_values(path)
    assert values["aggregate_iterations"] == -1 and values["advantage_estimator"] == "labels"
    summary = run_example_shrunk(path, tmp_path / "run", capsys, max_episode_steps=4)
    assert summary["iterations"][0]["rows"] > 0 and summary["iterations"][0]["aggregated_rows"] == 0


def test_the_class_balanced_recipe_runs_as_written(tmp_path, capsys):
    path = ROOT / "examples" / "train_babyai_putnext_balance.yaml"
    values = train_config_values(path)
    assert values["label_balance"] == 1.0 and values["aggregate_iterations"] == -1 and values["env"] == "babyai/putnext"
    summary = run_example_shrunk(path, tmp_path / "run", capsys, max_episode_steps=4)
    assert summary["iterations"][0]["rows"] > 0 and summary["iterations"][0]["update_steps"] > 0


def test_the_expert_start_recipe_runs_as_written(tmp_path, capsys):
    path = ROOT / "examples" / "train_babyai_putnext_expert_start.yaml"
    values = train_config_values(path)
    assert values["expert_start"] == 1.0 and values["label_balance"] == 1.0 and values["reflector"] == "trajectory"
    summary = run_example_shrunk(path, tmp_path / "run", capsys, max_episode_steps=4)
    assert summary["iterations"][0]["rows"] > 0 and summary["iterations"][0]["update_steps"] > 0


@pytest.mark.parametrize("path", [p for p in TRAIN_EXAMPLES if p.stem.startswith("train_babaisai_")], ids=lambda p: p.stem)
def test_each_babaisai_recipe_runs_as_written(path, tmp_path, capsys):
    summary = run_example_shrunk(path, tmp_path / "run", capsys, max_episode_steps=4)
    record = summary["iterations"][0]
    assert record["rows"] > 0 and record["update_steps"] > 0
    # the planner names a move at every step of an unsolved level: every row has a target to fit
    assert record["feedback_fraction"] == 1.0
