"""The multi-turn GRPO baseline: episodes as one completion with masked observation turns, and
one real step of TRL's GRPOTrainer with that rollout function."""

import os

import torch

from ricol_trl.grpo import episode_prompts, episode_return_reward, make_rollout_func, play_conversations
from ricol_trl.models import make_tiny_model


def test_an_episode_is_one_completion_with_masked_observations():
    model, tokenizer = make_tiny_model()
    played = play_conversations(model, tokenizer, "keydoor", seeds=[0, 1], max_episode_steps=4,
                                generator=torch.Generator().manual_seed(0))
    assert len(played) == 2
    for episode in played:
        n = len(episode["completion_ids"])
        assert len(episode["env_mask"]) == n == len(episode["logprobs"])
        assert 1 <= episode["length"] <= 4
        # the trained tokens are exactly the chosen actions (each ends with the end-of-turn token)
        trained = [t for t, m in zip(episode["completion_ids"], episode["env_mask"], strict=True) if m]
        text = tokenizer.decode(trained)
        assert sum(text.count(a) for a in ("left", "right")) >= episode["length"]
        assert all(lp <= 0 for lp, m in zip(episode["logprobs"], episode["env_mask"], strict=True) if m)
        assert all(lp == 0 for lp, m in zip(episode["logprobs"], episode["env_mask"], strict=True) if not m)
        # prompt + completion is the chat template of the whole conversation, token for token
        full = tokenizer.decode(episode["prompt_ids"] + episode["completion_ids"])
        assert full.count("Observation:") == episode["length"]


def test_one_grpo_trainer_step_with_the_rollout_function(tmp_path):
    os.environ.setdefault("TRL_EXPERIMENTAL_SILENCE", "1")
    from peft import LoraConfig
    from trl import GRPOConfig, GRPOTrainer

    model, tokenizer = make_tiny_model()
    prompts = episode_prompts("keydoor", seeds=range(2))
    assert prompts["seed"] == [0, 1]
    args = GRPOConfig(str(tmp_path / "grpo"), num_generations=4, per_device_train_batch_size=4, max_steps=1,
                      logging_steps=1, use_cpu=True, report_to="none", learning_rate=1e-3, bf16=False,
                      max_completion_length=4096, disable_tqdm=True, save_strategy="no")
    trainer = GRPOTrainer(model=model, reward_funcs=episode_return_reward, args=args, train_dataset=prompts,
                          processing_class=tokenizer, peft_config=LoraConfig(r=4, target_modules="all-linear"),
                          rollout_func=make_rollout_func("keydoor", prompts, max_episode_steps=4))
    trainer.train()
    logged = [e for e in trainer.state.log_history if "reward" in e]
    assert len(logged) == 1
    # completion length counts only the action tokens (env_mask), 2-4 tokens per step
    assert 2 <= logged[0]["completions/mean_length"] <= 4 * 4


def test_kept_conversation_caches_play_the_same_episodes():
    model, tokenizer = make_tiny_model()
    from ricol_trl.scoring import ActionScorer

    cached = play_conversations(model, tokenizer, "keydoor", seeds=[0, 1, 2], max_episode_steps=5, greedy=True,
                                num_envs=2)
    plain = play_conversations(model, tokenizer, "keydoor", seeds=[0, 1, 2], max_episode_steps=5, greedy=True,
                               scorer=ActionScorer(model, tokenizer))
    assert len(cached) == len(plain) == 3
    for a, b in zip(cached, plain, strict=True):
        assert a["completion_ids"] == b["completion_ids"] and a["env_mask"] == b["env_mask"]
        assert torch.allclose(torch.tensor(a["logprobs"]), torch.tensor(b["logprobs"]), atol=1e-5)
        assert a["length"] == b["length"] and a["episode_return"] == b["episode_return"]
