"""RICOLTrainer and RICOLConfig with tiny models: the online iteration, both losses against a
hand computation, offline mode, adapters, resume, push_to_hub, the CLI, two processes."""

from __future__ import annotations

import json
import os
from pathlib import Path

import datasets
import pytest
import torch
from peft import LoraConfig, PeftModel
from example_runs import run_example_shrunk
from launch import launch_two_processes
from precision_tolerance import assert_close
from transformers import TrainerCallback

from ricol_trl import RICOLConfig, RICOLTrainer
from ricol_trl.advantages import ricl_target
from ricol_trl.models import make_tiny_model
from ricol_trl.reflectors import BabyAIHindsightReflector, KeyDoorHindsightReflector
from ricol_trl.ricl import add_advantages
from ricol_trl.prompts import WindowedPrompter
from ricol_trl.rollout import RandomPolicy, RolloutSettings, collect_rollouts, run_rollouts
from ricol_trl.scoring import FOLD_TOKENS, ActionScorer, encode_prompt

pytestmark = pytest.mark.precision   # CI runs this file under fp32 and bf16

ROOT = Path(__file__).resolve().parents[1]


def config(tmp_path, **overrides) -> RICOLConfig:
    values = dict(
        output_dir=str(tmp_path / "out"), num_iterations=1, episodes_per_iteration=2, num_envs=2,
        updates_per_iteration=2, max_episode_steps=5, per_device_train_batch_size=2, eval_episodes=2,
        learning_rate=5e-3, disable_tqdm=True, use_cpu=True, seed=0,
    )
    values.update(overrides)
    return RICOLConfig(**values)


def lora() -> LoraConfig:
    return LoraConfig(r=4, lora_alpha=8, target_modules="all-linear", lora_dropout=0.0)


def trainer_for(tmp_path, env="babyai/goto", reflector=None, **overrides) -> RICOLTrainer:
    model, tokenizer = make_tiny_model()
    reflector = reflector if reflector is not None else BabyAIHindsightReflector()
    return RICOLTrainer(model, args=config(tmp_path, **overrides), env=env, reflector=reflector,
                        processing_class=tokenizer, peft_config=lora())


def split_state(model):
    lora_weights, base_weights = {}, {}
    for name, p in model.named_parameters():
        (lora_weights if "lora_" in name else base_weights)[name] = p.detach().clone()
    return lora_weights, base_weights


def same_adapters(first, second) -> bool:
    a, _ = split_state(first.model)
    b, _ = split_state(second.model)
    return all(torch.allclose(a[n], b[n], atol=1e-6) for n in a)


class StopAt(TrainerCallback):
    """Save a checkpoint and stop training at optimizer step ``step`` (a run killed there)."""

    def __init__(self, step: int):
        self.step = step

    def on_step_end(self, args, state, control, **kwargs):
        if state.global_step == self.step:
            control.should_save = True
            control.should_training_stop = True


# ---------------------------------------------------------------------------------- config
@pytest.mark.parametrize("field,value,message", [
    ("alpha", -0.1, "alpha must be >= 0"),
    ("alpha", float("nan"), "alpha must be >= 0"),
    ("beta", 0.0, "beta must be > 0"),
    ("history_window", -1, "history_window must be an integer >= 0"),
    ("episodes_per_iteration", 0, "episodes_per_iteration must be an integer >= 1"),
    ("loss_type", "ppo", "loss_type must be one of ('target', 'token_awr', 'self_distill')"),
    ("advantage_estimator", "gae", "advantage_estimator must be one of ('ricl', 'expert', 'labels', 'monte_carlo', 'rwr', 'gigpo')"),
    ("group_size", 0, "group_size must be an integer >= 1"),
    ("gigpo_gamma", 1.5, "gigpo_gamma must be in [0, 1]"),
    ("gigpo_mode", "std", "gigpo_mode must be one of ('mean_std_norm', 'mean_norm')"),
    ("gigpo_anchor", "prompt", "gigpo_anchor must be one of ('observation', 'state')"),
    ("distillation_mode", "logits", "distillation_mode must be one of ('sampled_token', 'full_logits', 'topk_logits')"),
    ("distillation_alpha", 1.5, "distillation_alpha must be in [0, 1]"),
    ("distillation_is_clip", 0.0, "distillation_is_clip must be None or > 0"),
    ("kl_coef", -1.0, "kl_coef must be >= 0"),
    ("feedback_position", "top", "feedback_position must be one of"),
])
def test_config_rejects_out_of_range_values_naming_the_field(tmp_path, field, value, message):
    with pytest.raises(ValueError) as error:
        config(tmp_path, **{field: value})
    assert message in str(error.value)


def test_config_refuses_target_loss_with_a_taken_action_only_estimator(tmp_path):
    with pytest.raises(ValueError, match="use loss_type='token_awr'"):
        config(tmp_path, advantage_estimator="monte_carlo", loss_type="target")
    config(tmp_path, advantage_estimator="monte_carlo", loss_type="token_awr")  # accepted


def test_config_refuses_gigpo_and_self_distill_settings_that_cannot_work_naming_the_fix(tmp_path):
    with pytest.raises(ValueError, match="episodes_per_iteration=6 must be a multiple of it"):
        config(tmp_path, advantage_estimator="gigpo", loss_type="token_awr", episodes_per_iteration=6, group_size=4)
    with pytest.raises(ValueError, match="use loss_type='token_awr'"):
        config(tmp_path, advantage_estimator="gigpo", group_size=2)
    with pytest.raises(ValueError, match="use advantage_estimator='ricl'"):
        config(tmp_path, advantage_estimator="monte_carlo", loss_type="self_distill")
    with pytest.raises(ValueError, match="set distillation_alpha=1.0"):
        config(tmp_path, loss_type="self_distill", distillation_alpha=0.5)
    with pytest.raises(ValueError, match="needs distillation_topk"):
        config(tmp_path, loss_type="self_distill", distillation_mode="topk_logits")
    with pytest.raises(ValueError, match="leave it unset"):
        config(tmp_path, loss_type="self_distill", distillation_topk=8)
    with pytest.raises(ValueError, match="use loss_type='target'"):
        config(tmp_path, loss_type="self_distill", icl_scorer="reference")
    config(tmp_path, advantage_estimator="gigpo", loss_type="token_awr", episodes_per_iteration=4, group_size=2)
    config(tmp_path, loss_type="self_distill", distillation_mode="topk_logits", distillation_topk=8, distillation_alpha=0.5)


def test_trainer_needs_a_reflector_for_ricl(tmp_path):
    model, tokenizer = make_tiny_model()
    with pytest.raises(ValueError, match="needs a reflector"):
        RICOLTrainer(model, args=config(tmp_path), env="babyai/goto", processing_class=tokenizer)


# ---------------------------------------------------------------------------------- online iteration
def test_one_online_iteration_end_to_end(tmp_path):
    trainer = trainer_for(tmp_path)
    lora_before, base_before = split_state(trainer.model)
    trainer.train()
    lora_after, base_after = split_state(trainer.model)

    # LoRA weights move, the base weights do not
    assert any(not torch.equal(lora_before[n], lora_after[n]) for n in lora_before)
    assert all(torch.equal(base_before[n], base_after[n]) for n in base_before)
    # iteration metrics went through the Trainer's logging
    logged = [e for e in trainer.state.log_history if "success_rate" in e]
    assert len(logged) == 1
    for key in ("mean_return", "mean_length", "invalid_action_rate", "advantage/mean", "advantage/std",
                "feedback_fraction", "reflector_failures", "kl_base_to_icl", "time/rollout", "time/reflect", "time/score"):
        assert key in logged[0]
    assert logged[0]["episodes"] == 2 and logged[0]["feedback_fraction"] == 1.0
    assert abs(logged[0]["kl_to_base"]) < 1e-6   # iteration 0: the adapter is still zero
    assert [e["step"] for e in trainer.state.log_history if "loss" in e] == [1, 2]
    # the iteration's rows are saved and hold the RICL columns and the training weights
    rows = datasets.load_from_disk(str(tmp_path / "out/trajectories/iteration-0000/rows"))
    assert len(rows) == logged[0]["env_steps"]
    for column in ("feedback", "logprobs_base", "logprobs_icl", "advantages", "train_weights"):
        assert column in rows.column_names
    for weights in rows["train_weights"]:
        assert abs(sum(weights) - 1.0) < 1e-4  # pi* over the action set
    record = json.loads((tmp_path / "out/trajectories/iteration-0000/metrics.json").read_text())
    assert record["time/train"] > 0
    assert (tmp_path / "out/learning_curve.png").stat().st_size > 1000

    metrics = trainer.evaluate()
    assert metrics["eval_episodes"] == 2 and 0.0 <= metrics["eval_success_rate"] <= 1.0


def test_baseline_estimators_run_through_the_same_trainer(tmp_path):
    for estimator in ("monte_carlo", "rwr"):
        model, tokenizer = make_tiny_model()
        trainer = RICOLTrainer(model, args=config(tmp_path / estimator, advantage_estimator=estimator, loss_type="token_awr"),
                               env="babyai/goto", processing_class=tokenizer, peft_config=lora())
        trainer.train()
        rows = datasets.load_from_disk(str(tmp_path / estimator / "out/trajectories/iteration-0000/rows"))
        assert "feedback" not in rows.column_names  # no reflector in the baselines
        assert all(len(w) == len(trainer.scorer.completion_ids(a[i])) for w, a, i in
                   zip(rows["train_weights"], rows["actions"], rows["action_index"]))


def _gigpo_trainer(tmp_path, env="babyai/goto", **overrides) -> RICOLTrainer:
    model, tokenizer = make_tiny_model()
    values = dict(advantage_estimator="gigpo", loss_type="token_awr", episodes_per_iteration=4, num_envs=4, group_size=2)
    values.update(overrides)
    return RICOLTrainer(model, args=config(tmp_path, **values), env=env, processing_class=tokenizer, peft_config=lora())


def test_gigpo_plays_each_seed_group_size_times_and_trains_one_iteration(tmp_path):
    trainer = _gigpo_trainer(tmp_path, rollout_seed=10, gigpo_gamma=0.9)
    # the first episodes_per_iteration / group_size seeds of each iteration's block, group_size times each
    assert trainer._training_seeds(0) == [10, 10, 11, 11] and trainer._training_seeds(1) == [14, 14, 15, 15]
    lora_before, _ = split_state(trainer.model)
    trainer.train()
    lora_after, _ = split_state(trainer.model)
    assert any(not torch.equal(lora_before[n], lora_after[n]) for n in lora_before)
    rows = datasets.load_from_disk(str(tmp_path / "out/trajectories/iteration-0000/rows"))
    episodes = {}
    for episode, seed in zip(rows["episode_id"], rows["seed"]):
        episodes[episode] = seed
    assert sorted(episodes.values()) == [10, 10, 11, 11] and "feedback" not in rows.column_names
    expected = add_advantages(rows, "gigpo", gigpo_gamma=0.9)   # the trainer's advantages are GiGPO's
    assert rows["advantage"] == pytest.approx(expected["advantage"], abs=1e-6)
    assert all(len(w) == len(trainer.scorer.completion_ids(a[i])) for w, a, i in
               zip(rows["train_weights"], rows["actions"], rows["action_index"]))


def test_gigpo_keeps_every_group_on_one_environment_kind(tmp_path):
    # two kinds: episode l plays kind l % 2, so each group's episodes sit at positions of one parity
    trainer = _gigpo_trainer(tmp_path, env=["babyai/goto", "keydoor"], episodes_per_iteration=8, num_envs=4)
    assert trainer._training_seeds(0) == [0, 1, 0, 1, 2, 3, 2, 3]
    with pytest.raises(ValueError, match="set episodes_per_iteration to a multiple of 4"):
        _gigpo_trainer(tmp_path / "odd", env=["babyai/goto", "keydoor"], episodes_per_iteration=6)


# ---------------------------------------------------------------------------------- losses by hand
def _hand_logprobs(model, prompt_ids, action_ids):
    """log pi(a|x) over the set, one separate forward per (prompt, action): no packing."""
    sums = []
    for ids in action_ids:
        logits = model(torch.tensor([prompt_ids + ids])).logits[0]
        logp = torch.log_softmax(logits.float(), dim=-1)
        sums.append(sum(logp[len(prompt_ids) - 1 + j, t] for j, t in enumerate(ids)))
    return torch.log_softmax(torch.stack(sums), dim=0)


def test_target_loss_equals_a_hand_computation(tmp_path):
    trainer = trainer_for(tmp_path, loss_type="target")
    tokenizer, model = trainer.processing_class, trainer.model
    actions = ["turn left", "go forward", "pick up"]
    prompts = [[{"role": "user", "content": "a red ball"}], [{"role": "user", "content": "the green key is far away"}]]
    targets = [[0.2, 0.5, 0.3], [0.9, 0.05, 0.05]]
    rows = [{"prompt_ids": encode_prompt(tokenizer, p), "action_ids": [trainer.scorer.completion_ids(a) for a in actions],
             "weights": w} for p, w in zip(prompts, targets)]
    loss = trainer.micro_batch_loss(model, rows)
    expected = torch.stack([
        -(torch.tensor(w) * _hand_logprobs(model, r["prompt_ids"], r["action_ids"])).sum() for r, w in zip(rows, targets)
    ]).mean()
    assert torch.allclose(loss, expected, atol=1e-5)


def test_token_awr_loss_equals_a_hand_computation(tmp_path):
    trainer = trainer_for(tmp_path, loss_type="token_awr")
    tokenizer, model = trainer.processing_class, trainer.model
    prompts = [[{"role": "user", "content": "a red ball"}], [{"role": "user", "content": "a wall 2 steps left"}]]
    completions = [trainer.scorer.completion_ids("go forward"), trainer.scorer.completion_ids("toggle")]
    weights = [[0.5 + j for j in range(len(c))] for c in completions]
    rows = [{"prompt_ids": encode_prompt(tokenizer, p), "completion_ids": c, "weights": w}
            for p, c, w in zip(prompts, completions, weights)]
    loss = trainer.micro_batch_loss(model, rows)
    total, count = 0.0, 0
    for r in rows:
        logp = torch.log_softmax(model(torch.tensor([r["prompt_ids"] + r["completion_ids"]])).logits[0].float(), -1)
        n = len(r["prompt_ids"])
        for j, (t, w) in enumerate(zip(r["completion_ids"], r["weights"])):
            total = total - w * logp[n - 1 + j, t]
            count += 1
    assert torch.allclose(loss, total / count, atol=1e-5)


def test_self_distill_loss_on_a_tiny_model_equals_a_hand_written_kl(tmp_path):
    from ricol_trl.prompts import build_messages, with_feedback

    trainer = trainer_for(tmp_path, loss_type="self_distill", distillation_mode="full_logits", rollout_temperature=0.8)
    tokenizer, model = trainer.processing_class, trainer.model
    with torch.no_grad():   # LoRA B matrices away from zero, so that the update is not at its start
        for name, weight in model.named_parameters():
            if "lora_B" in name:
                weight.copy_(torch.randn(weight.shape, generator=torch.Generator().manual_seed(1)) * 0.3)
    prompts = [build_messages("INSTR", "a red ball 2 steps forward"), build_messages("INSTR", "a wall 1 step left")]
    feedback = ["'go forward' is the best action here.", "'turn right' is the best action here."]
    completions = [trainer.scorer.completion_ids("go forward"), trainer.scorer.completion_ids("turn left")]

    def token_logprobs(prompt, completion):   # one plain forward per (prompt, completion), no packing
        ids = encode_prompt(tokenizer, prompt)
        logits = model(torch.tensor([ids + completion])).logits[0, len(ids) - 1 : len(ids) - 1 + len(completion)]
        return torch.log_softmax(logits.float() / 0.8, dim=-1)

    with torch.no_grad():
        teachers = [token_logprobs(with_feedback(p, f), c) for p, f, c in zip(prompts, feedback, completions)]
        olds = [token_logprobs(p, c).gather(-1, torch.tensor(c)[:, None]).squeeze(-1) for p, c in zip(prompts, completions)]
    rows = [{"prompt_ids": encode_prompt(tokenizer, p), "completion_ids": c, "weights": [1.0] * len(c), "row": r,
             "teacher": t.gather(-1, torch.tensor(c)[:, None]).squeeze(-1).tolist(), "old_logp": o.tolist()}
            for r, (p, c, t, o) in enumerate(zip(prompts, completions, teachers, olds))]
    students = [token_logprobs(p, c) for p, c in zip(prompts, completions)]
    # full logits, reverse KL (distillation_alpha = 1): mean over steps of the mean over tokens of KL(p_theta || p')
    loss = trainer.micro_batch_loss(model, rows, vocabulary_teacher=teachers)
    hand = torch.stack([(s.exp() * (s - t)).sum(-1).mean() for s, t in zip(students, teachers)]).mean()
    assert torch.allclose(loss, hand, atol=1e-5)
    # forward KL (distillation_alpha = 0)
    trainer.args.distillation_alpha = 0.0
    hand = torch.stack([(t.exp() * (t - s)).sum(-1).mean() for s, t in zip(students, teachers)]).mean()
    assert torch.allclose(trainer.micro_batch_loss(model, rows, vocabulary_teacher=teachers), hand, atol=1e-5)
    # sampled token (SDPO's default): sg(log p_theta(y) - log p'(y)) log p_theta(y) on the taken tokens
    trainer.args.distillation_mode, trainer.args.distillation_alpha = "sampled_token", 1.0
    taken = [s.gather(-1, torch.tensor(c)[:, None]).squeeze(-1) for s, c in zip(students, completions)]
    hand = torch.stack([((s - torch.tensor(r["teacher"])) * s).mean() for s, r in zip(taken, rows)]).mean()
    assert torch.allclose(trainer.micro_batch_loss(model, rows), hand, atol=1e-5)


@pytest.mark.parametrize("mode", ["sampled_token", "full_logits"])
def test_self_distill_trains_one_iteration_end_to_end(tmp_path, mode):
    trainer = trainer_for(tmp_path, loss_type="self_distill", distillation_mode=mode)
    lora_before, _ = split_state(trainer.model)
    trainer.train()
    lora_after, _ = split_state(trainer.model)
    assert any(not torch.equal(lora_before[n], lora_after[n]) for n in lora_before)
    assert [e["step"] for e in trainer.state.log_history if "distillation_loss" in e] == [1, 2]
    folder = tmp_path / "out/trajectories/iteration-0000"
    rows = datasets.load_from_disk(str(folder / "rows"))
    for teacher, base, weights in zip(rows["token_logprobs_icl"], rows["token_logprobs_base"], rows["train_weights"]):
        assert len(teacher) == len(base) == len(weights) and set(weights) == {1.0}
    if mode == "full_logits":   # the vocabulary teacher is saved beside the rows, and read back memory-mapped
        saved = trainer._load_iteration(0)
        assert saved is not None and len(trainer._teacher) == len(rows)
        for teacher, taken, completion in zip(trainer._teacher, rows["token_logprobs_icl"], rows["completion_ids"]):
            assert teacher.dtype == torch.float16 and teacher.shape[0] == len(completion)
            # its log-probs at the taken tokens are the sampled-token teacher's (one feedback sample)
            at_taken = teacher.float().gather(-1, torch.tensor(completion)[:, None]).squeeze(-1)
            assert torch.allclose(at_taken, torch.tensor(taken), atol=2e-2)
    else:
        assert not (folder / "teacher_logprobs.pt").exists()


def test_kl_to_base_is_zero_before_training_and_logged(tmp_path):
    trainer = trainer_for(tmp_path, kl_coef=0.5, updates_per_iteration=3, num_iterations=2)
    trainer.train()
    per_iteration = [e["kl_to_base"] for e in trainer.state.log_history if "kl_to_base" in e and "iteration" in e]
    assert len(per_iteration) == 2 and abs(per_iteration[0]) < 1e-6 and per_iteration[1] > 1e-6
    kls = [e["kl_to_base"] for e in trainer.state.log_history if "kl_to_base" in e and "loss" in e]
    assert len(kls) == 6
    assert abs(kls[0]) < 1e-6          # the adapter starts at zero: pi_theta = pi_ref
    assert kls[-1] > kls[0]            # and moves away as it trains


# ---------------------------------------------------------------------------------- offline mode
def test_offline_mode_trains_on_a_saved_dataset(tmp_path):
    data = collect_rollouts(RandomPolicy(seed=3), "keydoor", num_episodes=3, num_envs=3,
                            prompter=WindowedPrompter(history_window=2), settings=RolloutSettings(progress=False))
    data.save_to_disk(str(tmp_path / "keydoor-trajectories"))
    loaded = datasets.load_from_disk(str(tmp_path / "keydoor-trajectories"))
    model, tokenizer = make_tiny_model()
    trainer = RICOLTrainer(model, args=config(tmp_path, num_iterations=2), train_dataset=loaded,
                           reflector=KeyDoorHindsightReflector(), processing_class=tokenizer, peft_config=lora())
    lora_before, _ = split_state(trainer.model)
    trainer.train()
    lora_after, _ = split_state(trainer.model)
    assert any(not torch.equal(lora_before[n], lora_after[n]) for n in lora_before)
    for k in (0, 1):
        rows = datasets.load_from_disk(str(tmp_path / f"out/trajectories/iteration-{k:04d}/rows"))
        assert len(rows) == len(loaded) and sorted(rows["episode_id"]) == sorted(loaded["episode_id"])
        assert all(any(f) for f in rows["feedback"])  # reflected where feedback was missing
    with pytest.raises(ValueError, match="needs eval_env"):
        trainer.evaluate()


def test_offline_mode_trains_again_on_a_saved_iteration_with_its_scores(tmp_path):
    """An iteration folder of an earlier run (rows already scored, with advantages and
    train_weights) is a valid offline dataset: it is scored again, not refused for its columns,
    and the same fresh policy gives it the same targets."""
    online = trainer_for(tmp_path / "online", env="keydoor", reflector=KeyDoorHindsightReflector())
    assert online.icl_scorer == "reference"   # the default on adapters: the branch that adds logprobs_policy
    online.train()
    saved = datasets.load_from_disk(str(tmp_path / "online/out/trajectories/iteration-0000/rows"))
    assert {"logprobs_policy", "train_weights", "advantage"} <= set(saved.column_names)
    model, tokenizer = make_tiny_model()
    offline = RICOLTrainer(model, args=config(tmp_path / "offline"), train_dataset=saved,
                           reflector=KeyDoorHindsightReflector(), processing_class=tokenizer, peft_config=lora())
    offline.train()
    again = datasets.load_from_disk(str(tmp_path / "offline/out/trajectories/iteration-0000/rows"))
    assert again["episode_id"] == saved["episode_id"]
    # Both runs score in RUN_PRECISION ("auto"), but in different batches (the online run's pi is
    # the rollout's own, scored two environments at a time): tight in fp32, a few bf16 steps in bf16.
    for first, second in zip(saved["train_weights"], again["train_weights"]):
        assert_close(torch.tensor(first), torch.tensor(second), fp32=1e-5)


def test_offline_dataset_with_bad_schema_is_refused(tmp_path):
    model, tokenizer = make_tiny_model()
    bad = datasets.Dataset.from_dict({"observation": ["x"]})
    with pytest.raises(ValueError):
        RICOLTrainer(model, args=config(tmp_path), train_dataset=bad, reflector=KeyDoorHindsightReflector(),
                     processing_class=tokenizer)


# ---------------------------------------------------------------------------------- adapters
def test_save_reload_and_apply_the_adapter(tmp_path):
    trainer = trainer_for(tmp_path)
    trainer.train()
    trainer.save_model(str(tmp_path / "adapter"))
    assert (tmp_path / "adapter/adapter_model.safetensors").exists()
    metrics = trainer.evaluate(metric_key_prefix="eval_after")
    trainer.plot_learning_curve()
    trainer.create_model_card()
    card = (tmp_path / "out/README.md").read_text()
    assert "- ricol" in card and "- trl" in card and "Retrospective In-Context Learning" in card
    # the paper by its arXiv id and authors; no link to a repository that does not exist
    assert "arxiv.org/abs/2602.17497" in card and "Chen, Wen-Tse" in card and "github.com" not in card
    n, rate = int(metrics["eval_after_episodes"]), metrics["eval_after_success_rate"]
    assert f"- after training: success {rate:.1%} (95 % interval " in card and f"on {n} episodes" in card
    assert "![learning curve](learning_curve.png)" in card and (tmp_path / "out/learning_curve.png").exists()

    base, tokenizer = make_tiny_model()
    reloaded = PeftModel.from_pretrained(base, str(tmp_path / "adapter"))
    prompts = [[{"role": "user", "content": "a red ball 2 steps forward"}]]
    actions = ["turn left", "go forward", "toggle"]
    trained = ActionScorer(trainer.model, tokenizer).score(prompts, actions).logprobs
    applied = ActionScorer(reloaded, tokenizer).score(prompts, actions).logprobs
    plain = ActionScorer(make_tiny_model()[0], tokenizer).score(prompts, actions).logprobs
    assert torch.allclose(trained, applied, atol=1e-5)
    assert not torch.allclose(trained, plain, atol=1e-4)


# ---------------------------------------------------------------------------------- resume
def test_resume_continues_the_iteration_count_without_duplicates(tmp_path):
    common = dict(num_iterations=2, updates_per_iteration=2, save_strategy="steps", save_steps=100)
    # uninterrupted reference run
    reference = trainer_for(tmp_path / "reference", **common)
    reference.train()
    # interrupted after step 3 (in the middle of iteration 1), then resumed
    first = trainer_for(tmp_path / "resumed", **common)
    first.add_callback(StopAt(3))
    first.train()
    assert first.state.global_step == 3
    saved = tmp_path / "resumed/out/trajectories/iteration-0001/rows"
    stamp = sorted((p.name, p.stat().st_mtime_ns) for p in saved.iterdir())

    second = trainer_for(tmp_path / "resumed", **common)
    second.train(resume_from_checkpoint=str(tmp_path / "resumed/out/checkpoint-3"))
    assert second.state.global_step == 4
    iterations = sorted(p.name for p in (tmp_path / "resumed/out/trajectories").iterdir())
    assert iterations == ["iteration-0000", "iteration-0001"]
    # iteration 1 was reloaded, not collected again
    assert sorted((p.name, p.stat().st_mtime_ns) for p in saved.iterdir()) == stamp
    assert [r["iteration"] for r in second.iteration_records()] == [0, 1]
    rows = [datasets.load_from_disk(str(tmp_path / f"resumed/out/trajectories/iteration-{k:04d}/rows")) for k in (0, 1)]
    keys = [(e, s) for r in rows for e, s in zip(r["episode_id"], r["step"])]
    assert len(keys) == len(set(keys))
    # and the resumed run ends where the uninterrupted one does
    assert same_adapters(reference, second)


def test_resume_mid_iteration_reads_the_saved_vocabulary_teacher(tmp_path):
    common = dict(loss_type="self_distill", distillation_mode="topk_logits", distillation_topk=4, distillation_alpha=0.5,
                  updates_per_iteration=3, save_strategy="steps", save_steps=100)
    reference = trainer_for(tmp_path / "reference", **common)
    reference.train()
    first = trainer_for(tmp_path / "resumed", **common)
    first.add_callback(StopAt(1))
    first.train()
    second = trainer_for(tmp_path / "resumed", **common)
    second.train(resume_from_checkpoint=str(tmp_path / "resumed/out/checkpoint-1"))
    assert second.state.global_step == 3 and second._teacher is not None
    assert same_adapters(reference, second)


# ---------------------------------------------------------------------------------- checkpoints
def test_checkpoints_are_sealed_before_the_older_ones_are_deleted(tmp_path):
    from ricol_trl.trainer import last_complete_checkpoint
    from ricol_trl.trainer.storage import CHECKPOINT_MANIFEST, complete_checkpoint

    trainer = trainer_for(tmp_path, updates_per_iteration=4, save_strategy="steps", save_steps=1, save_total_limit=2)
    # the Trainer gets no limit (it would delete right after writing, before the seal); RICOL keeps it
    assert trainer.args.save_total_limit is None and trainer.args.sealed_save_total_limit == 2
    out = tmp_path / "out"
    at_seal, after_save = [], []
    sealer = next(c for c in trainer.callback_handler.callbacks if hasattr(c, "seal"))
    seal = sealer.seal

    def recording_seal(args, folder):
        at_seal.append((folder.name, sorted(p.name for p in out.glob("checkpoint-*"))))
        seal(args, folder)

    sealer.seal = recording_seal

    class AfterSave(TrainerCallback):   # added after the trainer's own: sees each save finished
        def on_save(self, args, state, control, **kwargs):
            folder = out / f"checkpoint-{state.global_step}"
            after_save.append((complete_checkpoint(folder, manifest_required=True),
                               sorted(p.name for p in out.glob("checkpoint-*"))))

    trainer.add_callback(AfterSave())
    trainer.train()
    # nothing was deleted before the new checkpoint was sealed ...
    assert at_seal == [("checkpoint-1", ["checkpoint-1"]), ("checkpoint-2", ["checkpoint-1", "checkpoint-2"]),
                       ("checkpoint-3", ["checkpoint-1", "checkpoint-2", "checkpoint-3"]),
                       ("checkpoint-4", ["checkpoint-2", "checkpoint-3", "checkpoint-4"])]
    # ... and after it, at most save_total_limit are left, the new one sealed
    assert after_save == [(True, ["checkpoint-1"]), (True, ["checkpoint-1", "checkpoint-2"]),
                          (True, ["checkpoint-2", "checkpoint-3"]), (True, ["checkpoint-3", "checkpoint-4"])]
    assert (out / "README.md").exists()   # the model card, written with every checkpoint
    # a resume passes over an unsealed checkpoint while a sealed one exists ...
    (out / "checkpoint-4" / CHECKPOINT_MANIFEST).unlink()
    with pytest.warns(UserWarning, match="checkpoint-4 is incomplete"):
        assert last_complete_checkpoint(out) == out / "checkpoint-3"
    resumed = trainer_for(tmp_path, updates_per_iteration=4, save_strategy="steps", save_steps=1, save_total_limit=2)
    with pytest.warns(UserWarning, match="checkpoint-4 is incomplete"):
        resumed.train(resume_from_checkpoint=True)
    assert resumed.state.global_step == 4 and complete_checkpoint(out / "checkpoint-4", manifest_required=True)
    # ... and with none sealed (a plain Trainer's checkpoints), takes the last whose trainer_state.json reads
    for folder in out.glob("checkpoint-*"):
        (folder / CHECKPOINT_MANIFEST).unlink()
    assert last_complete_checkpoint(out) == out / "checkpoint-4"


def test_save_total_limit_set_after_the_config_is_still_applied_after_the_seal(tmp_path):
    trainer = trainer_for(tmp_path, updates_per_iteration=3, save_strategy="steps", save_steps=1)
    trainer.args.set_save(strategy="steps", steps=1, total_limit=1)
    trainer.train()
    assert trainer.args.save_total_limit is None and trainer.args.sealed_save_total_limit == 1
    assert sorted(p.name for p in (tmp_path / "out").glob("checkpoint-*")) == ["checkpoint-3"]
    with pytest.raises(ValueError, match="same setting"):
        config(tmp_path, save_total_limit=2, sealed_save_total_limit=3)


@pytest.mark.parametrize("where", ["trainer", "seal"])
def test_a_full_disk_during_a_checkpoint_stops_with_a_clear_error(tmp_path, monkeypatch, where):
    import errno

    from transformers.trainer_callback import TrainerState

    from ricol_trl.trainer import storage

    def full(*args, **kwargs):
        raise OSError(errno.ENOSPC, "No space left on device")

    if where == "trainer":   # the Trainer's own files: trainer_state.json, which it writes last
        monkeypatch.setattr(TrainerState, "save_to_json", full)
    else:                    # RICOL's manifest, once the Trainer's files are written
        monkeypatch.setattr(storage, "seal_checkpoint", full)
    trainer = trainer_for(tmp_path, updates_per_iteration=2)
    trainer.add_callback(StopAt(1))   # a save decided by a callback after the trainer's own
    # half a checkpoint is removed; one whose Trainer files are all written (unsealed, and no other
    # checkpoint is sealed) is kept, and a resume would take it
    last = "checkpoint-1" if where == "seal" else "none"
    with pytest.raises(RuntimeError, match=rf"could not write checkpoint-1 \(No space left on device\); "
                                           rf"the last complete checkpoint is {last} .*resume_from_checkpoint=True"):
        trainer.train()
    assert (tmp_path / "out" / "checkpoint-1").exists() == (where == "seal")


def test_a_disk_error_outside_a_checkpoint_is_not_taken_for_one(tmp_path, monkeypatch):
    import errno

    def full(self, *args, **kwargs):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(RICOLTrainer, "compute_loss", full)
    trainer = trainer_for(tmp_path, updates_per_iteration=2, save_strategy="steps", save_steps=1)
    with pytest.raises(OSError, match="No space left on device"):
        trainer.train()


# ---------------------------------------------------------------------------------- hub
def test_push_to_hub_uploads_adapter_and_model_card(tmp_path, fake_hub):
    trainer = trainer_for(tmp_path, push_to_hub=False, hub_model_id="user/ricol-goto", hub_token="hf_dummy_token")
    trainer.train()
    trainer.push_to_hub()
    files = fake_hub.files("user/ricol-goto")
    assert "adapter_model.safetensors" in files and "adapter_config.json" in files
    card = files["README.md"].decode()
    assert "ricol" in card and "trl" in card and "Retrospective In-Context Learning" in card
    assert not any(path.startswith(("trajectories", "reflections")) for path in files)
    assert not fake_hub.unhandled


# ---------------------------------------------------------------------------------- CLI
def test_cli_train_with_a_yaml_file(tmp_path):
    yaml_file = tmp_path / "train.yaml"
    yaml_file.write_text(
        "model: tiny\nenv: keydoor\nreflector: expert\n"
        f"output_dir: {tmp_path / 'cli'}\nnum_iterations: 1\nepisodes_per_iteration: 2\nnum_envs: 2\n"
        "updates_per_iteration: 1\nper_device_train_batch_size: 2\neval_episodes: 2\nmax_episode_steps: 6\n"
        "lora_r: 4\ndisable_tqdm: true\nuse_cpu: true\n"
    )
    from ricol_trl.cli import main

    assert main(["train", "--config", str(yaml_file), "--alpha", "0.25"]) == 0
    summary = json.loads((tmp_path / "cli/summary.json").read_text())
    assert "eval_before_success_rate" in summary["before"] and "eval_after_success_rate" in summary["after"]
    assert len(summary["iterations"]) == 1
    assert (tmp_path / "cli/adapter_model.safetensors").exists()
    assert (tmp_path / "cli/learning_curve.png").exists()
    record = json.loads((tmp_path / "cli/trajectories/iteration-0000/metrics.json").read_text())
    assert record["episodes"] == 2
    # the flag overrode the file's default: pi* = pi^(0.75) pi'^(0.25)
    rows = datasets.load_from_disk(str(tmp_path / "cli/trajectories/iteration-0000/rows"))
    expected = ricl_target(torch.tensor(rows["logprobs_base"]), torch.tensor(rows["logprobs_icl"]).transpose(0, 1), 0.25)
    assert torch.allclose(torch.tensor(rows["train_weights"]), expected, atol=1e-5)


@pytest.mark.parametrize("method", [
    ["--advantage_estimator", "gigpo", "--loss_type", "token_awr", "--group_size", "2", "--gigpo_anchor", "state"],
    ["--loss_type", "self_distill", "--distillation_mode", "full_logits", "--distillation_alpha", "0.0"],
])
def test_cli_trains_gigpo_and_self_distillation(tmp_path, method):
    from ricol_trl.cli import main

    out = tmp_path / "cli"
    assert main(["train", "--model", "tiny", "--env", "keydoor", "--output_dir", str(out), "--num_iterations", "1",
                 "--episodes_per_iteration", "2", "--num_envs", "2", "--updates_per_iteration", "1",
                 "--per_device_train_batch_size", "2", "--eval_episodes", "2", "--max_episode_steps", "4", "--lora_r", "4",
                 "--disable_tqdm", "true", "--use_cpu", "true", "--evaluate_before", "false", *method]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert len(summary["iterations"]) == 1 and "eval_after_success_rate" in summary["after"]
    rows = datasets.load_from_disk(str(out / "trajectories/iteration-0000/rows"))
    if "gigpo" in method:
        assert len(set(rows["seed"])) == 1 and len(set(rows["episode_id"])) == 2 and "step_advantage" in rows.column_names
    else:
        assert "feedback" in rows.column_names and (out / "trajectories/iteration-0000/teacher_logprobs.pt").exists()


def test_cli_train_reports_a_fatal_fault_in_one_line_and_the_traceback_only_under_debug(tmp_path, capsys):
    from ricol_trl.cli import main

    (tmp_path / "file").write_text("x")   # output_dir below a regular file: not writable, even for root
    argv = ["train", "--model", "tiny", "--env", "keydoor", "--output_dir", str(tmp_path / "file" / "out"),
            "--num_iterations", "1", "--use_cpu", "true", "--disable_tqdm", "true", "--evaluate_before", "false"]
    assert main(argv) == 1
    err = capsys.readouterr().err
    lines = [line for line in err.strip().splitlines() if line.startswith("ricol-trl train:") or "Traceback" in line]
    assert lines[0].startswith("ricol-trl train: PermissionError: output_dir") and "is not writable" in lines[0]
    assert "Traceback" not in err and "--log_level debug" in err
    with pytest.raises(PermissionError, match="is not writable"):
        main(argv + ["--log_level", "debug"])


def test_cli_train_rejects_unknown_yaml_keys(tmp_path):
    yaml_file = tmp_path / "bad.yaml"
    yaml_file.write_text("model: tiny\nnot_an_option: 3\n")
    from ricol_trl.cli import main

    with pytest.raises(SystemExit, match="not_an_option"):
        main(["train", "--config", str(yaml_file)])


# ---------------------------------------------------------------------------------- two processes
@pytest.mark.slow
def test_two_process_accelerate_run(tmp_path):
    script = tmp_path / "train2.py"
    script.write_text(f"""
import os, json, torch
torch.set_num_threads(1)
from peft import LoraConfig
from ricol_trl import RICOLConfig, RICOLTrainer
from ricol_trl.models import make_tiny_model
from ricol_trl.reflectors import KeyDoorHindsightReflector
model, tokenizer = make_tiny_model()
args = RICOLConfig(output_dir={str(tmp_path / 'ddp')!r}, num_iterations=2, episodes_per_iteration=4, num_envs=2,
                   updates_per_iteration=2, per_device_train_batch_size=2, max_episode_steps=6, eval_episodes=4,
                   disable_tqdm=True, use_cpu=True, learning_rate=5e-3)
trainer = RICOLTrainer(model, args=args, env="keydoor", reflector=KeyDoorHindsightReflector(),
                       processing_class=tokenizer, peft_config=LoraConfig(r=4, target_modules="all-linear"))
trainer.train()
metrics = trainer.evaluate()
lora = {{n: p.detach().sum().item() for n, p in trainer.model.named_parameters() if "lora_" in n}}
with open({str(tmp_path / 'ddp')!r} + f"/rank{{args.process_index}}.json", "w") as f:
    json.dump({{"world": args.world_size, "eval": metrics, "lora": lora,
               "records": [json.load(open(p)) for p in sorted(__import__('glob').glob({str(tmp_path / 'ddp')!r} + f"/trajectories/*-rank{{args.process_index}}/metrics.json"))]}}, f)
""")
    result, _ = launch_two_processes(script)
    assert result.returncode == 0, result.stderr[-3000:]
    ranks = [json.loads((tmp_path / f"ddp/rank{r}.json").read_text()) for r in (0, 1)]
    assert all(r["world"] == 2 for r in ranks)
    # each process played its share; metrics are summed over both
    assert all(r["eval"]["eval_episodes"] == 4 for r in ranks)
    assert all([x["episodes"] for x in r["records"]] == [4, 4] for r in ranks)
    # data parallel: both processes hold the same adapter after training
    assert ranks[0]["lora"].keys() == ranks[1]["lora"].keys()
    assert all(abs(ranks[0]["lora"][n] - ranks[1]["lora"][n]) < 1e-5 for n in ranks[0]["lora"])
    shards = sorted(p.name for p in (tmp_path / "ddp/trajectories").iterdir())
    assert shards == ["iteration-0000-rank0", "iteration-0000-rank1", "iteration-0001-rank0", "iteration-0001-rank1"]


def test_a_fresh_run_moves_an_earlier_runs_trajectories_aside(tmp_path):
    first = trainer_for(tmp_path)
    first.train()
    old = datasets.load_from_disk(str(tmp_path / "out/trajectories/iteration-0000/rows"))
    second = trainer_for(tmp_path, episodes_per_iteration=3)
    with pytest.warns(UserWarning, match="earlier run"):
        second.train()
    new = datasets.load_from_disk(str(tmp_path / "out/trajectories/iteration-0000/rows"))
    assert len(set(new["episode_id"])) == 3          # collected again, not the earlier run's rows
    aside = [p for p in (tmp_path / "out").iterdir() if p.name.startswith("trajectories-previous-")]
    assert len(aside) == 1
    kept = datasets.load_from_disk(str(aside[0] / "iteration-0000/rows"))
    assert kept["episode_id"] == old["episode_id"]   # nothing lost


def test_bf16_autocast_update_and_scoring(tmp_path):
    trainer = trainer_for(tmp_path, env="keydoor", reflector=KeyDoorHindsightReflector(), bf16=True,
                          scoring_precision="bf16", eval_episodes=0)
    lora_before, base_before = split_state(trainer.model)
    trainer.train()
    lora_after, base_after = split_state(trainer.model)
    losses = [e["loss"] for e in trainer.state.log_history if "loss" in e]
    assert len(losses) == 2 and all(torch.isfinite(torch.tensor(losses)))
    assert any(not torch.equal(lora_before[n], lora_after[n]) for n in lora_before)
    assert all(torch.equal(base_before[n], base_after[n]) for n in base_before)


def test_an_unknown_environment_id_fails_at_construction_with_close_matches(tmp_path):
    model, tokenizer = make_tiny_model()
    with pytest.raises(ValueError, match="Did you mean: babyai/goto"):
        RICOLTrainer(model, args=config(tmp_path), env="babyai/gotoo", reflector=BabyAIHindsightReflector(),
                     processing_class=tokenizer)


class _BrokenReflector(KeyDoorHindsightReflector):
    def reflect_views(self, views, sample=0):
        raise ConnectionError("reflector endpoint refused the connection")


def test_a_failing_reflector_costs_feedback_not_the_run(tmp_path):
    trainer = trainer_for(tmp_path, env="keydoor", reflector=_BrokenReflector(), eval_episodes=0)
    with pytest.warns(UserWarning, match="failed and get no feedback"):
        trainer.train()
    record = trainer.iteration_records()[0]
    assert record["reflector_failures"] == record["env_steps"] and record["feedback_fraction"] == 0.0
    rows = datasets.load_from_disk(str(tmp_path / "out/trajectories/iteration-0000/rows"))
    # no feedback: pi' = pi, so every advantage is zero and pi* = pi
    assert all(abs(a) < 1e-6 for a in rows["advantage"])
    losses = [e["loss"] for e in trainer.state.log_history if "loss" in e]
    assert len(losses) == 2 and all(torch.isfinite(torch.tensor(losses)))


def test_a_read_only_output_dir_is_refused_before_any_work(tmp_path):
    if os.geteuid() == 0:
        # root ignores permission bits: use a path below a regular file instead
        (tmp_path / "file").write_text("x")
        folder = tmp_path / "file" / "out"
    else:
        folder = tmp_path / "ro"
        folder.mkdir()
        folder.chmod(0o500)
    model, tokenizer = make_tiny_model()
    with pytest.raises(PermissionError, match="is not writable"):
        RICOLTrainer(model, args=config(tmp_path, output_dir=str(folder)), env="keydoor",
                     reflector=KeyDoorHindsightReflector(), processing_class=tokenizer)


# ---------------------------------------------------------------------------------- epochs over all rows
def test_every_row_is_trained_once_per_epoch(tmp_path):
    trainer = trainer_for(tmp_path, updates_per_iteration=None, epochs_per_iteration=2, num_iterations=2,
                          per_device_train_batch_size=3)
    seen: dict[int, list[list[int]]] = {}
    original = trainer._next_rows

    def recording():
        seen.setdefault(trainer._buffer_iteration, []).append(
            list(trainer._micro_batches[trainer._cursor % len(trainer._micro_batches)]))
        return original()

    trainer._next_rows = recording
    trainer.train()
    records = trainer.iteration_records()
    assert [r["iteration"] for r in records] == [0, 1]
    total = 0
    for record in records:
        k, n = record["iteration"], record["rows"]
        batches = seen[k]
        # ceil(n / 3) micro-batches per pass, two passes, one micro-batch per optimizer step
        assert record["update_steps"] == len(batches) == 2 * -(-n // 3)
        first, second = batches[: len(batches) // 2], batches[len(batches) // 2:]
        for one_pass in (first, second):
            used = sorted(i for batch in one_pass for i in batch)
            assert used == list(range(n))            # every row exactly once per pass
        assert first != second                        # a fresh order for the second pass
        total += record["update_steps"]
    assert trainer.state.global_step == total         # training stopped after the last iteration


def test_resume_mid_epoch_equals_an_uninterrupted_run(tmp_path):
    common = dict(num_iterations=2, updates_per_iteration=None, epochs_per_iteration=2, save_strategy="steps",
                  save_steps=10_000)
    reference = trainer_for(tmp_path / "reference", **common)
    reference.train()
    first_steps = reference.iteration_records()[0]["update_steps"]
    stop_at = first_steps + 1                      # the second micro-batch of iteration 1's first pass
    first = trainer_for(tmp_path / "resumed", **common)
    first.add_callback(StopAt(stop_at))
    first.train()
    assert first.state.global_step == stop_at
    second = trainer_for(tmp_path / "resumed", **common)
    second.train(resume_from_checkpoint=True)
    assert second.state.global_step == reference.state.global_step
    assert [r["update_steps"] for r in second.iteration_records()] == [r["update_steps"] for r in reference.iteration_records()]
    assert same_adapters(reference, second)


def test_the_config_bounds_max_steps_and_refuses_an_unknown_step_cap(tmp_path):
    trainer = trainer_for(tmp_path, updates_per_iteration=None, epochs_per_iteration=3, num_iterations=2,
                          episodes_per_iteration=2, max_episode_steps=5, per_device_train_batch_size=2)
    # 2 iterations x 3 passes x ceil(2 episodes x 5 steps / 2)
    assert trainer.args.max_steps == 2 * 3 * 5
    from ricol_trl.envs import make_env

    with pytest.raises(ValueError, match="step cap"):   # a factory's cap is not known in advance
        trainer_for(tmp_path / "factory", env=lambda: make_env("keydoor"), updates_per_iteration=None, max_episode_steps=None,
                    reflector=KeyDoorHindsightReflector())


# ---------------------------------------------------------------------------------- the expert ceiling
def test_expert_targets_are_uniform_over_the_planners_optimal_actions(tmp_path):
    from ricol_trl.advantages import expert_target

    actions = ["turn left", "turn right", "go forward", "pick up"]
    assert expert_target([["go forward"], ["turn left", "turn right"], []], [actions] * 3) == [
        [0, 0, 1, 0], [0.5, 0.5, 0, 0], [0, 0, 0, 0]]
    with pytest.raises(ValueError):
        expert_target([["go forward"]], [actions, actions])

    trainer = trainer_for(tmp_path, advantage_estimator="expert", num_iterations=1, updates_per_iteration=None)
    trainer.train()
    rows = datasets.load_from_disk(str(tmp_path / "out/trajectories/iteration-0000/rows"))
    reflector = BabyAIHindsightReflector()
    for row in rows:
        optimal = reflector.plan(row["env_state"]).optimal_actions      # the planner, asked again
        assert sorted(row["optimal_actions"]) == sorted(optimal)
        expected = [1.0 / len(optimal) if a in optimal else 0.0 for a in row["actions"]] if optimal else [0.0] * len(row["actions"])
        assert row["train_weights"] == pytest.approx(expected)
        assert "logprobs_icl" not in rows.column_names          # the ceiling needs no in-context scoring
    record = trainer.iteration_records()[0]
    assert record["fit/kl_target_after"] < record["fit/kl_target_before"]   # the update moved toward pi*


def test_expert_estimator_refuses_a_reflector_without_optimal_actions(tmp_path):
    with pytest.raises(ValueError, match="optimal_actions"):
        model, tokenizer = make_tiny_model()
        RICOLTrainer(model, args=config(tmp_path, advantage_estimator="expert"), env="babyai/goto",
                     processing_class=tokenizer, peft_config=lora())
    with pytest.raises(ValueError, match="loss_type='target'"):
        config(tmp_path, advantage_estimator="expert", loss_type="token_awr")


def test_labels_estimator_distils_the_noisy_labels_the_expert_ceiling_does_not(tmp_path):
    from ricol_trl.reflectors import NoisyReflector, make_reflector

    def rows_of(name, estimator):
        noisy = NoisyReflector(make_reflector("trajectory", "babyai/goto"), accuracy=0.0, seed=3)
        trainer = trainer_for(tmp_path / name, reflector=noisy, advantage_estimator=estimator, num_iterations=1,
                              updates_per_iteration=None)
        trainer.train()
        return datasets.load_from_disk(str(tmp_path / name / "out/trajectories/iteration-0000/rows"))

    labelled = rows_of("labels", "labels")
    judged = [row for row in labelled if row["feedback_action"][0]]
    assert judged and "logprobs_icl" not in labelled.column_names
    for row in judged:   # all the mass on the (wrong) label the reflector gave
        label = row["feedback_action"][0]
        assert label not in row["optimal_actions"]
        assert row["train_weights"] == pytest.approx([1.0 if a == label else 0.0 for a in row["actions"]])
    for row in labelled:
        if not row["feedback_action"][0]:
            assert row["train_weights"] == [0.0] * len(row["actions"])   # unjudged: trains nothing
    ceiling = rows_of("expert", "expert")   # reads optimal_actions, which the noise leaves alone
    row = next(r for r in ceiling if r["optimal_actions"])
    assert row["train_weights"] == pytest.approx([1.0 / len(row["optimal_actions"]) if a in row["optimal_actions"] else 0.0
                                                  for a in row["actions"]])


def test_labels_estimator_refuses_a_reflector_that_names_no_action(tmp_path):
    model, tokenizer = make_tiny_model()
    with pytest.raises(ValueError, match="names actions"):
        RICOLTrainer(model, args=config(tmp_path, advantage_estimator="labels"), env="babyai/goto",
                     processing_class=tokenizer, peft_config=lora())
    with pytest.raises(ValueError, match="loss_type='target'"):
        config(tmp_path, advantage_estimator="labels", loss_type="token_awr")


# ---------------------------------------------------------------------------------- aggregation (DAgger)
def test_aggregation_draws_the_window_of_earlier_rows_at_the_current_rows_step_count(tmp_path):
    from ricol_trl.trainer.schedule import aggregated_iterations, steps_for

    assert aggregated_iterations(2, 5) == [4, 3] and aggregated_iterations(-1, 3) == [2, 1, 0]
    assert aggregated_iterations(0, 3) == [] and aggregated_iterations(3, 1) == [0]
    trainer = trainer_for(tmp_path, advantage_estimator="labels", aggregate_iterations=1, num_iterations=3,
                          updates_per_iteration=None, episodes_per_iteration=4, num_envs=4)
    trainer.train()
    records = trainer.iteration_records()
    # the update's step count is that of the iteration's own rows, whatever joins them
    assert [r["update_steps"] for r in records] == [steps_for(r["rows"], trainer.args) for r in records]
    # a window of one: each iteration adds the rows of the one before it, and only those
    assert [r["aggregated_rows"] for r in records] == [0, records[0]["rows"], records[1]["rows"]]
    assert trainer.state.global_step == sum(r["update_steps"] for r in records)
    last = trainer._buffer
    assert len(last) == records[2]["rows"] + records[1]["rows"]
    saved = datasets.load_from_disk(str(tmp_path / "out/trajectories/iteration-0001/rows"))
    assert [r["prompt_ids"] for r in last[records[2]["rows"]:]] == [encode_prompt(trainer.processing_class, p)
                                                                  for p in saved["prompt"]]
    # with a pool twice the size of the step budget, the micro-batches reach into the earlier rows
    drawn = {i for batch in trainer._micro_batches for i in batch}
    assert any(i >= records[2]["rows"] for i in drawn)


def test_aggregation_changes_nothing_before_there_is_an_earlier_iteration_and_trains_on_it_after(tmp_path):
    def run(name, iterations, aggregate):
        trainer = trainer_for(tmp_path / name, advantage_estimator="labels", aggregate_iterations=aggregate,
                              num_iterations=iterations)
        trainer.train()
        return trainer

    assert same_adapters(run("plain1", 1, 0), run("aggregated1", 1, -1))
    assert not same_adapters(run("plain2", 2, 0), run("aggregated2", 2, -1))


def test_resume_with_aggregation_reads_the_earlier_rows_back_and_ends_where_the_uninterrupted_run_does(tmp_path):
    common = dict(advantage_estimator="labels", aggregate_iterations=-1, num_iterations=3, updates_per_iteration=2,
                  save_strategy="steps", save_steps=100)
    reference = trainer_for(tmp_path / "reference", **common)
    reference.train()
    first = trainer_for(tmp_path / "resumed", **common)
    first.add_callback(StopAt(5))   # in the middle of iteration 2
    first.train()
    second = trainer_for(tmp_path / "resumed", **common)
    second.train(resume_from_checkpoint=str(tmp_path / "resumed/out/checkpoint-5"))
    assert second.state.global_step == 6
    assert [r["aggregated_rows"] for r in second.iteration_records()] == [r["aggregated_rows"] for r in
                                                                         reference.iteration_records()]
    assert same_adapters(reference, second)


def test_aggregated_rows_of_an_unsaved_iteration_are_left_out_with_a_warning():
    from ricol_trl.trainer.update import AggregatedRows

    saved = {0: datasets.Dataset.from_dict({"x": [1, 2]})}
    pool = AggregatedRows(-1, saved.get, lambda data: [{"x": x} for x in data["x"]])
    assert pool.earlier(0, [{"x": 0}]) == []
    pool.kept.clear()   # a resumed run: nothing in memory, iteration 0 on disk, iteration 1 lost
    with pytest.warns(UserWarning, match="iteration 1's rows are not saved"):
        assert pool.earlier(2, [{"x": 9}]) == [{"x": 1}, {"x": 2}]
    assert AggregatedRows(0, saved.get, list).earlier(3, [{"x": 3}]) == []


def test_aggregation_refuses_targets_of_the_policy_that_played_and_unsaved_rows_naming_the_fix(tmp_path):
    with pytest.raises(ValueError, match="use advantage_estimator='labels' or 'expert', or set aggregate_iterations=0"):
        config(tmp_path, aggregate_iterations=2)   # "ricl": pi* = pi_k exp(A / beta)
    with pytest.raises(ValueError, match="set save_trajectories=True"):
        config(tmp_path, advantage_estimator="labels", aggregate_iterations=-1, save_trajectories=False)
    with pytest.raises(ValueError, match="aggregate_iterations must be an integer >= -1"):
        config(tmp_path, advantage_estimator="labels", aggregate_iterations=-2)
    config(tmp_path, advantage_estimator="expert", aggregate_iterations=-1)   # accepted


# ---------------------------------------------------------------------------------- rare-label weighting
def test_label_balance_gives_every_named_action_the_same_total_weight_and_keeps_the_loss_size():
    from ricol_trl.trainer.update import balance_labels

    actions = [[1], [2, 3], [4]]   # three actions by their tokens: "forward", "pick up", "drop"
    rows = ([{"action_ids": actions, "weights": [1.0, 0.0, 0.0]}] * 6 + [{"action_ids": actions, "weights": [0.0, 1.0, 0.0]}] * 2
            + [{"action_ids": actions, "weights": [0.0, 0.0, 0.0]}])   # a non-finite row: weight 0, stays 0
    balanced = balance_labels(rows, 1.0)
    totals = [sum(r["weights"][k] for r in balanced) for k in range(3)]
    assert totals[0] == pytest.approx(totals[1]) and totals[2] == 0.0
    assert sum(sum(r["weights"]) for r in balanced) / len(balanced) == pytest.approx(1.0)   # the loss keeps its size
    assert rows[0]["weights"] == [1.0, 0.0, 0.0]   # the pool's rows are copied, not changed
    # half the exponent: the rare label is raised less, by sqrt(6 / 2) per row instead of 6 / 2
    half = balance_labels(rows, 0.5)
    assert half[6]["weights"][1] / half[0]["weights"][0] == pytest.approx(3 ** 0.5)
    # a row that names two actions weighs the mean of their scales
    mixed = balance_labels(rows + [{"action_ids": actions, "weights": [0.5, 0.5, 0.0]}], 1.0)
    assert sum(mixed[-1]["weights"]) == pytest.approx((mixed[0]["weights"][0] + mixed[6]["weights"][1]) / 2)
    assert balance_labels(rows, 0.0) is rows and balance_labels([], 1.0) == []


def test_label_balance_reweights_the_updates_rows_and_changes_what_is_learned(tmp_path):
    def run(name, power):
        trainer = trainer_for(tmp_path / name, advantage_estimator="labels", label_balance=power, num_iterations=1,
                              episodes_per_iteration=4, num_envs=4)
        trainer.train()
        return trainer

    plain, balanced = run("plain", 0.0), run("balanced", 1.0)
    assert [r["prompt_ids"] for r in plain._buffer] == [r["prompt_ids"] for r in balanced._buffer]
    sizes = [sum(r["weights"]) for r in balanced._buffer]
    assert sum(sizes) / len(sizes) == pytest.approx(1.0) and max(sizes) > 1.0 > min(sizes)   # rows now differ
    assert all(sum(r["weights"]) == pytest.approx(1.0) for r in plain._buffer)
    assert not same_adapters(plain, balanced)


def test_label_balance_refuses_a_target_that_names_no_action_and_a_negative_exponent(tmp_path):
    with pytest.raises(ValueError, match="use advantage_estimator='labels' or 'expert', or set label_balance=0"):
        config(tmp_path, label_balance=1.0)   # "ricl": pi* spreads over every action
    with pytest.raises(ValueError, match="label_balance must be a number >= 0"):
        config(tmp_path, advantage_estimator="labels", label_balance=-1)
    config(tmp_path, advantage_estimator="expert", label_balance=0.5)   # accepted


def test_expert_start_starts_training_episodes_along_the_planners_solution_and_evaluations_at_reset(tmp_path):
    trainer = trainer_for(tmp_path, env="babyai/putnext", expert_start=0.9, num_iterations=1, episodes_per_iteration=4,
                          num_envs=4, eval_episodes=4)
    trainer.train()
    rows = datasets.load_from_disk(str(tmp_path / "out/trajectories/iteration-0000/rows")).to_list()
    first = [json.loads(r["env_state"]) for r in rows if r["step"] == 0]
    assert len(first) == 4 and any(state["step"] > 0 for state in first)   # started past the reset state
    assert all(r["step"] < 5 for r in rows)   # max_episode_steps counts the policy's steps only
    evaluation = trainer._rollout(trainer.eval_env, [100_000, 100_001], greedy=True, prefix="e-", seed=0, max_episode_steps=3)
    assert all(json.loads(r["env_state"])["step"] == 0 for r in evaluation.rows.to_list() if r["step"] == 0)


def test_expert_start_is_refused_without_a_planner_offline_and_out_of_range(tmp_path):
    with pytest.raises(ValueError, match="expert_start must be a number in \\[0, 1\\]"):
        config(tmp_path, expert_start=2.0)
    with pytest.raises(ValueError, match="planner for \\['babyai'\\] environments only"):
        trainer_for(tmp_path, env="keydoor", reflector=KeyDoorHindsightReflector(), expert_start=0.5)
    from ricol_trl.trainer import inputs

    with pytest.raises(ValueError, match="an offline run plays none"):
        inputs.check_environments(config(tmp_path, expert_start=0.5), "babyai/goto", None, offline=True)


# ---------------------------------------------------------------------------------- held-out agreement
def test_held_out_agreement_is_measured_on_fixed_unseen_states(tmp_path):
    trainer = trainer_for(tmp_path, agreement_states=10, num_iterations=2)
    first = trainer.expert_agreement()
    data = trainer._agreement_states()
    assert first["agreement/states"] == len(data) == 10
    logprobs = trainer.scorer.score(data["prompt"], data["actions"]).logprobs
    hand = [float(logprobs[b, : len(a)].exp()[[x in o for x in a]].sum()) for b, (a, o) in
            enumerate(zip(data["actions"], data["optimal_actions"]))]
    assert first["agreement/p_optimal"] == pytest.approx(sum(hand) / len(hand), abs=1e-6)
    assert 0.0 <= first["agreement/argmax"] <= 1.0
    trainer.train()
    assert trainer._agreement_states()["prompt"] == data["prompt"]          # the same states throughout
    records = trainer.iteration_records()
    assert records[0]["agreement/p_optimal"] == pytest.approx(first["agreement/p_optimal"], abs=1e-6)
    assert records[1]["agreement/p_optimal"] != pytest.approx(first["agreement/p_optimal"], abs=1e-6)  # trained
    metrics = trainer.evaluate()
    assert "eval_agreement_argmax" in metrics and "eval_agreement_p_optimal" in metrics
    training = {(e, s) for k in (0, 1) for e, s in zip(*datasets.load_from_disk(
        str(tmp_path / f"out/trajectories/iteration-{k:04d}/rows")).select_columns(["episode_id", "step"]).to_dict().values())}
    assert training  # and none of the held-out prompts is a training prompt's state seed (seeds are disjoint)
    seeds = set(trainer._seeds(0, 2, trainer.args.rollout_seed) + trainer._seeds(1, 2, trainer.args.rollout_seed))
    assert all(trainer.args.eval_seed + trainer.AGREEMENT_SEED_OFFSET + i not in seeds for i in range(10))


def test_cli_train_expert_ceiling_with_the_action_style_prints_intervals(tmp_path, capsys):
    yaml_file = tmp_path / "train.yaml"
    yaml_file.write_text(
        "model: tiny\nenv: babyai/goto\nreflector: expert\nreflector_style: action\nreflector_unseen: search\n"
        "advantage_estimator: expert\n"
        f"output_dir: {tmp_path / 'cli'}\nnum_iterations: 1\nepisodes_per_iteration: 2\nnum_envs: 2\n"
        "per_device_train_batch_size: 4\neval_episodes: 2\nmax_episode_steps: 4\nhistory_window: 0\n"
        "agreement_states: 4\nlora_r: 4\ndisable_tqdm: true\nuse_cpu: true\n"
    )
    from ricol_trl.cli import main

    assert main(["train", "--config", str(yaml_file)]) == 0
    out = capsys.readouterr().out
    assert "before training: greedy success" in out and "after training : greedy success" in out
    assert "95 % interval" in out and "to the environment's own step cap" in out and "expert agreement on 4" in out
    rows = datasets.load_from_disk(str(tmp_path / "cli/trajectories/iteration-0000/rows"))
    assert all(f[0].endswith("is the best action here.") and f[0].count("'") == 2 for f in rows["feedback"] if f[0])
    searching = [json.loads(raw[0]).get("searching", False) for raw in rows["feedback_raw"]]
    assert any(searching)   # an untrained agent often faces away from its target
    for row, search in zip(rows, searching):
        if search:
            assert row["feedback_action"] == ["turn left"] and row["optimal_actions"] == ["turn left"]
    from ricol_trl.cli import expert_reflector

    with pytest.raises(ValueError, match="BabyAI.s reflectors only"):
        expert_reflector("keydoor", unseen="search")
    record = json.loads((tmp_path / "cli/trajectories/iteration-0000/metrics.json").read_text())
    assert record["update_steps"] == -(-record["rows"] // 4)      # one pass over all rows by default


def test_reference_critic_tilts_the_policy_by_the_base_models_in_context_shift(tmp_path):
    from ricol_trl.advantages import ricl_advantages, tilted_target

    trainer = trainer_for(tmp_path, icl_scorer="reference", num_iterations=2, alpha=2.0, updates_per_iteration=None)
    trainer.train()
    for k in (0, 1):
        rows = datasets.load_from_disk(str(tmp_path / f"out/trajectories/iteration-{k:04d}/rows"))
        policy = torch.tensor(rows["logprobs_policy"])
        assert torch.allclose(policy, torch.tensor(rows["action_logprobs"]), atol=1e-6)   # pi_k as it acted
        A, _ = ricl_advantages(torch.tensor(rows["logprobs_base"]), torch.tensor(rows["logprobs_icl"]).transpose(0, 1))
        expected = tilted_target(policy, A, 2.0)
        assert torch.allclose(torch.tensor(rows["train_weights"]), expected, atol=1e-5)
        if k == 0:   # the adapter starts at zero: critic and policy agree
            assert torch.allclose(torch.tensor(rows["logprobs_base"]), policy, atol=1e-4)
        else:        # after an update the critic is still the base model, not pi_1
            assert not torch.allclose(torch.tensor(rows["logprobs_base"]), policy, atol=1e-3)
    with pytest.raises(ValueError, match="loss_type='target'"):
        config(tmp_path, icl_scorer="reference", loss_type="token_awr")


def test_base_anchor_one_trains_toward_the_critics_in_context_policy_at_every_iteration(tmp_path):
    # base_anchor=1, alpha=beta=1: pi* is the base model's policy with the feedback in its prompt,
    # at iteration 1 too, where pi_1 differs from the base
    trainer = trainer_for(tmp_path, icl_scorer="reference", num_iterations=2, base_anchor=1.0, updates_per_iteration=None)
    trainer.train()
    rows = datasets.load_from_disk(str(tmp_path / "out/trajectories/iteration-0001/rows"))
    icl = torch.tensor(rows["logprobs_icl"])[:, 0, :]
    assert not torch.allclose(torch.tensor(rows["logprobs_base"]), torch.tensor(rows["logprobs_policy"]), atol=1e-3)
    assert torch.allclose(torch.tensor(rows["train_weights"]), torch.log_softmax(icl, -1).exp(), atol=1e-5)


def test_the_default_critic_is_the_base_model_for_the_target_loss_on_adapters(tmp_path):
    # icl_scorer="auto": the frozen base model where it can be one, the paper's pi_k elsewhere
    assert RICOLConfig(output_dir=str(tmp_path)).icl_scorer == "auto"
    assert trainer_for(tmp_path).icl_scorer == "reference"
    assert trainer_for(tmp_path, loss_type="token_awr").icl_scorer == "policy"
    assert trainer_for(tmp_path, icl_scorer="policy").icl_scorer == "policy"
    model, tokenizer = make_tiny_model()
    without_adapters = RICOLTrainer(model, args=config(tmp_path), env="keydoor", reflector=KeyDoorHindsightReflector(),
                                    processing_class=tokenizer)
    assert without_adapters.icl_scorer == "policy"
    with pytest.raises(ValueError, match="icl_scorer='reference' needs adapters"):
        RICOLTrainer(make_tiny_model()[0], args=config(tmp_path, icl_scorer="reference"), env="keydoor",
                     reflector=KeyDoorHindsightReflector(), processing_class=tokenizer)


def test_the_readme_main_job_config_runs_as_written(tmp_path, capsys):
    # every option of the README's main job is accepted; only the model and the sizes are shrunk here
    run_example_shrunk(ROOT / "examples" / "train_babyai_goto.yaml", tmp_path / "run", capsys)


def assert_trained_alike(first, second):
    """Two trainers' runs reached the same adapter: the same losses step by step (fp32), and LoRA B
    weights apart by under 1 % of how far the adapter moved. The paths compared give the same
    gradient to 1e-5 per micro-batch (tests/test_losses.py); over a run, Adam divides by the
    gradients' running scale, which lifts float rounding in near-zero gradients to a step's size,
    hence the relative bound."""
    losses_of = lambda t: [h["weighted_nll"] for h in t.state.log_history if "weighted_nll" in h]  # noqa: E731
    assert_close(torch.tensor(losses_of(second)), torch.tensor(losses_of(first)), fp32=1e-5, precision="fp32")
    a, _ = split_state(first.model)
    b, _ = split_state(second.model)
    moved = sum((w ** 2).sum().item() for n, w in a.items() if "lora_B" in n) ** 0.5
    apart = sum(((a[n] - b[n]) ** 2).sum().item() for n in a if "lora_B" in n) ** 0.5
    assert moved > 0.05 and apart < 0.01 * moved   # measured: 0.28 and 3e-4
    assert max((a[n] - b[n]).abs().max().item() for n in a) < 1e-3


def test_a_folded_update_trains_the_adapter_a_row_per_state_update_trains(tmp_path):
    runs = {}
    for fold in (0, 4096):
        trainer = trainer_for(tmp_path / f"fold{fold}", per_device_train_batch_size=4, updates_per_iteration=None,
                              update_fold_tokens=fold, bf16=False)
        shapes = []
        handle = trainer.model.get_input_embeddings().register_forward_hook(
            lambda m, args, out: shapes.append(tuple(args[0].shape)) if torch.is_grad_enabled() else None)
        trainer.train()
        handle.remove()
        runs[fold] = (trainer, shapes)
    # with gradients, a row per state (rows = states of the micro-batch) or all states in one row
    assert max(rows for rows, _ in runs[0][1]) > 1 and {rows for rows, _ in runs[4096][1]} == {1}
    assert_trained_alike(runs[0][0], runs[4096][0])
    with pytest.raises(ValueError, match="update_fold_tokens"):
        config(tmp_path, update_fold_tokens=-1)
    # by default: folded where the update runs in fp32, a row per state where it runs in bf16
    assert config(tmp_path, bf16=False).update_fold_tokens == FOLD_TOKENS
    assert config(tmp_path, bf16=True, use_cpu=True).update_fold_tokens == 0
    assert config(tmp_path, bf16=True, use_cpu=True, update_fold_tokens=512).update_fold_tokens == 512


def test_a_chunked_update_trains_the_adapter_a_one_pass_update_trains(tmp_path):
    runs = {}
    for chunk in (0, 2):
        # the update in fp32 (bf16=None would follow a bf16 acting precision): the two paths' arithmetic is compared
        trainer = trainer_for(tmp_path / f"chunk{chunk}", per_device_train_batch_size=4, updates_per_iteration=None,
                              update_chunk_size=chunk, bf16=False)
        calls = []
        original = trainer._chunked_training_step
        trainer._chunked_training_step = lambda model: calls.append(1) or original(model)
        trainer.train()
        runs[chunk] = (trainer, len(calls))
    assert runs[0][1] == 0 and runs[2][1] == runs[2][0].state.global_step > 0
    assert_trained_alike(runs[0][0], runs[2][0])
    with pytest.raises(ValueError, match="update_chunk_size"):
        config(tmp_path, update_chunk_size=-1)


def test_eval_loop_escape_plays_the_evaluations_with_loop_escape_and_training_as_before(tmp_path, monkeypatch):
    from ricol_trl.trainer import ricol_trainer

    played = []

    def recording(*args, settings=None, **kwargs):
        played.append(settings)
        return run_rollouts(*args, settings=settings, **kwargs)

    monkeypatch.setattr(ricol_trainer, "run_rollouts", recording)
    trainer = trainer_for(tmp_path, eval_loop_escape=True, eval_max_episode_steps=6)
    trainer.train()
    metrics = trainer.evaluate()
    training, evaluation = played[0], played[-1]
    assert not training.greedy and not training.loop_escape
    assert evaluation.greedy and evaluation.loop_escape and evaluation.stop_on_repeat
    assert metrics["eval_episodes"] == 2
    assert not config(tmp_path).eval_loop_escape   # off by default


def test_releasing_freed_memory_changes_nothing_but_the_heap(tmp_path):
    runs = {}
    for release in (False, True):
        trainer = trainer_for(tmp_path / str(release), num_iterations=2, updates_per_iteration=None, bf16=False,
                              release_memory=release)
        trainer.train()
        runs[release] = trainer
    off, steps = runs[False], runs[True]
    assert off.memory_release.releases == 0
    # once after each iteration's collection, once per optimizer step, once per evaluation (the last iteration's)
    optimizer_steps = steps.state.global_step
    assert steps.memory_release.releases == 2 + optimizer_steps + len(steps.evaluations) and optimizer_steps >= 2
    # the same rows and the same adapter: trimming returns free pages only
    for iteration in (0, 1):
        rows = [datasets.load_from_disk(str(t._iteration_path(iteration) / "rows")) for t in (off, steps)]
        assert rows[0]["action"] == rows[1]["action"] and rows[0]["advantage"] == rows[1]["advantage"]
    assert same_adapters(off, steps)
    with pytest.raises(ValueError, match="release_memory must be True or False"):
        config(tmp_path, release_memory="always")
