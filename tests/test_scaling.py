"""docs/scaling.md: the accelerate config files of examples/accelerate/ go through accelerate's own
loader and launch-argument processing (no GPU here: nothing is launched), and the single-device
settings the page recommends for larger models train: activation checkpointing (the shared-prefix
update falls back to whole prompts) and bf16 weights through ``model_init_kwargs``."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from ricol_trl import RICOLTrainer
from ricol_trl.reflectors import KeyDoorHindsightReflector

from test_trainer import config, lora, split_state

ROOT = Path(__file__).resolve().parents[1]
CONFIGS = ROOT / "examples" / "accelerate"

# file -> (distributed type, launcher flag, fields the file must set)
EXPECTED = {
    "ddp.yaml": ("MULTI_GPU", "multi_gpu", {}),
    "deepspeed_zero2.yaml": ("DEEPSPEED", "use_deepspeed", {"zero_stage": 2, "offload_optimizer_device": "none"}),
    "deepspeed_zero3.yaml": ("DEEPSPEED", "use_deepspeed", {"zero_stage": 3, "zero3_save_16bit_model": True}),
    "fsdp.yaml": ("FSDP", "use_fsdp", {"fsdp_version": 2, "fsdp_state_dict_type": "FULL_STATE_DICT",
                                       "fsdp_auto_wrap_policy": "TRANSFORMER_BASED_WRAP"}),
}


def test_every_shipped_config_is_checked():
    assert sorted(p.name for p in CONFIGS.glob("*.yaml")) == sorted(EXPECTED)


@pytest.mark.parametrize("name", sorted(EXPECTED))
def test_accelerate_loads_the_config_with_its_own_loader(name):
    from accelerate.commands.config.config_args import ClusterConfig, load_config_from_file
    from accelerate.utils import DistributedType

    distributed, _, fields = EXPECTED[name]
    loaded = load_config_from_file(str(CONFIGS / name))   # unknown top-level keys raise here
    assert isinstance(loaded, ClusterConfig)
    assert loaded.distributed_type == DistributedType[distributed]
    assert loaded.mixed_precision == "bf16" and loaded.num_machines == 1 and loaded.num_processes == 2
    assert loaded.use_cpu is False
    nested = loaded.deepspeed_config if distributed == "DEEPSPEED" else loaded.fsdp_config
    for key, value in fields.items():
        assert nested[key] == value, (name, key)
    if distributed == "MULTI_GPU":
        assert loaded.deepspeed_config == {} and loaded.fsdp_config == {}


@pytest.mark.parametrize("name", sorted(EXPECTED))
def test_accelerate_launch_reads_every_key_of_the_config(name, monkeypatch):
    """What ``accelerate launch --config_file F -m ricol_trl.cli train ...`` makes of the file, up
    to the environment of the processes it would start: every nested key is a launch option (the
    launcher copies nested keys without checking them, so a misspelt one would pass silently)."""
    from accelerate.commands.launch import _validate_launch_command, launch_command_parser
    from accelerate.utils.launch import prepare_deepspeed_cmd_env, prepare_multi_gpu_env

    monkeypatch.delenv("ACCELERATE_MIXED_PRECISION", raising=False)
    distributed, flag, fields = EXPECTED[name]
    parser = launch_command_parser()
    argv = ["--config_file", str(CONFIGS / name), "-m", "ricol_trl.cli", "train", "--config", "run.yaml"]
    options = set(vars(parser.parse_args(argv)))
    from accelerate.commands.config.config_args import load_config_from_file

    loaded = load_config_from_file(str(CONFIGS / name))
    for section in ("deepspeed_config", "fsdp_config"):
        for key in getattr(loaded, section):
            option = key if section != "fsdp_config" or key.startswith("fsdp") else "fsdp_" + key
            assert option in options, f"{name}: {section}.{key} is not an accelerate launch option"

    args, defaults, from_config = _validate_launch_command(parser.parse_args(argv))
    assert getattr(args, flag) is True
    assert args.module and args.training_script == "ricol_trl.cli"
    assert args.training_script_args == ["train", "--config", "run.yaml"]
    assert args.num_processes == 2 and args.mixed_precision == "bf16"
    for key, value in fields.items():
        assert getattr(args, key) == value, (name, key)
    if distributed == "DEEPSPEED":   # as accelerate's launch_command does before deepspeed_launcher
        args.deepspeed_fields_from_accelerate_config = ",".join(
            list(defaults.deepspeed_config) + (["mixed_precision"] if from_config else []))
        _, env = prepare_deepspeed_cmd_env(args)
        assert env["ACCELERATE_USE_DEEPSPEED"] == "true"
        assert env["ACCELERATE_DEEPSPEED_ZERO_STAGE"] == str(fields["zero_stage"])
    else:
        env = prepare_multi_gpu_env(args)
        if distributed == "FSDP":
            assert env["ACCELERATE_USE_FSDP"] == "true" and env["FSDP_VERSION"] == "2"
        else:
            assert "ACCELERATE_USE_FSDP" not in env
    # the Trainer's TrainingArguments read this one: the update autocasts in bf16
    assert env["ACCELERATE_MIXED_PRECISION"] == "bf16"


def _train(trainer):
    lora_before, base_before = split_state(trainer.model)
    trainer.train()
    lora_after, base_after = split_state(trainer.model)
    losses = [e["loss"] for e in trainer.state.log_history if "loss" in e]
    assert losses and all(torch.isfinite(torch.tensor(losses)))
    assert any(not torch.equal(lora_before[n], lora_after[n]) for n in lora_before)
    assert all(torch.equal(base_before[n], base_after[n]) for n in base_before)
    return losses


@pytest.mark.parametrize("loss_type", ["target", "token_awr"])
def test_training_under_activation_checkpointing(tmp_path, loss_type, monkeypatch):
    from ricol_trl import losses
    from ricol_trl.models import make_tiny_model

    model, tokenizer = make_tiny_model()
    trainer = RICOLTrainer(model, args=config(tmp_path, activation_checkpointing=True, loss_type=loss_type,
                                              eval_episodes=0),
                           env="keydoor", reflector=KeyDoorHindsightReflector(), processing_class=tokenizer,
                           peft_config=lora())
    seen = []
    original = losses._checkpointing

    def spy(model):
        result = original(model)
        if torch.is_grad_enabled():   # the update's forwards (the fit metrics run without gradients)
            seen.append(result)
        return result

    monkeypatch.setattr(losses, "_checkpointing", spy)
    _train(trainer)
    # the Trainer switched checkpointing on, and the update saw it (no shared prefix there)
    assert any(getattr(m, "gradient_checkpointing", False) for m in trainer.model.modules())
    assert len(seen) >= 2 and all(seen)


def test_bf16_weights_through_model_init_kwargs(tmp_path):
    trainer = RICOLTrainer("tiny", args=config(tmp_path, model_init_kwargs={"dtype": "bfloat16"}, bf16=True,
                                               scoring_precision="bf16", eval_episodes=0),
                           env="keydoor", reflector=KeyDoorHindsightReflector(), peft_config=lora())
    dtypes = {p.dtype for n, p in trainer.model.named_parameters() if "lora_" not in n}
    assert dtypes == {torch.bfloat16}
    _train(trainer)


# ------------------------------------------------------------------ benchmarks/cost/gpu_check.sh
def _gpu_check(*args: str, **env: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(ROOT / "benchmarks/cost/gpu_check.py"), *args], capture_output=True,
                          text=True, timeout=600, cwd=str(ROOT), env={**os.environ, "OMP_NUM_THREADS": "1", **env})


def test_gpu_check_smoke_run_reports_the_updates_tokens_per_second(tmp_path):
    out = tmp_path / "gpu_check.json"
    result = _gpu_check("--device", "cpu", "--models", "tiny", "--episodes", "2", "--output", str(out))
    assert result.returncode == 0, result.stderr[-2000:]
    (run,) = json.loads(out.read_text())["runs"]
    assert run["model"] == "tiny" and run["rows"] > 0 and run["update_steps"] >= 1
    # the update forwarded at least every row's prompt once, with gradients
    assert run["update_tokens"] > run["rows"] and run["update_tokens_per_s"] > 0
    assert set(run["times"]) >= {"time/rollout", "time/score", "time/train"}


def test_gpu_check_refuses_without_a_gpu():
    result = _gpu_check("--models", "tiny", CUDA_VISIBLE_DEVICES="")
    assert result.returncode == 2 and "no CUDA GPU visible" in result.stderr
