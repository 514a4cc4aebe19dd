"""A multi-turn GRPO baseline on the same text environments, through TRL's own ``GRPOTrainer``.

GRPO (TRL) trains on one completion per prompt. A multi-turn episode becomes one completion the
way TRL's environment examples and RAGEN do it: the conversation after the first prompt -- the
agent's actions (trained, ``env_mask`` 1) interleaved with the environment's observation turns
(not trained, ``env_mask`` 0) -- and the episode's return is the reward of that completion. A group
is ``num_generations`` episodes from the same reset seed, so GRPO's group baseline compares
episodes that started in the same state.

The episodes are played by the same stepping loop as RICOL's rollouts and evaluations
(:func:`~ricol_trl.rollout.run_rollouts`): the agent acts by action-set scoring
(:class:`~ricol_trl.scoring.ActionScorer`, sampled at ``temperature``), as RICOL's policy does,
and the tokens of each chosen action and their log-probs
(:attr:`~ricol_trl.rollout.Decision.token_logprobs`) are what GRPO's importance ratio sees.
Unlike RICOL's prompts (:class:`~ricol_trl.prompts.WindowedPrompter`: the last ``history_window``
steps) the prompt keeps the whole episode (:class:`~ricol_trl.prompts.ConversationPrompter`,
:func:`~ricol_trl.prompts.build_conversation`), as multi-turn GRPO does; each live
conversation's KV cache is kept, so a turn costs its new tokens only.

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
from .prompts import ConversationPrompter, build_conversation
from .rollout import RolloutSettings, ScoringPolicy, run_rollouts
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
    """Play one episode per seed as one growing conversation, ``num_envs`` at a time.

    The rollout is :func:`~ricol_trl.rollout.run_rollouts` with a
    :class:`~ricol_trl.prompts.ConversationPrompter` (the prompt of every step is
    :func:`~ricol_trl.prompts.build_conversation` of the episode so far); this
    function lays each episode out as GRPO's one completion. The default scorer keeps each live
    conversation's KV cache (``prompt_cache_size=num_envs``) in buffers that grow in place
    (``conversation_cache="in_place"``), so a step runs only the tokens its last turn added (about
    70 on BabyAI: the observation turn and the action continuations) and copies nothing it holds;
    pass ``scorer`` to score otherwise.

    Cost: a step's forward runs its new tokens through every layer, with attention over the whole
    conversation so far, which grows with the episode.

    Returns per episode, in the order of ``seeds``: ``prompt_ids``, ``completion_ids``,
    ``env_mask`` (1 on action tokens), ``logprobs`` (of the sampled action tokens; 0 on
    observation tokens), ``episode_return``, ``success``, ``length``.
    """
    if num_envs < 1:
        raise ValueError(f"num_envs must be >= 1, got {num_envs}")
    scorer = scorer or ActionScorer(model, tokenizer, temperature=temperature, prompt_cache_size=num_envs)
    settings = RolloutSettings(greedy=greedy, max_episode_steps=max_episode_steps, keep_decisions=True, progress=False)
    rollout = run_rollouts(ScoringPolicy(scorer, generator=generator), env_id, len(seeds), num_envs=num_envs,
                           seeds=[int(s) for s in seeds], env_kwargs=env_kwargs, prompter=ConversationPrompter(),
                           settings=settings)
    by_episode: dict[str, list[dict]] = {}
    for row in rollout.rows:
        by_episode.setdefault(row["episode_id"], []).append(row)
    return [_one_completion(tokenizer, rows, rollout.decisions[episode]) for episode, rows in sorted(by_episode.items())]


def _one_completion(tokenizer, rows: list[dict], decisions: list) -> dict[str, Any]:
    """An episode's rows (step order) and decisions as GRPO's prompt and one completion: each
    action's tokens (trained), and between them the observation turn the chat template adds."""
    prompt_ids = encode_prompt(tokenizer, rows[0]["prompt"])
    completion, env_mask, logprobs = [], [], []
    for step, (row, decision) in enumerate(zip(rows, decisions)):
        if step:
            full = encode_prompt(tokenizer, row["prompt"])
            so_far = prompt_ids + completion
            if full[: len(so_far)] != so_far:
                raise RuntimeError("the chat template does not extend the conversation token by token; "
                                   "multi-turn GRPO needs a template that only appends")
            turn = full[len(so_far):]
            completion += turn
            env_mask += [0] * len(turn)
            logprobs += [0.0] * len(turn)
        completion += decision.token_ids
        env_mask += [1] * len(decision.token_ids)
        # a decision drawn uniformly past broken (NaN) scores has no token log-probabilities: NaN,
        # which TRL neutralises in its importance-sampling correction
        logprobs += decision.token_logprobs or [float("nan")] * len(decision.token_ids)
    return {"prompt_ids": prompt_ids, "completion_ids": completion, "env_mask": env_mask, "logprobs": logprobs,
            "episode_return": float(sum(row["reward"] for row in rows)), "success": bool(rows[-1]["episode_success"]),
            "length": len(rows)}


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
