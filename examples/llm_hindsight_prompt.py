"""Show the LLM reflector's hindsight prompt for a real BabyAI goto episode and what it costs.

    python examples/llm_hindsight_prompt.py                 # the prompt of a 5-step episode, then the cost table
    python examples/llm_hindsight_prompt.py --episodes 50   # more episodes per row of the table

It plays uniform-random episodes of ``babyai/goto`` (reset seeds from ``--seed`` on), renders
``HINDSIGHT_TEMPLATE``'s prompt for each (``mode="per_episode"``: one request per episode, and for
comparison ``mode="per_step"``: one request per step, each showing the steps from there to the
end) and counts its tokens with the default model's tokenizer (SmolLM2-135M-Instruct, its chat
template applied). The answer is counted as the ``Step k: <action>`` lines a model following the
prompt writes, with the trajectory reflector's labels as the actions. Nothing is trained and
nothing is sent anywhere.
"""

from __future__ import annotations

import argparse
import statistics

from ricol_trl.models import load_default_model
from ricol_trl.reflectors import HINDSIGHT_TEMPLATE, BabyAITrajectoryReflector, hindsight_views
from ricol_trl.rollout import RandomPolicy, RolloutSettings, collect_rollouts
from ricol_trl.trajectories import episodes


def play(num_episodes: int, max_steps: int, seed: int) -> list[list[dict]]:
    """``num_episodes`` uniform-random goto episodes of at most ``max_steps`` steps."""
    # the reflector reads the observations and actions, not the policy's prompt: the default prompter does
    ds = collect_rollouts(RandomPolicy(seed), "babyai/goto", num_episodes=num_episodes, num_envs=1, seed=seed,
                          settings=RolloutSettings(max_episode_steps=max_steps, progress=False))
    return [ds.select(rows).to_list() for rows in episodes(ds).values()]


def count(tokenizer, messages: list[dict[str, str]]) -> int:
    """Tokens of a chat prompt, as the model would read it (generation prompt included)."""
    return len(tokenizer.apply_chat_template(messages, tokenize=True, add_generation_prompt=True, return_dict=True)
               ["input_ids"])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=20, help="episodes per row of the table")
    parser.add_argument("--seed", type=int, default=0, help="the first reset seed (and the random policy's seed)")
    args = parser.parse_args()
    _, tokenizer = load_default_model(device="cpu")
    labeller = BabyAITrajectoryReflector()

    shown = play(1, 5, args.seed)[0]
    system, user = HINDSIGHT_TEMPLATE.episode_messages(hindsight_views([shown])[0][0])
    print("System:\n\n" + system["content"] + "\n\nUser:\n\n" + user["content"] + "\n")

    print("| episodes capped at | episodes | mean steps | per_episode: prompt tokens | answer tokens "
          "| per_step: prompt tokens (sum over the steps) |")
    print("|---|---|---|---|---|---|")
    for cap in (5, 20, 64):
        eps = play(args.episodes, cap, args.seed)
        views = hindsight_views(eps)
        labels = labeller.reflect(eps)
        prompt = [count(tokenizer, HINDSIGHT_TEMPLATE.episode_messages(v[0])) for v in views]
        answer = [len(tokenizer("\n".join(f"Step {t}: {r.recommended_action or 'unknown'}" for t, r in enumerate(ls)),
                                add_special_tokens=False)["input_ids"]) for ls in labels]
        per_step = [sum(count(tokenizer, HINDSIGHT_TEMPLATE.messages(view)) for view in v) for v in views]
        steps = statistics.mean(len(e) for e in eps)
        print(f"| {cap} | {len(eps)} | {steps:.1f} | {statistics.mean(prompt):,.0f} | {statistics.mean(answer):,.0f} "
              f"| {statistics.mean(per_step):,.0f} |")


if __name__ == "__main__":
    main()
