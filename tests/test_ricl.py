import json

import datasets
import pytest
import torch

from ricol_trl.models import make_tiny_model
from ricol_trl.prompts import FEEDBACK_HEADER, WindowedPrompter, build_messages, split_messages, with_feedback
from ricol_trl.ricl import add_advantages, score_with_feedback, score_with_feedback_and_teacher
from ricol_trl.rollout import RolloutSettings, ScoringPolicy, collect_rollouts
from ricol_trl.scoring import ActionScorer

from precision_tolerance import RUN_PRECISION, assert_close, tolerance

pytestmark = pytest.mark.precision   # CI runs this file under fp32 and bf16


@pytest.fixture(scope="module")
def scored():
    model, tokenizer = make_tiny_model(seed=9)
    scorer = ActionScorer(model, tokenizer, batch_size=8, precision=RUN_PRECISION)   # CI runs both
    ds = collect_rollouts(ScoringPolicy(scorer, seed=1), "keydoor", num_episodes=2, num_envs=2,
                          prompter=WindowedPrompter(history_window=2),
                          settings=RolloutSettings(max_episode_steps=6, progress=False))
    # two samples per step; every third step has no feedback at all, some have one empty sample
    feedback = [["", ""] if i % 3 == 0 else ["go left to fetch the key", "" if i % 2 else "go right"] for i in range(len(ds))]
    ds = ds.add_column("feedback", feedback)
    out = score_with_feedback(ds, scorer, chunk_size=5, progress=False)
    return scorer, ds, out


def test_prompt_round_trip_and_insertion():
    history = [("obs a", "go left"), ("obs b", "go right")]
    plain = build_messages("INSTR", "obs c", history, history_window=2)
    assert split_messages(plain) == ("INSTR", "obs c", history)
    assert with_feedback(plain, None) == plain
    assert with_feedback(plain, "fb", "system") == build_messages("INSTR", "obs c", history, history_window=2, feedback="fb",
                                                                  feedback_position="system")
    with pytest.raises(ValueError, match="build_messages"):
        with_feedback([{"role": "user", "content": "hi"}], "fb")
    with pytest.raises(ValueError, match="already holds feedback"):
        with_feedback(build_messages("I", "o", feedback="already"), "fb")  # already holds feedback


def test_empty_feedback_gives_pi_prime_equal_pi(scored):
    _, ds, out = scored
    for i, row in enumerate(out):
        for sample, text in zip(row["logprobs_icl"], ds[i]["feedback"]):
            if not text:
                assert sample == row["logprobs_base"]
        for s, text in enumerate(ds[i]["feedback"]):
            if not text:
                assert all(v == 0.0 for v in row["token_delta"][s])
                assert all(v == 0.0 for v in row["token_log_z"][s])


def test_icl_scores_equal_direct_scoring(scored):
    scorer, ds, out = scored
    for i in (1, 2, 4):
        row = out[i]
        prompt = with_feedback(row["prompt"], ds[i]["feedback"][0])
        assert FEEDBACK_HEADER in prompt[-1]["content"]
        # one state alone vs in a chunk of five, packed vs naive: same precision, other batch shapes
        direct = scorer.score([prompt], row["actions"])
        assert_close(torch.tensor(row["logprobs_icl"][0]), direct.logprobs[0], fp32=1e-5)
        plain = ActionScorer(scorer.model, scorer.tokenizer, method="naive",
                             precision=scorer.precision).score([row["prompt"]], row["actions"])
        assert_close(torch.tensor(row["logprobs_base"]), plain.logprobs[0], fp32=1e-5)
        # the token deltas add up to the difference of the taken action's sequence log-probs
        k = row["action_index"]
        diff = direct.sequence_logprobs[0, k] - plain.sequence_logprobs[0, k]
        scale = plain.sequence_logprobs[0, k].abs().item()
        assert sum(row["token_delta"][0]) == pytest.approx(diff.item(), abs=tolerance(1e-4, scale=scale))
        assert all(z >= -1e-6 for z in row["token_log_z"][0])  # a KL is non-negative
        assert row["completion_ids"] == direct.completion_ids[0][k]


def test_ricl_advantages_columns(scored):
    _, ds, out = scored
    beta = 0.5
    adv = add_advantages(out, "ricl", beta=beta)
    for i, row in enumerate(adv):
        pi = torch.tensor(row["logprobs_base"]).exp()
        a = torch.tensor(row["advantages"])
        assert (pi * a).sum().item() == pytest.approx(0.0, abs=1e-5)
        assert row["advantage"] == pytest.approx(row["advantages"][row["action_index"]], abs=1e-7)
        if not any(ds[i]["feedback"]):
            assert all(abs(v) < 1e-6 for v in row["advantages"]) and abs(row["log_z"]) < 1e-6
        # per-token: beta * (delta + log_z), averaged over the two samples
        expected = beta * (torch.tensor(row["token_delta"]) + torch.tensor(row["token_log_z"])).mean(0)
        assert torch.allclose(torch.tensor(row["token_advantages"]), expected, atol=1e-6)
    # sample averaging: a step with one empty sample has half the advantage of that sample alone
    i = next(i for i in range(len(ds)) if ds[i]["feedback"][0] and not ds[i]["feedback"][1])
    row = adv[i]
    single = add_advantages(out.select([i]).map(lambda r: {"logprobs_icl": r["logprobs_icl"][:1]}), "ricl", beta=beta)[0]
    assert torch.allclose(torch.tensor(row["advantages"]), 0.5 * torch.tensor(single["advantages"]), atol=1e-6)


def test_baseline_estimators(scored):
    _, _, out = scored
    mc = add_advantages(out, "monte_carlo")
    returns = torch.tensor(out["return_to_go"])
    assert torch.allclose(torch.tensor(mc["advantage"]), returns - returns.mean(), atol=1e-6)
    rwr = add_advantages(out, "rwr", beta=2.0)   # RWR weighs by the return itself (its weight: ricol_trl.targets)
    assert rwr["advantage"] == pytest.approx(out["return_to_go"])
    with pytest.raises(ValueError, match="'expert' estimator has no advantage"):
        add_advantages(out, "expert")


def test_token_teacher_columns_and_vocabulary_teacher(scored):
    scorer, ds, out = scored
    adv = add_advantages(out, "ricl")
    for row in adv:   # log p'(y_i) = log p(y_i) + delta_i, averaged over the two samples
        expected = torch.tensor(row["token_logprobs_base"]) + torch.tensor(row["token_delta"]).mean(0)
        assert torch.allclose(torch.tensor(row["token_logprobs_icl"]), expected, atol=1e-6)
    again, teachers = score_with_feedback_and_teacher(ds, scorer, chunk_size=5, progress=False)
    assert again["logprobs_icl"] == out["logprobs_icl"] and len(teachers) == len(ds)
    for i in (0, 1, 2):
        row, feedback = again[i], ds[i]["feedback"]
        k = row["action_index"]
        per_sample = []
        for text in feedback:   # an empty sample is pi' = pi
            prompt = with_feedback(row["prompt"], text) if text else row["prompt"]
            logits = scorer.score([prompt], row["actions"], return_logits=True).token_logits[0][k]
            per_sample.append(torch.log_softmax(logits, dim=-1))
        expected = torch.log_softmax(torch.stack(per_sample).mean(0), dim=-1)   # normalised geometric mean
        assert teachers[i].dtype == torch.float16 and teachers[i].shape == expected.shape
        # the teacher is stored in float16 (1e-2 absolute on log-probs near -6); in bf16 its chunked
        # scoring and this one-state scoring round differently too
        assert torch.allclose(teachers[i].float(), expected, atol=tolerance(1e-2, scale=expected.abs().max()), rtol=1e-3)
    assert again["token_delta"] == out["token_delta"]   # the same scores, the teacher besides


def _state(pos, step):
    return json.dumps({"pos": pos, "step": step})


def test_gigpo_groups_by_environment_and_seed_and_keys_anchors_by_observation_or_state():
    # A and B share env "k" and seed 1; C has no seed and D another environment: groups of their own.
    # B's second state shows the same observation "o1" as the first states, at another position.
    rows = [("A", 0, "k", 1, "o1", _state(1, 0), 0.0), ("A", 1, "k", 1, "o2", _state(2, 1), 1.0),
            ("B", 0, "k", 1, "o1", _state(1, 0), 0.0), ("B", 1, "k", 1, "o1", _state(3, 1), 0.0),
            ("C", 0, "k", -1, "o1", _state(1, 0), 1.0), ("D", 0, "other", 1, "o1", _state(1, 0), 1.0)]
    columns = ("episode_id", "step", "env_id", "seed", "observation", "env_state", "reward")
    data = datasets.Dataset.from_dict({c: list(v) for c, v in zip(columns, zip(*rows))})
    common = dict(gigpo_gamma=1.0, gigpo_mode="mean_norm")
    # A_E: A +1/2, B -1/2, C and D 0. Observation anchors: "o1" of group (k, 1) holds returns 1, 0, 0
    by_observation = add_advantages(data, "gigpo", gigpo_anchor="observation", **common)
    assert by_observation["episode_advantage"] == pytest.approx([0.5, 0.5, -0.5, -0.5, 0.0, 0.0])
    assert by_observation["advantage"] == pytest.approx([0.5 + 2 / 3, 0.5, -0.5 - 1 / 3, -0.5 - 1 / 3, 0.0, 0.0])
    # state anchors (the step counter left out): position 1 holds returns 1, 0; positions 2 and 3 are alone
    by_state = add_advantages(data, "gigpo", gigpo_anchor="state", **common)
    assert by_state["step_advantage"] == pytest.approx([0.5, 0.0, -0.5, 0.0, 0.0, 0.0])
    assert by_state["advantage"] == pytest.approx([1.0, 0.5, -1.0, -0.5, 0.0, 0.0])
    with pytest.raises(ValueError, match="use gigpo_anchor='observation'"):
        add_advantages(data.map(lambda r: {"env_state": ""}), "gigpo", gigpo_anchor="state")
    with pytest.raises(ValueError, match="gigpo_anchor must be one of"):
        add_advantages(data, "gigpo", gigpo_anchor="prompt")


def test_errors(scored):
    scorer, ds, out = scored
    with pytest.raises(ValueError, match="feedback"):
        score_with_feedback(ds.remove_columns("feedback"), scorer, progress=False)
    with pytest.raises(ValueError, match="score_with_feedback first"):
        add_advantages(ds, "ricl")
    with pytest.raises(ValueError, match="estimator"):
        add_advantages(out, "ppo")
    with pytest.raises(ValueError, match="beta"):
        add_advantages(out, "ricl", beta=0)
