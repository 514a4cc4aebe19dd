"""ricol_trl.targets: scored rows -> the weights the update trains toward, against the equations."""

from __future__ import annotations

import math

import datasets
import pytest
import torch

from ricol_trl.advantages import ricl_target, rwr_weights, tilted_target, token_awr_weights
from ricol_trl.advantages import ESTIMATORS
from ricol_trl.targets import training_weights, zero_nonfinite


def words(action: str) -> int:   # a stand-in tokenizer: one token per word
    return len(action.split())


def weights(data, **kwargs):
    values = dict(alpha=0.3, beta=1.0, awr_clip=20.0, completion_length=words)
    values.update(kwargs)
    return training_weights(data, **values)


def normalised(row):
    return [float(v) - torch.logsumexp(torch.tensor(row), 0).item() for v in row]


def test_ricl_target_is_the_geometric_mixture_and_reference_the_tilt():
    base, icl = normalised([-1.0, -0.5, -2.0]), normalised([-0.2, -2.0, -2.5])
    data = datasets.Dataset.from_dict({"logprobs_base": [base], "logprobs_icl": [[icl]]})
    got = weights(data, estimator="ricl", loss_type="target")
    expected = ricl_target(torch.tensor([base]), torch.tensor([icl])[:, None, :], 0.3, renormalise=True)
    assert torch.allclose(torch.tensor(got), expected, atol=1e-6) and sum(got[0]) == pytest.approx(1.0)
    # icl_scorer="reference": pi_k tilted by the critic's advantages
    data = data.add_column("logprobs_policy", [normalised([-1.0, -1.0, -1.0])]).add_column("advantages", [[0.5, -0.2, 0.0]])
    got = weights(data, estimator="ricl", loss_type="target", alpha=1.0, beta=2.0)
    expected = tilted_target(torch.tensor(data["logprobs_policy"]), torch.tensor([[0.5, -0.2, 0.0]]), 1.0, 2.0)
    assert torch.allclose(torch.tensor(got), expected, atol=1e-6)


def test_expert_target_is_uniform_over_the_optimal_actions():
    data = datasets.Dataset.from_dict({"actions": [["a", "b", "c"], ["a", "b"]], "optimal_actions": [["a", "c"], ["b"]]})
    assert weights(data, estimator="expert", loss_type="target") == [[0.5, 0.0, 0.5], [0.0, 1.0]]


def test_labels_target_is_uniform_over_the_recommended_actions_as_given():
    # one entry per feedback sample; "" = that sample named no action; the state's true optimal
    # actions play no part (a wrong label is distilled as it is)
    data = datasets.Dataset.from_dict({"actions": [["a", "b", "c"], ["a", "b"], ["a", "b"]],
                                       "feedback_action": [["c"], ["a", "b"], [""]],
                                       "optimal_actions": [["a"], ["a"], ["a"]]})
    assert weights(data, estimator="labels", loss_type="target") == [[0.0, 0.0, 1.0], [0.5, 0.5], [0.0, 0.0]]


def test_token_weights_of_the_baselines_and_of_rwr():
    data = datasets.Dataset.from_dict({"actions": [["go forward", "toggle"]] * 3, "action_index": [0, 1, -1],
                                       "advantage": [1.0, -1.0, 0.0], "return_to_go": [0.9, 0.0, 0.5]})
    got = weights(data, estimator="monte_carlo", loss_type="token_awr")
    table, mask = torch.zeros(3, 2), torch.zeros(3, 2, dtype=torch.bool)
    table[0, :2], table[1, :1] = 1.0, -1.0
    mask[0, :2], mask[1, :1] = True, True
    expected = token_awr_weights(table, 0.3, 1.0, mask=mask, clip=20.0)
    assert torch.allclose(torch.tensor(got[0]), expected[0, :2]) and torch.allclose(torch.tensor(got[1]), expected[1, :1])
    assert got[2] == []   # the answer named no action: no tokens to weight
    # RWR: exp(G / beta) normalised to mean 1 over the rows, on every token of the row, clipped
    got = weights(data, estimator="rwr", loss_type="token_awr", beta=0.5, awr_clip=1.5)
    per_row = rwr_weights([0.9, 0.0, 0.5], beta=0.5).clamp(max=1.5)
    assert got[0] == pytest.approx([float(per_row[0])] * 2) and got[1] == pytest.approx([float(per_row[1])])
    assert max(got[0]) == pytest.approx(1.5)   # exp(1.8) / mean is above the clip
    assert weights(data, estimator="rwr", loss_type="self_distill") == [[1.0, 1.0], [1.0], []]


def test_bad_combinations_are_refused():
    data = datasets.Dataset.from_dict({"actions": [["a"]], "action_index": [0], "advantage": [0.0]})
    with pytest.raises(ValueError, match="estimator must be one of"):
        weights(data, estimator="ppo", loss_type="target")
    with pytest.raises(ValueError, match="does not give"):
        weights(data, estimator="monte_carlo", loss_type="target")
    assert ESTIMATORS == ("ricl", "expert", "labels", "monte_carlo", "rwr", "gigpo")


def test_non_finite_rows_get_exact_zeros():
    out, broken = zero_nonfinite([[0.5, 0.5], [math.nan, 1.0], [1.0], [0.2, 0.8]], [False, False, True, False])
    assert out == [[0.5, 0.5], [0.0, 0.0], [0.0], [0.2, 0.8]] and broken == 2


def test_base_anchor_reads_the_reference_critics_base_scores_and_refuses_the_policy_critic():
    base, policy = normalised([-1.0, -0.5, -2.0]), normalised([-0.3, -3.0, -1.0])
    data = datasets.Dataset.from_dict({"logprobs_base": [base], "logprobs_policy": [policy],
                                       "advantages": [[0.5, -0.2, 0.0]]})
    got = weights(data, estimator="ricl", loss_type="target", alpha=1.0, base_anchor=0.5)
    expected = tilted_target(torch.tensor([policy]), torch.tensor([[0.5, -0.2, 0.0]]), 1.0,
                             logp_base=torch.tensor([base]), base_anchor=0.5)
    assert torch.allclose(torch.tensor(got), expected, atol=1e-6)
    assert not torch.allclose(torch.tensor(got), torch.tensor(weights(data, estimator="ricl", loss_type="target", alpha=1.0)))
    policy_critic = datasets.Dataset.from_dict({"logprobs_base": [base], "logprobs_icl": [[policy]]})
    with pytest.raises(ValueError, match="icl_scorer='reference'"):
        weights(policy_critic, estimator="ricl", loss_type="target", base_anchor=0.5)
