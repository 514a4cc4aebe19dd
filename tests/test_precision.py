"""What ``"auto"`` precision resolves to, and ``$RICOL_TRL_PRECISION`` forcing it for the whole
process: the hardware rule, the override's values, and the override reaching every ``"auto"``
call site (the scorer, the trainer's rollouts, in-context scoring and evaluation, ``ricol-trl
eval``), checked by the autocast state of the forwards that actually ran."""

from __future__ import annotations

import json

import pytest
import torch
from peft import LoraConfig

import ricol_trl.scoring as scoring
from ricol_trl import RICOLConfig, RICOLTrainer
from ricol_trl.models import make_tiny_model, preferred_precision
from ricol_trl.reflectors import BabyAIHindsightReflector
from ricol_trl.scoring import PRECISION_ENV, ActionScorer

pytestmark = pytest.mark.precision   # CI runs this file under fp32 and bf16

ACTIONS = ["turn left", "turn right", "go forward"]


def first_layer(model) -> torch.nn.Module:
    return next(m for name, m in model.named_modules() if name.endswith("layers.0"))


def record_forwards(model, phase: dict) -> list[tuple]:
    """Every forward of ``model``'s first decoder layer: (phase, grad enabled, autocast dtype or None)."""
    seen: list[tuple] = []

    def hook(module, args):
        on = torch.is_autocast_enabled("cpu")
        seen.append((phase.get("name"), torch.is_grad_enabled(), torch.get_autocast_dtype("cpu") if on else None))

    first_layer(model).register_forward_pre_hook(hook)
    return seen


def test_auto_follows_the_hardware(monkeypatch):
    monkeypatch.delenv(PRECISION_ENV, raising=False)
    monkeypatch.setattr(scoring, "_cpu_flags", lambda: {"avx2", "fma"})
    assert preferred_precision("cpu") == "fp32"
    monkeypatch.setattr(scoring, "_cpu_flags", lambda: {"avx2", "avx512f", "avx512_bf16"})
    assert preferred_precision("cpu") == "bf16"
    monkeypatch.setattr(scoring, "_cpu_flags", lambda: {"amx_bf16", "amx_tile"})
    assert preferred_precision("cpu") == "bf16"


@pytest.mark.parametrize("flags", [{"avx2"}, {"avx512_bf16"}])
@pytest.mark.parametrize("value,expected", [("fp32", "fp32"), ("bf16", "bf16"), (" BF16 ", "bf16"), ("FP32", "fp32")])
def test_the_environment_variable_forces_auto_whatever_the_hardware(monkeypatch, flags, value, expected):
    monkeypatch.setattr(scoring, "_cpu_flags", lambda: flags)
    monkeypatch.setenv(PRECISION_ENV, value)
    assert preferred_precision("cpu") == expected


@pytest.mark.parametrize("value", ["", "auto", "AUTO"])
def test_an_empty_or_auto_variable_leaves_the_choice_to_the_hardware(monkeypatch, value):
    monkeypatch.setattr(scoring, "_cpu_flags", lambda: {"avx512_bf16"})
    monkeypatch.setenv(PRECISION_ENV, value)
    assert preferred_precision("cpu") == "bf16"
    monkeypatch.setattr(scoring, "_cpu_flags", lambda: {"avx2"})
    assert preferred_precision("cpu") == "fp32"


def test_a_bad_value_names_the_variable_and_the_choices(monkeypatch):
    monkeypatch.setenv(PRECISION_ENV, "fp16")
    with pytest.raises(ValueError, match=r"RICOL_TRL_PRECISION must be 'fp32', 'bf16' or 'auto'.*'fp16'"):
        preferred_precision("cpu")
    model, tokenizer = make_tiny_model()
    with pytest.raises(ValueError, match="RICOL_TRL_PRECISION"):
        ActionScorer(model, tokenizer, precision="auto")


@pytest.mark.parametrize("forced,dtype", [("fp32", None), ("bf16", torch.bfloat16)])
def test_the_scorer_resolves_auto_and_runs_its_forwards_in_it(monkeypatch, forced, dtype):
    monkeypatch.setenv(PRECISION_ENV, forced)
    model, tokenizer = make_tiny_model()
    seen = record_forwards(model, {})
    scorer = ActionScorer(model, tokenizer, precision="auto")
    assert scorer.precision == forced
    scorer.score([[{"role": "user", "content": "a wall 1 step forward"}]], ACTIONS)
    assert seen and {entry[2] for entry in seen} == {dtype}
    # an explicit precision is never overridden
    assert ActionScorer(model, tokenizer, precision="fp32").precision == "fp32"


DTYPES = {"fp32": None, "bf16": torch.bfloat16}


@pytest.mark.parametrize("forced,critic", [("fp32", "fp32"), ("bf16", "fp32"), ("bf16", "auto"), ("fp32", "bf16")])
def test_the_override_reaches_the_trainers_rollout_scoring_and_evaluation(monkeypatch, tmp_path, forced, critic):
    """Rollouts and evaluation act in scoring_precision="auto" (the override); in-context scoring
    and pi_k's re-scoring run in critic_precision ("auto" follows the override too)."""
    import datasets

    import ricol_trl.iteration as iteration_module
    import ricol_trl.trainer.ricol_trainer as trainer_module

    monkeypatch.setenv(PRECISION_ENV, forced)
    critic_resolved = forced if critic == "auto" else critic
    phase: dict = {}

    def tagged(name, function):
        def wrapper(*args, **kwargs):
            outer = phase.get("name")
            phase["name"] = outer or name
            try:
                return function(*args, **kwargs)
            finally:
                phase["name"] = outer
        return wrapper

    monkeypatch.setattr(trainer_module, "run_rollouts", tagged("rollout", trainer_module.run_rollouts))
    monkeypatch.setattr(iteration_module, "score_with_feedback", tagged("icl", iteration_module.score_with_feedback))
    model, tokenizer = make_tiny_model()
    args = RICOLConfig(output_dir=str(tmp_path / "out"), num_iterations=1, episodes_per_iteration=2, num_envs=2,
                       max_episode_steps=3, per_device_train_batch_size=2, eval_episodes=2, disable_tqdm=True,
                       use_cpu=True, seed=0, scoring_precision="auto", critic_precision=critic,
                       score_memo_size=0)   # every score runs a forward, whose precision is what is checked
    trainer = RICOLTrainer(model, args=args, env="babyai/goto", reflector=BabyAIHindsightReflector(),
                           processing_class=tokenizer, peft_config=LoraConfig(r=4, lora_alpha=8, target_modules="all-linear"))
    assert trainer.icl_scorer == "reference"   # the default critic on adapters: pi_k, then pi and pi' of the base
    assert trainer.scorer.precision == forced and trainer.critic_scorer.precision == critic_resolved
    assert (trainer.critic_scorer is trainer.scorer) == (critic_resolved == forced)
    seen = record_forwards(trainer.model, phase)
    monkeypatch.setattr(trainer, "evaluate", tagged("evaluation", trainer.evaluate))
    monkeypatch.setattr(trainer.critic_scorer, "score", tagged("critic", trainer.critic_scorer.score))
    trainer.train()
    trainer.evaluate()
    by_phase: dict = {}
    for name, grad, dtype in seen:
        if not grad:   # no grad: acting and scoring
            by_phase.setdefault(name, set()).add(dtype)
    assert by_phase["rollout"] == by_phase["evaluation"] == {DTYPES[forced]}
    assert by_phase["icl"] == {DTYPES[critic_resolved]}
    assert by_phase["critic"] == {DTYPES[critic_resolved]}   # pi_k scored by the critic (outside a rollout)
    # the update stays in fp32 whatever the policy acts in (bf16=False, the default)
    assert args.bf16 is False
    assert {dtype for _, grad, dtype in seen if grad} == {None}
    rows = datasets.load_from_disk(str(tmp_path / "out/trajectories/iteration-0000/rows"))
    reused = [p == a[: len(p)] for p, a in zip(rows["logprobs_policy"], rows["action_logprobs"])]
    assert all(reused) == (critic_resolved == forced)   # pi_k is the rollout's only in the same precision


@pytest.mark.parametrize("forced", ["fp32", "bf16"])
def test_the_update_stays_in_fp32_whatever_the_acting_precision_unless_set(monkeypatch, tmp_path, forced):
    monkeypatch.setenv(PRECISION_ENV, forced)
    args = RICOLConfig(output_dir=str(tmp_path), report_to=[])
    assert args.bf16 is False and args.mixed_precision == "no"
    # bf16 given outright is kept
    assert RICOLConfig(output_dir=str(tmp_path), report_to=[], bf16=True, use_cpu=True).bf16 is True


def test_the_update_runs_in_fp32_when_bf16_is_set_off(monkeypatch, tmp_path):
    monkeypatch.setenv(PRECISION_ENV, "bf16")
    model, tokenizer = make_tiny_model()
    args = RICOLConfig(output_dir=str(tmp_path / "out"), num_iterations=1, episodes_per_iteration=2, num_envs=2,
                       max_episode_steps=3, per_device_train_batch_size=2, eval_episodes=0, disable_tqdm=True,
                       use_cpu=True, seed=0, bf16=False, report_to=[])
    trainer = RICOLTrainer(model, args=args, env="babyai/goto", reflector=BabyAIHindsightReflector(),
                           processing_class=tokenizer, peft_config=LoraConfig(r=4, lora_alpha=8, target_modules="all-linear"))
    seen = record_forwards(trainer.model, {})
    trainer.train()
    assert {dtype for _, grad, dtype in seen if grad} == {None}
    assert {dtype for _, grad, dtype in seen if not grad} == {torch.bfloat16}   # acting is still bf16


@pytest.mark.parametrize("forced", ["fp32", "bf16"])
def test_the_override_reaches_ricol_trl_eval_and_its_summary_says_which(monkeypatch, tmp_path, forced):
    from ricol_trl.cli import main

    monkeypatch.setenv(PRECISION_ENV, forced)
    used = []
    original = ActionScorer.autocast

    def spy(self):
        used.append(self.precision)
        return original(self)

    monkeypatch.setattr(ActionScorer, "autocast", spy)
    out = tmp_path / "eval"
    assert main(["eval", "--model", "tiny", "--episodes", "2", "--num-envs", "2", "--max-episode-steps", "3",
                 "--output-dir", str(out), "--no-progress"]) == 0
    assert json.loads((out / "summary.json").read_text())["precision"] == forced
    assert used and set(used) == {forced}
