"""A multi-turn GRPO baseline on the same text environments, through TRL's own ``GRPOTrainer``.

GRPO (TRL) trains on one completion per prompt. A multi-turn episode becomes one completion the
way TRL's environment examples and RAGEN do it: the conversation after the first prompt -- the
agent's actions (trained, ``env_mask`` 1) interleaved with the environment's observation turns
(not trained, ``env_mask`` 0) -- and the episode's return is the reward of that completion. A group
is ``num_generations`` episodes from the same reset seed, so GRPO's group baseline compares
episodes that started in the same state.

The agent acts by action-set scoring (:class:`~ricol_trl.scoring.ActionScorer`, sampled at
``temperature``), as RICOL's policy does; the tokens of each chosen action and its log-probs are
what GRPO's importance ratio sees. Unlike RICOL's prompts (the last ``history_window`` steps) the
conversation keeps the whole episode, as multi-turn GRPO does.

    from trl import GRPOConfig, GRPOTrainer
    from ricol_trl.grpo import episode_return_reward, episode_prompts, make_rollout_func

    prompts = episode_prompts("babyai/goto", seeds=range(8))
    trainer = GRPOTrainer(model, reward_funcs=episode_return_reward, train_dataset=prompts,
                          args=GRPOConfig(num_generations=4, per_device_train_batch_size=4, ...),
                          rollout_func=make_rollout_func("babyai/goto", prompts, max_episode_steps=16),
                          processing_class=tokenizer, peft_config=LoraConfig(...))
"""

from __future__ import annotations

import json
from typing import Any, Sequence

import datasets
import torch

from .envs import make_env
from .prompts import build_conversation
from .scoring import ActionScorer, encode_prompt

__all__ = ["episode_prompts", "make_rollout_func", "play_conversations", "episode_return_reward"]


def _key(messages: Sequence[dict]) -> str:
    return json.dumps([[m["role"], m["content"]] for m in messages])


def episode_prompts(env_id: str, seeds: Sequence[int], env_kwargs: dict | None = None) -> datasets.Dataset:
    """One row per reset seed: ``prompt`` (the first turn's messages) and ``seed``."""
    env = make_env(env_id, **(env_kwargs or {}))
    rows = []
    for seed in seeds:
        observation, _ = env.reset(seed=int(seed))
        rows.append({"prompt": build_conversation(env.instruction, observation), "seed": int(seed)})
    return datasets.Dataset.from_list(rows)


def play_conversations(model, tokenizer, env_id: str, seeds: Sequence[int], max_episode_steps: int = 64,
                       temperature: float = 1.0, greedy: bool = False, generator: torch.Generator | None = None,
                       env_kwargs: dict | None = None, scorer: ActionScorer | None = None,
                       num_envs: int = 8) -> list[dict[str, Any]]:
    """Play one episode per seed as one growing conversation (:func:`~ricol_trl.prompts.build_conversation`),
    ``num_envs`` episodes in lockstep at a time.

    The default scorer keeps each live conversation's KV cache (``prompt_cache_size=num_envs``),
    so a step runs only the tokens the last turn added; pass ``scorer`` to score otherwise.

    Returns per episode: ``prompt_ids``, ``completion_ids``, ``env_mask`` (1 on action tokens),
    ``logprobs`` (of the sampled action tokens; 0 on observation tokens), ``episode_return``,
    ``success``, ``length``.
    """
    if num_envs < 1:
        raise ValueError(f"num_envs must be >= 1, got {num_envs}")
    scorer = scorer or ActionScorer(model, tokenizer, temperature=temperature, prompt_cache_size=num_envs)
    played = []
    for start in range(0, len(seeds), num_envs):
        played += _play_group(scorer, tokenizer, env_id, seeds[start : start + num_envs], max_episode_steps, greedy,
                              generator, env_kwargs)
    return played


def _play_group(scorer, tokenizer, env_id, seeds, max_episode_steps, greedy, generator, env_kwargs):
    episodes = []
    for seed in seeds:
        env = make_env(env_id, **(env_kwargs or {}))
        observation, _ = env.reset(seed=int(seed))
        prompt_ids = encode_prompt(tokenizer, build_conversation(env.instruction, observation))
        episodes.append({"env": env, "observation": observation, "history": [], "prompt_ids": prompt_ids,
                         "completion_ids": [], "env_mask": [], "logprobs": [], "episode_return": 0.0,
                         "success": False, "length": 0, "done": False})
    for step in range(max_episode_steps):
        live = [e for e in episodes if not e["done"]]
        if not live:
            break
        conversations = [build_conversation(e["env"].instruction, e["observation"], e["history"]) for e in live]
        scores = scorer.score(conversations, [list(e["env"].actions) for e in live])
        for b, episode in enumerate(live):
            actions = list(episode["env"].actions)
            logp = scores.logprobs[b, : len(actions)]
            index = int(torch.argmax(logp)) if greedy else int(torch.multinomial(logp.exp(), 1, generator=generator))
            action = actions[index]
            episode["completion_ids"] += scores.completion_ids[b][index]
            episode["env_mask"] += [1] * len(scores.completion_ids[b][index])
            episode["logprobs"] += scores.token_logprobs[b][index].tolist()
            episode["history"].append((episode["observation"], action))
            observation, reward, terminated, truncated, info = episode["env"].step(action)
            episode["observation"] = observation
            episode["episode_return"] += float(reward)
            episode["length"] += 1
            if terminated or truncated or step + 1 == max_episode_steps:
                episode["done"] = True
                episode["success"] = bool(info.get("success", terminated and reward > 0))
                continue
            # the observation turn: what the chat template puts between this answer and the next one
            full = encode_prompt(tokenizer, build_conversation(episode["env"].instruction, observation, episode["history"]))
            so_far = episode["prompt_ids"] + episode["completion_ids"]
            if full[: len(so_far)] != so_far:
                raise RuntimeError("the chat template does not extend the conversation token by token; "
                                   "multi-turn GRPO needs a template that only appends")
            turn = full[len(so_far):]
            episode["completion_ids"] += turn
            episode["env_mask"] += [0] * len(turn)
            episode["logprobs"] += [0.0] * len(turn)
    for episode in episodes:
        env = episode.pop("env")
        if hasattr(env, "close"):
            env.close()
        for key in ("observation", "history", "done"):
            del episode[key]
    return episodes


def make_rollout_func(env_id: str, prompts: datasets.Dataset, max_episode_steps: int = 64, temperature: float = 1.0,
                      seed: int = 0, env_kwargs: dict | None = None):
    """A ``rollout_func`` for ``trl.GRPOTrainer``: each prompt of the batch is played as an episode
    from its reset seed (looked up in ``prompts``, the dataset of :func:`episode_prompts`)."""
    seeds = {_key(p): s for p, s in zip(prompts["prompt"], prompts["seed"])}
    generator = torch.Generator().manual_seed(seed)

    def rollout_func(batch_prompts: list, trainer) -> dict[str, list]:
        model = trainer.accelerator.unwrap_model(trainer.model)
        played = play_conversations(model, trainer.processing_class, env_id, [seeds[_key(p)] for p in batch_prompts],
                                    max_episode_steps, temperature, generator=generator, env_kwargs=env_kwargs)
        return {key: [e[key] for e in played] for key in
                ("prompt_ids", "completion_ids", "logprobs", "env_mask", "episode_return", "success", "length")}

    return rollout_func


def episode_return_reward(prompts, completions, episode_return, **kwargs) -> list[float]:
    """The reward of a completion is its episode's return (a GRPO reward function)."""
    return [float(r) for r in episode_return]
