"""Every mistake the arguments show fails before the model's weights load: an unknown environment id,
reflector or estimator/reflector pairing, an unwritable output folder, a model or adapter path where
no folder is -- in ``ricol-trl train``, ``ricol-trl eval`` and ``RICOLTrainer(...)``.

Each test puts a spy in place of every loader the code paths reach (``load_model`` where each
caller looks it up, the tiny model's builder, ``from_pretrained`` of transformers and peft): it
records the call and raises, so a check that ran after a load would fail with the spy's error, not
the one expected. The first tests show that the spy does catch a load."""

from __future__ import annotations

import re

import pytest

from ricol_trl import models
from ricol_trl.cli import main, run_train
from ricol_trl.reflectors import BabyAIHindsightReflector
from ricol_trl.trainer import RICOLConfig, RICOLTrainer


class WeightsLoaded(Exception):
    """Raised by the spy: the code got as far as loading weights."""


@pytest.fixture
def loads(monkeypatch):
    """The loads attempted (a list of what was asked for); each attempt raises WeightsLoaded."""
    import peft
    import transformers

    from ricol_trl.trainer import inputs

    calls: list = []

    def spy(*args, **kwargs):
        calls.append(args[:1] or kwargs)
        raise WeightsLoaded(f"weights loaded: {args[:1]}")

    monkeypatch.setattr(models, "load_model", spy)            # ricol-trl train / eval import it when run
    monkeypatch.setattr(inputs, "load_model", spy)            # RICOLTrainer with a model id
    monkeypatch.setattr(models, "make_tiny_model", spy)
    monkeypatch.setattr(transformers.AutoModelForCausalLM, "from_pretrained", spy)
    monkeypatch.setattr(peft.PeftModel, "from_pretrained", spy)
    return calls


def train_argv(tmp_path, *extra: str) -> list[str]:
    return ["--model", "tiny", "--env", "babyai/goto", "--output_dir", str(tmp_path / "run"), "--use_cpu", "true",
            "--disable_tqdm", "true", *extra]


def eval_argv(tmp_path, *extra: str) -> list[str]:
    return ["eval", "--model", "tiny", "--env", "babyai/goto", "--episodes", "1", "--num-envs", "1",
            "--output-dir", str(tmp_path / "eval"), "--no-progress", *extra]


def config(tmp_path, **overrides) -> RICOLConfig:
    values = dict(output_dir=str(tmp_path / "out"), num_iterations=1, episodes_per_iteration=2, num_envs=2,
                  updates_per_iteration=1, max_episode_steps=5, per_device_train_batch_size=2, eval_episodes=0,
                  disable_tqdm=True, use_cpu=True)
    values.update(overrides)
    return RICOLConfig(**values)


def unwritable(tmp_path) -> str:
    """A folder below a regular file: not writable, even for root."""
    (tmp_path / "file").write_text("x")
    return str(tmp_path / "file" / "out")


# ---------------------------------------------------------------------------------- the spy works
def test_valid_arguments_reach_the_loader(tmp_path, loads):
    with pytest.raises(WeightsLoaded):
        run_train(train_argv(tmp_path))
    with pytest.raises(WeightsLoaded):
        main(eval_argv(tmp_path))
    with pytest.raises(WeightsLoaded):
        RICOLTrainer("some/model-id", args=config(tmp_path), env="babyai/goto", reflector=BabyAIHindsightReflector())
    assert loads == [("tiny",), ("tiny",), ("some/model-id",)]
    assert (tmp_path / "run").is_dir() and (tmp_path / "out").is_dir()   # output_dir checked (and made) first


# ---------------------------------------------------------------------------------- ricol-trl train
def test_train_unknown_env_id_names_the_close_match_before_loading(tmp_path, loads, capsys):
    argv = train_argv(tmp_path, "--env", "babyai/gotoo")
    with pytest.raises(ValueError, match=r"unknown environment id 'babyai/gotoo'\. Did you mean: babyai/goto,"):
        run_train(argv)
    assert main(["train", *argv]) == 1   # the command: one line, status 1
    assert "Did you mean: babyai/goto," in capsys.readouterr().err
    # the environment is checked before anything else: the output folder is not even made
    assert loads == [] and not (tmp_path / "run").exists()


def test_train_one_unknown_id_among_several_fails_too(tmp_path, loads):
    with pytest.raises(ValueError, match=r"unknown environment id 'keydor'\. Did you mean: keydoor\?"):
        run_train(train_argv(tmp_path, "--env", "babyai/goto,keydor"))
    assert loads == []


def test_train_unknown_reflector_name_before_loading(tmp_path, loads):
    with pytest.raises(SystemExit, match=r"--reflector must be expert, trajectory, self, openai or none, got 'expret'"):
        run_train(train_argv(tmp_path, "--reflector", "expret"))
    # refused whatever the estimator, even one that reads no reflector
    with pytest.raises(SystemExit, match=r"--reflector must be .* got 'expret'"):
        run_train(train_argv(tmp_path, "--reflector", "expret", "--advantage_estimator", "rwr",
                             "--loss_type", "token_awr"))
    assert loads == []


def test_train_reflector_that_cannot_serve_the_env_before_loading(tmp_path, loads):
    with pytest.raises(ValueError, match="the trajectory reflector reads BabyAI-Text episodes only"):
        run_train(train_argv(tmp_path, "--env", "keydoor", "--reflector", "trajectory"))
    with pytest.raises(ValueError, match="reflector_unseen applies to BabyAI's reflectors only"):
        run_train(train_argv(tmp_path, "--env", "keydoor", "--reflector_unseen", "search"))
    with pytest.raises(SystemExit, match="--reflector_prompt must be 'default' or 'hindsight'"):
        run_train(train_argv(tmp_path, "--reflector", "self", "--reflector_prompt", "hindsigth"))
    assert loads == []


def test_train_estimator_without_the_reflector_it_needs_before_loading(tmp_path, loads):
    # --reflector self gives free-text feedback, which advantage_estimator='expert' cannot read
    with pytest.raises(ValueError, match="advantage_estimator='expert' needs a scripted expert reflector"):
        run_train(train_argv(tmp_path, "--reflector", "self", "--advantage_estimator", "expert"))
    with pytest.raises(ValueError, match="advantage_estimator='ricl' needs a reflector"):
        run_train(train_argv(tmp_path, "--reflector", "none"))
    with pytest.raises(ValueError, match="kl_coef > 0 needs adapters"):
        run_train(train_argv(tmp_path, "--lora_r", "0", "--kl_coef", "0.1"))
    with pytest.raises(ValueError, match="base_anchor=0.5 needs the reference critic"):
        run_train(train_argv(tmp_path, "--lora_r", "0", "--base_anchor", "0.5"))
    with pytest.raises(ValueError, match="base_anchor=0.5 anchors RICOL's target"):
        run_train(train_argv(tmp_path, "--icl_scorer", "policy", "--base_anchor", "0.5"))
    with pytest.raises(ValueError, match=r"base_anchor must be a number in \[0, 1\]"):
        run_train(train_argv(tmp_path, "--base_anchor", "2"))
    assert loads == []


def test_train_unwritable_output_dir_before_loading(tmp_path, loads):
    with pytest.raises(PermissionError, match=r"output_dir '.*file/out' is not writable \(Not a directory\)"):
        run_train(["--model", "tiny", "--output_dir", unwritable(tmp_path), "--use_cpu", "true"])
    assert loads == []


@pytest.mark.parametrize("path", ["/nonexistent/model", "./no/such/model", "~/no-such-model-folder",
                                  "runs/v1/model"])
def test_train_missing_model_path_names_it_before_loading(tmp_path, loads, monkeypatch, path):
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("HOME", str(tmp_path))
    with pytest.raises(SystemExit, match=rf"^ricol-trl train: --model {re.escape(path)}: no such directory; give a "
                                         "model folder that exists"):
        run_train(train_argv(tmp_path, "--model", path))
    assert loads == [] and not (tmp_path / "run").exists()   # nor is output_dir made for a run that cannot start


def test_train_model_path_that_is_a_file_before_loading(tmp_path, loads):
    weights = tmp_path / "model.safetensors"
    weights.write_bytes(b"")
    with pytest.raises(SystemExit, match=rf"--model {re.escape(str(weights))}: not a directory"):
        run_train(train_argv(tmp_path, "--model", str(weights)))
    assert loads == []


# ---------------------------------------------------------------------------------- ricol-trl eval
def test_eval_unknown_env_id_before_loading(tmp_path, loads):
    with pytest.raises(SystemExit, match=r"^ricol-trl eval: unknown environment id 'babyai/gotoo'\. Did you mean: "
                                         "babyai/goto,"):
        main(eval_argv(tmp_path, "--env", "babyai/gotoo"))
    assert loads == [] and not (tmp_path / "eval").exists()


def test_eval_missing_model_path_before_loading(tmp_path, loads):
    missing = str(tmp_path / "no" / "model")
    with pytest.raises(SystemExit, match=rf"^ricol-trl eval: --model {re.escape(missing)}: no such directory"):
        main(eval_argv(tmp_path, "--model", missing))
    assert loads == []


def test_eval_missing_adapter_path_before_loading(tmp_path, loads):
    missing = str(tmp_path / "outputs" / "no-such-run")
    with pytest.raises(SystemExit, match=rf"^ricol-trl eval: --adapter {re.escape(missing)}: no such directory; give "
                                         "the output_dir of a ricol-trl train run"):
        main(eval_argv(tmp_path, "--adapter", missing))
    # a folder that is not an adapter is seen before the model loads too
    with pytest.raises(SystemExit, match="holds no adapter_config.json"):
        main(eval_argv(tmp_path, "--adapter", str(tmp_path)))
    assert loads == []


def test_eval_negative_history_window_before_loading(tmp_path, loads):
    with pytest.raises(SystemExit, match=r"^ricol-trl eval: --history-window: history_window must be an integer >= 0, got -1$"):
        main(eval_argv(tmp_path, "--history-window", "-1"))
    assert loads == []


def test_eval_loop_escape_without_greedy_scoring_before_loading(tmp_path, loads):
    for extra in (["--sample"], ["--policy", "generation"]):
        with pytest.raises(SystemExit, match=r"^ricol-trl eval: --loop-escape re-ranks a greedy scoring policy's actions"):
            main(eval_argv(tmp_path, "--loop-escape", *extra))
    assert loads == []


def test_eval_unwritable_output_dir_before_loading(tmp_path, loads):
    with pytest.raises(SystemExit, match=r"^ricol-trl eval: --output-dir '.*file/out' is not writable"):
        main(eval_argv(tmp_path, "--output-dir", unwritable(tmp_path)))
    assert loads == []


# ---------------------------------------------------------------------------------- RICOLTrainer
def test_trainer_unknown_env_id_before_loading(tmp_path, loads):
    with pytest.raises(ValueError, match=r"unknown environment id 'babyai/gotoo'\. Did you mean: babyai/goto,"):
        RICOLTrainer("some/model-id", args=config(tmp_path), env="babyai/gotoo", reflector=BabyAIHindsightReflector())
    with pytest.raises(ValueError, match=r"unknown environment id 'babyai/gotoo'"):   # the evaluation's too
        RICOLTrainer("some/model-id", args=config(tmp_path), env="babyai/goto", eval_env=["keydoor", "babyai/gotoo"],
                     reflector=BabyAIHindsightReflector())
    assert loads == [] and not (tmp_path / "out").exists()


def test_trainer_missing_reflector_before_loading(tmp_path, loads):
    with pytest.raises(ValueError, match="advantage_estimator='ricl' needs a reflector"):
        RICOLTrainer("some/model-id", args=config(tmp_path), env="babyai/goto")
    assert loads == []


def test_trainer_unwritable_output_dir_before_loading(tmp_path, loads):
    with pytest.raises(PermissionError, match=r"output_dir '.*file/out' is not writable"):
        RICOLTrainer("some/model-id", args=config(tmp_path, output_dir=unwritable(tmp_path)), env="babyai/goto",
                     reflector=BabyAIHindsightReflector())
    assert loads == []


def test_trainer_missing_model_path_names_it_before_loading(tmp_path, loads):
    missing = str(tmp_path / "checkpoints" / "final")
    with pytest.raises(FileNotFoundError, match=rf"model {re.escape(repr(missing))}: no such directory"):
        RICOLTrainer(missing, args=config(tmp_path), env="babyai/goto", reflector=BabyAIHindsightReflector())
    assert loads == [] and not (tmp_path / "out").exists()


def test_trainer_model_options_before_loading(tmp_path, loads):
    with pytest.raises(ValueError, match=r"unsupported model_init_kwargs: \['device_map'\]"):
        RICOLTrainer("some/model-id", args=config(tmp_path, model_init_kwargs={"device_map": "auto"}),
                     env="babyai/goto", reflector=BabyAIHindsightReflector())
    with pytest.raises(ValueError, match="icl_scorer='reference' needs adapters"):
        RICOLTrainer("some/model-id", args=config(tmp_path, icl_scorer="reference"), env="babyai/goto",
                     reflector=BabyAIHindsightReflector())
    with pytest.raises(TypeError, match="peft_config must be a peft.PeftConfig"):
        RICOLTrainer("some/model-id", args=config(tmp_path), env="babyai/goto", reflector=BabyAIHindsightReflector(),
                     peft_config={"r": 4})
    assert loads == []


# ---------------------------------------------------------------------------------- load_model itself
def test_load_model_refuses_a_missing_path_before_from_pretrained(tmp_path, monkeypatch):
    import transformers

    calls = []
    monkeypatch.setattr(transformers.AutoModelForCausalLM, "from_pretrained", lambda *a, **k: calls.append(a))
    missing = str(tmp_path / "a" / "b")
    with pytest.raises(FileNotFoundError, match=rf"model {re.escape(repr(missing))}: no such directory; give a model "
                                                "folder that exists"):
        models.load_model(missing)
    assert calls == []


@pytest.mark.parametrize("name, path", [
    ("/abs/model", True), ("./model", True), ("../model", True), ("~/model", True), (".", True),
    ("a/b/c", True), ("C:/models/x", True), ("my model", True), ("org/name--x", True), ("org/", True),
    ("model", False), ("org/name", False), ("Qwen/Qwen2.5-1.5B-Instruct", False), ("outputs/run", False),
])
def test_looks_like_path_tells_paths_from_hub_ids(name, path):
    assert models.looks_like_path(name) is path


def test_model_path_problem_passes_what_may_load(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "outputs" / "run").mkdir(parents=True)
    for fine in (None, "default", "tiny", "tiny-qwen2", models.DEFAULT_MODEL_NAME, "org/name", str(tmp_path),
                 "./outputs/run", "outputs/run", "outputs/missing"):   # the last: maybe a Hub id
        assert models.model_path_problem(fine) is None, fine
    assert models.model_path_problem("./outputs/missing") == "no such directory"


def test_the_train_command_destroys_the_process_group_it_ran_in_even_when_it_fails(tmp_path, loads):
    # under `accelerate launch` the group would otherwise be torn down by the interpreter's exit,
    # where gloo's threads can abort a process whose run had finished
    import torch.distributed as dist

    dist.init_process_group("gloo", init_method=f"file://{tmp_path / 'store'}", rank=0, world_size=1)
    try:
        with pytest.raises(SystemExit, match="--reflector must be"):
            main(["train", *train_argv(tmp_path, "--reflector", "expret")])
        assert not dist.is_initialized()
    finally:
        if dist.is_initialized():
            dist.destroy_process_group()
