import pytest
import torch

from ricol_trl.models import make_tiny_model
from ricol_trl.prompts import FEEDBACK_HEADER, build_messages, split_messages, with_feedback
from ricol_trl.ricl import add_advantages, score_with_feedback
from ricol_trl.rollout import ScoringPolicy, collect_rollouts
from ricol_trl.scoring import ActionScorer


@pytest.fixture(scope="module")
def scored():
    model, tokenizer = make_tiny_model(seed=9)
    scorer = ActionScorer(model, tokenizer, batch_size=8)
    ds = collect_rollouts(ScoringPolicy(scorer, seed=1), "keydoor", num_episodes=2, num_envs=2, progress=False,
                          max_episode_steps=6)
    # two samples per step; every third step has no feedback at all, some have one empty sample
    feedback = [["", ""] if i % 3 == 0 else ["go left to fetch the key", "" if i % 2 else "go right"] for i in range(len(ds))]
    ds = ds.add_column("feedback", feedback)
    out = score_with_feedback(ds, scorer, chunk_size=5, progress=False)
    return scorer, ds, out


def test_prompt_round_trip_and_insertion():
    history = [("obs a", "go left"), ("obs b", "go right")]
    plain = build_messages("INSTR", "obs c", history)
    assert split_messages(plain) == ("INSTR", "obs c", history)
    assert with_feedback(plain, None) == plain
    assert with_feedback(plain, "fb", "system") == build_messages("INSTR", "obs c", history, feedback="fb", feedback_position="system")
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
        direct = scorer.score([prompt], row["actions"])
        assert torch.allclose(torch.tensor(row["logprobs_icl"][0]), direct.logprobs[0], atol=1e-5)
        plain = ActionScorer(scorer.model, scorer.tokenizer, method="naive").score([row["prompt"]], row["actions"])
        assert torch.allclose(torch.tensor(row["logprobs_base"]), plain.logprobs[0], atol=1e-5)
        # the token deltas add up to the difference of the taken action's sequence log-probs
        k = row["action_index"]
        diff = direct.sequence_logprobs[0, k] - plain.sequence_logprobs[0, k]
        assert sum(row["token_delta"][0]) == pytest.approx(diff.item(), abs=1e-4)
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
    rwr = add_advantages(out, "rwr", beta=2.0)
    assert sum(rwr["advantage"]) / len(rwr) == pytest.approx(1.0, abs=1e-5)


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
