"""ricol_trl.iteration.build_iteration: rollouts in, training rows out, for each estimator and critic."""

from __future__ import annotations

import pytest
import torch
from peft import get_peft_model

from ricol_trl.iteration import ESTIMATION, FEEDBACK_COLUMN, SCORING, Iteration, Scorers, build_iteration
from ricol_trl.models import make_tiny_model
from ricol_trl.reflectors import BabyAIHindsightReflector, NoisyReflector, make_reflector
from ricol_trl.prompts import WindowedPrompter
from ricol_trl.rollout import RolloutSettings, ScoringPolicy, collect_rollouts
from ricol_trl.scoring import ActionScorer
from ricol_trl.advantages import ESTIMATORS

from test_trainer import config, lora


@pytest.fixture(scope="module")
def played():
    """A LoRA policy (adapter non-zero, so pi_k is not the base), its scorer and 2 episodes it played."""
    model, tokenizer = make_tiny_model(seed=3)
    model = get_peft_model(model, lora())
    with torch.no_grad():
        for name, p in model.named_parameters():
            if "lora_B" in name:
                p.normal_(0.0, 0.05)
    scorer = ActionScorer(model, tokenizer)
    rows = collect_rollouts(ScoringPolicy(scorer, seed=0), "babyai/goto", num_episodes=2, num_envs=2, seed=7,
                            prompter=WindowedPrompter(history_window=2),
                            settings=RolloutSettings(max_episode_steps=4, progress=False))
    return scorer, rows


def build(tmp_path, played, reflector=None, icl_scorer="policy", **overrides) -> Iteration:
    scorer, rows = played
    args = config(tmp_path, **overrides)
    return build_iteration(rows, args, reflector=reflector, scorers=Scorers(scorer, scorer, icl_scorer),
                           counts={"env_failures": 0}, iteration=0)


def test_every_estimator_has_an_estimation_step():
    assert set(ESTIMATION) == set(ESTIMATORS)
    assert set(SCORING) == {("ricl", "reference"), ("ricl", "policy")}
    assert set(FEEDBACK_COLUMN) == {"ricl", "expert", "labels"}


def test_ricl_with_the_reference_critic_tilts_pi_k(tmp_path, played):
    scorer, rows = played
    built = build(tmp_path, played, BabyAIHindsightReflector(style="action"), icl_scorer="reference")
    data = built.rows
    assert built.teacher is None and built.counts == {"env_failures": 0, "nonfinite_rows": 0}
    assert set(built.times) == {"time/reflect", "time/score"}
    assert data["logprobs_policy"] == [row[: len(a)] for row, a in zip(rows["action_logprobs"], rows["actions"])]
    with scorer.reference():   # the critic's log pi is the base model's, not pi_k's
        base = scorer.score(data["prompt"], data["actions"]).logprobs
    assert torch.allclose(torch.tensor(data["logprobs_base"][0]), base[0, : len(data["actions"][0])], atol=1e-5)
    assert not torch.allclose(torch.tensor(data["logprobs_base"][0]), torch.tensor(data["logprobs_policy"][0]), atol=1e-4)
    for weights in data["train_weights"]:   # pi* over the action set
        assert sum(weights) == pytest.approx(1.0, abs=1e-5)


def test_ricl_with_the_policy_critic_reuses_the_rollouts_log_pi(tmp_path, played):
    scorer, rows = played
    data = build(tmp_path, played, BabyAIHindsightReflector(style="action")).rows
    assert "logprobs_policy" not in data.column_names
    assert data["logprobs_base"][0] == pytest.approx(rows["action_logprobs"][0][: len(rows["actions"][0])])
    assert len(data["logprobs_icl"][0]) == 1   # one feedback sample


def test_self_distillation_returns_its_vocabulary_teacher(tmp_path, played):
    built = build(tmp_path, played, BabyAIHindsightReflector(style="action"), loss_type="self_distill",
                  distillation_mode="full_logits")
    assert built.teacher is not None and len(built.teacher) == len(built.rows)
    assert built.teacher[0].shape[-1] == played[0].model.config.vocab_size


def test_the_baselines_read_no_reflector(tmp_path, played):
    data = build(tmp_path, played, None, advantage_estimator="monte_carlo", loss_type="token_awr").rows
    assert "feedback" not in data.column_names and "advantage" in data.column_names
    taken = [played[0].completion_ids(actions[i]) for actions, i in zip(data["actions"], data["action_index"])]
    assert [len(w) for w in data["train_weights"]] == [len(t) for t in taken]   # one weight per token


def test_labels_distil_the_noisy_label_and_check_there_is_one(tmp_path, played):
    noisy = NoisyReflector(make_reflector("trajectory", "babyai/goto"), accuracy=0.0, seed=1)
    data = build(tmp_path, played, noisy, advantage_estimator="labels", loss_type="target").rows
    for labels, actions, weights in zip(data["feedback_action"], data["actions"], data["train_weights"]):
        assert weights == [1.0 if labels[0] and a == labels[0] else 0.0 for a in actions]
    with pytest.raises(ValueError, match="names actions"):   # a reflector that never names an action
        build(tmp_path / "none", played, _Silent(), advantage_estimator="labels", loss_type="target")


class _Silent(BabyAIHindsightReflector):
    """Feedback text but no recommended action."""

    def reflect_views(self, views, sample=0):
        return [type(r)(feedback=r.feedback) for r in super().reflect_views(views, sample)]
