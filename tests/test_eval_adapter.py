"""``ricol-trl eval --adapter``: a trained adapter (a run's output_dir) evaluated on held-out
episodes, its success rate printed with the 95 % interval; training seeds are flagged."""

from __future__ import annotations

import json
import re

import pytest

from ricol_trl.cli import main
from ricol_trl.trajectories import success_interval


@pytest.fixture(scope="module")
def trained_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("adapter") / "run"
    assert main(["train", "--model", "tiny", "--env", "keydoor", "--output_dir", str(out), "--num_iterations", "1",
                 "--episodes_per_iteration", "2", "--num_envs", "2", "--updates_per_iteration", "2",
                 "--per_device_train_batch_size", "2", "--max_episode_steps", "4", "--lora_r", "4",
                 "--learning_rate", "0.01", "--disable_tqdm", "true", "--use_cpu", "true",
                 "--evaluate_before", "false", "--evaluate_after", "false"]) == 0
    assert (out / "adapter_config.json").exists()
    return out


def test_eval_takes_a_trained_adapter_and_prints_the_interval(trained_run, tmp_path, capsys):
    from peft import PeftModel

    from ricol_trl.cli import load_adapter
    from ricol_trl.models import load_model

    model, tokenizer = load_adapter(*load_model("tiny"), str(trained_run))
    assert isinstance(model, PeftModel)
    trained = [p for n, p in model.named_parameters() if "lora_B" in n]
    assert trained and any(p.abs().sum() > 0 for p in trained)   # the saved update, not a fresh adapter

    capsys.readouterr()
    assert main(["eval", "--model", "tiny", "--adapter", str(trained_run), "--env", "keydoor", "--episodes", "4",
                 "--num-envs", "4", "--seed", "100000", "--history-window", "2", "--max-episode-steps", "6",
                 "--no-progress", "--output-dir", str(tmp_path / "eval")]) == 0
    out = capsys.readouterr().out
    summary = json.loads((tmp_path / "eval/summary.json").read_text())
    assert summary["adapter"] == str(trained_run) and summary["episodes"] == 4
    low, high = success_interval(summary["success_rate"], 4)
    line = (f"keydoor: 4 episodes (seeds 100000-100003), success rate {summary['success_rate']:.1%} "
            f"(95 % interval {low:.1%}-{high:.1%}), mean return")
    assert line in out, out
    assert f"none of these seeds was a training episode of {trained_run}" in out
    assert summary["success_interval"] == pytest.approx([low, high])


def test_eval_flags_training_seeds_and_refuses_a_folder_without_an_adapter(trained_run, tmp_path, capsys):
    capsys.readouterr()
    assert main(["eval", "--model", "tiny", "--adapter", str(trained_run), "--env", "keydoor", "--episodes", "2",
                 "--num-envs", "2", "--seed", "0", "--max-episode-steps", "4", "--no-progress",
                 "--output-dir", str(tmp_path / "eval")]) == 0
    out = capsys.readouterr().out
    assert re.search(r"warning: 2 of these 2 seeds were training episodes of .*: give --seed 100000", out), out
    with pytest.raises(SystemExit, match="holds no adapter_config.json"):
        main(["eval", "--model", "tiny", "--adapter", str(tmp_path), "--env", "keydoor", "--episodes", "1",
              "--num-envs", "1", "--no-progress", "--output-dir", str(tmp_path / "eval2")])


def test_eval_reads_a_config_file_and_flags_override_it(tmp_path, capsys):
    config = tmp_path / "eval.yaml"
    config.write_text("model: tiny\nenv: keydoor\nepisodes: 3\nnum_envs: 3\nmax-episode-steps: 2\nno_progress: true\n"
                      f"output_dir: {tmp_path / 'from_file'}\n")
    assert main(["eval", "--config", str(config), "--episodes", "2", "--policy", "random"]) == 0
    summary = json.loads((tmp_path / "from_file" / "summary.json").read_text())
    assert summary["episodes"] == 2 and summary["envs"] == ["keydoor"]   # the flag beat the file's 3
    assert summary["mean_length"] <= 2 and summary["policy"] == "random"   # the file's step cap, the flag's policy
    config.write_text("model: tiny\nepisodez: 3\n")
    with pytest.raises(SystemExit, match="unknown option.*episodez"):
        main(["eval", "--config", str(config)])


def test_eval_loop_escape_is_recorded_and_changes_the_play(tmp_path):
    import datasets

    argv = ["eval", "--model", "tiny", "--env", "babyai/goto", "--episodes", "3", "--num-envs", "3", "--seed", "100000",
            "--max-episode-steps", "12", "--no-progress"]
    assert main([*argv, "--output-dir", str(tmp_path / "plain")]) == 0
    assert main([*argv, "--loop-escape", "--output-dir", str(tmp_path / "escape")]) == 0
    plain, escape = (json.loads((tmp_path / d / "summary.json").read_text()) for d in ("plain", "escape"))
    assert (plain["loop_escape"], escape["loop_escape"]) == (False, True) and escape["greedy"]
    rows = {d: datasets.load_from_disk(str(tmp_path / d / "trajectories")) for d in ("plain", "escape")}
    # both start with the argmax; they part where plain greedy play meets an observation again
    assert [r["action"] for r in rows["plain"] if r["step"] == 0] == [r["action"] for r in rows["escape"] if r["step"] == 0]
    assert rows["plain"]["action"] != rows["escape"]["action"]
