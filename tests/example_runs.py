"""Run an example YAML of ``ricol-trl train`` as written, on the tiny model with shrunk sizes."""

from __future__ import annotations

import json
from pathlib import Path


def run_example_shrunk(config_file: Path, output_dir: Path, capsys, max_episode_steps: int = 4) -> dict:
    """Every option of ``config_file`` is accepted; only the model and the sizes are shrunk. Checks
    the before/after lines and the single iteration's record; returns the run's summary.json."""
    from ricol_trl.cli import main

    assert main(["train", "--config", str(config_file), "--model", "tiny", "--output_dir", str(output_dir),
                 "--num_iterations", "1", "--episodes_per_iteration", "2", "--num_envs", "2",
                 "--max_episode_steps", str(max_episode_steps), "--eval_episodes", "2", "--agreement_states", "2",
                 "--per_device_train_batch_size", "2", "--disable_tqdm", "true", "--use_cpu", "true"]) == 0
    out = capsys.readouterr().out
    assert "before training: greedy success" in out and "after training : greedy success" in out
    assert "expert agreement on 2 held-out states" in out
    summary = json.loads((Path(output_dir) / "summary.json").read_text())
    assert [r["iteration"] for r in summary["iterations"]] == [0]
    return summary
