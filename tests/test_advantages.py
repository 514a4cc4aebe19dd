"""Tests of ricol_trl.advantages against hand-computed cases and the identities of docs/method.md
(sections 4-7)."""

import math

import numpy as np
import pytest
import torch

from ricol_trl.advantages import (
    gigpo_advantages,
    monte_carlo_advantages,
    ricl_advantages,
    ricl_target,
    rwr_weights,
    token_awr_weights,
    token_ricl_advantages,
)
from ricol_trl.experts.keydoor import enumerate_states, exact_advantages, exact_values, uniform_policy

NEG_INF = -math.inf


def log(x):
    return torch.tensor(x, dtype=torch.float64).log()


def random_logprobs(*shape, seed=0, scale=3.0):
    generator = torch.Generator().manual_seed(seed)
    return torch.log_softmax(scale * torch.randn(*shape, generator=generator, dtype=torch.float64), dim=-1)


# ----------------------------------------------------------------------------------------------
# ricl_advantages
# ----------------------------------------------------------------------------------------------


def test_ricl_hand_case_k2():
    # pi = [0.5, 0.5], pi' = [0.8, 0.2]
    # rho   = [log 1.6, log 0.4] = [0.470004, -0.916291]
    # log Z = -(0.5 * 0.470004 + 0.5 * -0.916291) = 0.223144   (= -0.5 log 0.64 = -log 0.8)
    # A     = rho + log Z = [log 1.6 - log 0.8, log 0.4 - log 0.8] = [log 2, -log 2]
    A, log_z = ricl_advantages(log([[0.5, 0.5]]), log([[0.8, 0.2]]))
    assert log_z.shape == (1,) and A.shape == (1, 2)
    assert log_z.item() == pytest.approx(-math.log(0.8), abs=1e-12)
    assert A[0].tolist() == pytest.approx([math.log(2.0), -math.log(2.0)], abs=1e-12)
    # the closed form pi' = pi exp(A / beta) / Z: 0.5 * 2 / 1.25 = 0.8, 0.5 * 0.5 / 1.25 = 0.2
    z = math.exp(log_z.item())
    assert (0.5 * torch.exp(A[0]) / z).tolist() == pytest.approx([0.8, 0.2], abs=1e-12)


def test_ricl_hand_case_k3_nonuniform():
    # pi = [0.5, 0.25, 0.25], pi' = [0.25, 0.5, 0.25]
    # rho   = [log 0.5, log 2, 0] = [-0.693147, 0.693147, 0]
    # log Z = -(0.5 * -log 2 + 0.25 * log 2 + 0) = 0.25 log 2 = 0.173287
    # A     = [-0.75 log 2, 1.25 log 2, 0.25 log 2];  check: 0.5*-0.75 + 0.25*1.25 + 0.25*0.25 = 0
    A, log_z = ricl_advantages(log([[0.5, 0.25, 0.25]]), log([[0.25, 0.5, 0.25]]))
    l2 = math.log(2.0)
    assert log_z.item() == pytest.approx(0.25 * l2, abs=1e-12)
    assert A[0].tolist() == pytest.approx([-0.75 * l2, 1.25 * l2, 0.25 * l2], abs=1e-12)


def test_ricl_identical_policies_give_zero():
    logp = random_logprobs(4, 5)
    A, log_z = ricl_advantages(logp, logp)
    assert torch.allclose(A, torch.zeros_like(A)) and torch.allclose(log_z, torch.zeros_like(log_z))


def test_ricl_zero_mean_and_kl_on_random_inputs():
    logp, logq = random_logprobs(64, 6, seed=1), random_logprobs(64, 6, seed=2)
    A, log_z = ricl_advantages(logp, logq)
    pi = logp.exp()
    assert torch.allclose((pi * A).sum(-1), torch.zeros(64, dtype=torch.float64), atol=1e-10)
    kl = (pi * (logp - logq)).sum(-1)
    assert torch.allclose(log_z, kl, atol=1e-12) and (log_z >= 0).all()
    # the closed form pi' = pi exp(A) / Z holds exactly
    assert torch.allclose(pi * A.exp() / log_z.exp().unsqueeze(-1), logq.exp(), atol=1e-10)


def test_ricl_float32_and_slightly_unnormalised_rows():
    # scorers renormalise in low precision: rows off by < 1e-3 are accepted and renormalised
    logp = (torch.tensor([[0.5, 0.5]]) * (1 + 5e-4)).log()
    logq = torch.tensor([[0.8, 0.2]]).log()
    A, log_z = ricl_advantages(logp, logq)
    assert A.dtype == torch.float32
    assert A[0].tolist() == pytest.approx([math.log(2.0), -math.log(2.0)], abs=1e-6)


def test_ricl_beta_scaling():
    logp, logq = random_logprobs(8, 4, seed=3), random_logprobs(8, 4, seed=4)
    A1, z1 = ricl_advantages(logp, logq, beta=1.0)
    A3, z3 = ricl_advantages(logp, logq, beta=3.0)
    assert torch.allclose(A3, 3.0 * A1) and torch.allclose(z3, z1)  # log Z is the KL: no beta


def test_ricl_sample_averaging():
    # pi = [0.5, 0.5]; sample 1 pi' = [0.8, 0.2] -> A = [log 2, -log 2];
    # sample 2 pi' = [0.5, 0.5] -> A = [0, 0]; mean A = [log 2 / 2, -log 2 / 2]
    base = log([[0.5, 0.5]])
    icl = torch.stack([log([[0.8, 0.2]]), log([[0.5, 0.5]])])  # [S=2, N=1, K=2]
    A, log_z = ricl_advantages(base, icl)
    assert A.shape == (1, 2) and log_z.shape == (1,)
    assert A[0].tolist() == pytest.approx([math.log(2) / 2, -math.log(2) / 2], abs=1e-12)
    assert log_z.item() == pytest.approx(-math.log(0.8) / 2, abs=1e-12)
    # equals the mean of the per-sample calls; average_samples=False keeps the axis
    logp, logq = random_logprobs(5, 3, seed=5), random_logprobs(4, 5, 3, seed=6)
    per_sample = torch.stack([ricl_advantages(logp, logq[s])[0] for s in range(4)])
    A, _ = ricl_advantages(logp, logq)
    assert torch.allclose(A, per_sample.mean(0))
    A_all, z_all = ricl_advantages(logp, logq, average_samples=False)
    assert A_all.shape == (4, 5, 3) and z_all.shape == (4, 5) and torch.allclose(A_all, per_sample)
    # base given per sample ([S, N, K], repeated) gives the same
    A_rep, _ = ricl_advantages(logp.expand(4, 5, 3), logq)
    assert torch.allclose(A_rep, A)
    # zero mean survives averaging (same pi for all samples)
    assert torch.allclose((logp.exp() * A).sum(-1), torch.zeros(5, dtype=torch.float64), atol=1e-10)


def test_ricl_padding():
    # state 0 has 2 actions (third padded), state 1 has 3. State 0 is the K=2 hand case.
    base = log([[0.5, 0.5, 0.0], [0.2, 0.3, 0.5]])
    icl = log([[0.8, 0.2, 0.0], [0.3, 0.3, 0.4]])
    A, log_z = ricl_advantages(base, icl)
    assert torch.isfinite(A).all() and torch.isfinite(log_z).all()
    assert A[0, 2].item() == 0.0
    assert A[0, :2].tolist() == pytest.approx([math.log(2), -math.log(2)], abs=1e-12)
    # the padded row matches the unpadded computation
    A1, z1 = ricl_advantages(base[1:], icl[1:])
    assert torch.allclose(A[1], A1[0]) and torch.allclose(log_z[1], z1[0])
    assert torch.allclose((base.exp() * A).sum(-1), torch.zeros(2, dtype=torch.float64), atol=1e-12)
    # padding with samples
    A_s, _ = ricl_advantages(base, torch.stack([icl, icl]))
    assert torch.allclose(A_s, A)


def test_ricl_exact_keydoor_recovery():
    # If pi' is the exact KL-regularised improvement pi exp(A_exact / beta) / Z, RICL returns A_exact.
    values = exact_values(uniform_policy(length=5), length=5)
    states = enumerate_states(length=5, start="middle")
    exact = exact_advantages(values, states)  # [N, 2]
    pi = torch.tensor(np.array([values.policy[s["t"], s["pos"], int(s["has_key"])] for s in states]))
    beta = 0.5
    logq = torch.log_softmax(pi.log() + exact / beta, dim=-1)
    A, _ = ricl_advantages(pi.log(), logq, beta=beta)
    assert torch.allclose(A, exact, atol=1e-10)


# ----------------------------------------------------------------------------------------------
# ricl_target
# ----------------------------------------------------------------------------------------------


def test_target_hand_case():
    # pi = [0.5, 0.5], pi' = [0.8, 0.2], alpha = 0.5:
    # sqrt(0.5 * 0.8) = sqrt(0.4), sqrt(0.5 * 0.2) = sqrt(0.1); ratio sqrt(4) = 2 -> [2/3, 1/3]
    target = ricl_target(log([[0.5, 0.5]]), log([[0.8, 0.2]]), alpha=0.5)
    assert target[0].tolist() == pytest.approx([2 / 3, 1 / 3], abs=1e-12)
    # same via the tilt: pi exp(alpha A) = 0.5 * [2^0.5, 2^-0.5] -> normalised [2/3, 1/3]


def test_target_endpoints():
    logp, logq = random_logprobs(6, 4, seed=7), random_logprobs(6, 4, seed=8)
    assert torch.allclose(ricl_target(logp, logq, 0.0), logp.exp(), atol=1e-12)
    assert torch.allclose(ricl_target(logp, logq, 1.0), logq.exp(), atol=1e-12)
    assert torch.allclose(ricl_target(logp, logq, 0, return_log=True), logp, atol=1e-12)


@pytest.mark.parametrize("alpha", [0.0, 0.1, 0.5, 0.9, 1.0])
@pytest.mark.parametrize("beta", [0.3, 1.0, 4.0])
def test_target_equals_exp_tilt(alpha, beta):
    logp, logq = random_logprobs(16, 5, seed=9), random_logprobs(16, 5, seed=10)
    A, _ = ricl_advantages(logp, logq, beta=beta)
    tilt = logp.exp() * torch.exp(alpha * A / beta)
    tilt = tilt / tilt.sum(-1, keepdim=True)  # / Z_alpha
    target = ricl_target(logp, logq, alpha)
    assert torch.allclose(target, tilt, atol=1e-10)
    assert torch.allclose(target.sum(-1), torch.ones(16, dtype=torch.float64))


def test_target_padding_and_samples():
    base = log([[0.5, 0.5, 0.0], [0.2, 0.3, 0.5]])
    icl = log([[0.8, 0.2, 0.0], [0.3, 0.3, 0.4]])
    for alpha in (0.0, 0.5, 1.0):
        target = ricl_target(base, icl, alpha)
        assert target[0, 2].item() == 0.0 and torch.isfinite(target).all()
        assert torch.allclose(target.sum(-1), torch.ones(2, dtype=torch.float64))
    assert ricl_target(base, icl, 0.5)[0, :2].tolist() == pytest.approx([2 / 3, 1 / 3], abs=1e-12)
    # samples: the target is the tilt by the sample-averaged advantage
    logp, logq = random_logprobs(5, 3, seed=11), random_logprobs(3, 5, 3, seed=12)
    A, _ = ricl_advantages(logp, logq)
    tilt = torch.softmax(logp + 0.7 * A, dim=-1)
    assert torch.allclose(ricl_target(logp, logq, 0.7), tilt, atol=1e-10)


# ----------------------------------------------------------------------------------------------
# Per token
# ----------------------------------------------------------------------------------------------


def _token_case(B=2, T=4, V=7, seed=13):
    generator = torch.Generator().manual_seed(seed)
    lb = torch.randn(B, T, V, generator=generator, dtype=torch.float64) * 2
    li = torch.randn(B, T, V, generator=generator, dtype=torch.float64) * 2
    tokens = torch.randint(0, V, (B, T), generator=generator)
    return lb, li, tokens


def test_token_kl_brute_force_and_delta():
    lb, li, tokens = _token_case()
    A, delta, log_z = token_ricl_advantages(lb, li, tokens, beta=2.0)
    B, T, V = lb.shape
    for b in range(B):
        for t in range(T):
            p = torch.softmax(lb[b, t], -1)
            q = torch.softmax(li[b, t], -1)
            kl = sum(p[v] * math.log(p[v] / q[v]) for v in range(V))  # brute force over the vocabulary
            assert log_z[b, t].item() == pytest.approx(float(kl), abs=1e-10)
            y = tokens[b, t]
            d = torch.log_softmax(li[b, t], -1)[y] - torch.log_softmax(lb[b, t], -1)[y]
            assert delta[b, t].item() == pytest.approx(d.item(), abs=1e-12)
            assert A[b, t].item() == pytest.approx(2.0 * (d.item() + float(kl)), abs=1e-10)


def test_token_hand_case_and_zero_mean():
    # V = 2, p = [0.5, 0.5] (logits 0, 0), p' = [0.8, 0.2] (logits log 0.8, log 0.2), token 0:
    # delta = log 0.8 - log 0.5 = log 1.6; log Z = KL = 0.5 log(0.5/0.8) + 0.5 log(0.5/0.2) = -log 0.8
    # A = log 1.6 - log 0.8 = log 2 (the action-set hand case, one token)
    lb = torch.zeros(1, 2, dtype=torch.float64)
    li = log([[0.8, 0.2]])
    A, delta, log_z = token_ricl_advantages(lb, li, torch.tensor([0]))  # [T, V] input
    assert A.shape == (1,)
    assert delta.item() == pytest.approx(math.log(1.6), abs=1e-12)
    assert log_z.item() == pytest.approx(-math.log(0.8), abs=1e-12)
    assert A.item() == pytest.approx(math.log(2), abs=1e-12)
    # E_{y ~ p}[A] = 0 at every position: average over all possible tokens weighted by p
    lb, li, _ = _token_case(B=1, T=3, V=5)
    p = torch.softmax(lb, -1)
    expected = torch.zeros(1, 3, dtype=torch.float64)
    for v in range(5):
        A_v, _, _ = token_ricl_advantages(lb, li, torch.full((1, 3), v))
        expected += p[..., v] * A_v
    assert torch.allclose(expected, torch.zeros_like(expected), atol=1e-10)


def test_token_masking():
    lb, li, tokens = _token_case()
    mask = torch.tensor([[1, 1, 1, 0], [1, 1, 0, 0]], dtype=torch.bool)
    full = token_ricl_advantages(lb, li, tokens)
    # masked positions may hold garbage: ignore index, NaN logits
    tokens_padded = tokens.masked_fill(~mask, -100)
    lb_bad = lb.clone()
    lb_bad[1, 3] = math.nan
    masked = token_ricl_advantages(lb_bad, li, tokens_padded, mask=mask.int())
    for out_full, out_masked in zip(full, masked):
        assert torch.equal(out_masked[~mask], torch.zeros(3, dtype=torch.float64))
        assert torch.allclose(out_masked[mask], out_full[mask])


def test_token_neg_inf_vocab_entries():
    # a vocabulary entry banned in both models adds nothing to the KL
    lb = torch.tensor([[0.0, 0.0, NEG_INF]], dtype=torch.float64)
    li = torch.tensor([[math.log(0.8), math.log(0.2), NEG_INF]], dtype=torch.float64)
    A, _, log_z = token_ricl_advantages(lb, li, torch.tensor([0]))
    assert log_z.item() == pytest.approx(-math.log(0.8)) and A.item() == pytest.approx(math.log(2))
    # banned only in p' while p gives it mass: infinite KL -> error
    li2 = torch.tensor([[0.0, NEG_INF, 0.0]], dtype=torch.float64)
    with pytest.raises(ValueError, match="infinite KL"):
        token_ricl_advantages(torch.zeros(1, 3), li2, torch.tensor([0]))


def test_token_awr_weights_normalise_then_clip():
    # alpha = 1, beta = 1, A = [log 1, log 2, log 3, log 6] -> exp = [1, 2, 3, 6], mean 3
    # normalised: [1/3, 2/3, 1, 2]; clip max 1.5 -> [1/3, 2/3, 1, 1.5]
    A = torch.tensor([[0.0, math.log(2), math.log(3), math.log(6)]], dtype=torch.float64)
    w = token_awr_weights(A, alpha=1.0, beta=1.0, clip=None)
    assert w[0].tolist() == pytest.approx([1 / 3, 2 / 3, 1, 2], abs=1e-12)
    assert w.mean().item() == pytest.approx(1.0)
    w = token_awr_weights(A, alpha=1.0, beta=1.0, clip=1.5)
    assert w[0].tolist() == pytest.approx([1 / 3, 2 / 3, 1, 1.5], abs=1e-12)
    w = token_awr_weights(A, alpha=1.0, beta=1.0, clip=(0.5, 1.5))
    assert w[0].tolist() == pytest.approx([0.5, 2 / 3, 1, 1.5], abs=1e-12)
    # raw (no normalisation): exp(alpha A / beta); alpha = 0.5, beta = 0.5 -> exp(A)
    w = token_awr_weights(A, alpha=0.5, beta=0.5, clip=None, normalise=False)
    assert w[0].tolist() == pytest.approx([1, 2, 3, 6], abs=1e-12)
    # alpha = 0: plain NLL weights 1
    assert torch.allclose(token_awr_weights(A, alpha=0.0), torch.ones_like(A))


def test_token_awr_weights_mask_and_large_advantages():
    # mask the last token: mean over [1, 2, 3] = 2 -> [0.5, 1, 1.5, 0]
    A = torch.tensor([[0.0, math.log(2), math.log(3), 100.0]], dtype=torch.float64)
    mask = torch.tensor([[True, True, True, False]])
    w = token_awr_weights(A, alpha=1.0, mask=mask, clip=None)
    assert w[0].tolist() == pytest.approx([0.5, 1, 1.5, 0], abs=1e-12)
    # huge advantages do not overflow: z = [1e5, 0, -1e5], the mean is dominated by the first
    # token, so the normalised weights are [3, 0, 0] (a weight is at most the token count) ...
    big = torch.tensor([[1000.0, 0.0, -1000.0]])
    assert token_awr_weights(big, alpha=1.0, beta=0.01, clip=None)[0].tolist() == pytest.approx([3.0, 0.0, 0.0])
    # ... and the clip bounds them
    w = token_awr_weights(big, alpha=1.0, beta=0.01, clip=2.0)
    assert w[0].tolist() == pytest.approx([2.0, 0.0, 0.0])
    with pytest.raises(ValueError, match="overflow"):
        token_awr_weights(big, alpha=1.0, beta=0.01, clip=None, normalise=False)
    # the raw weights with the default clip (max 20) stay finite
    assert token_awr_weights(big, alpha=1.0, beta=0.01, normalise=False)[0].tolist() == pytest.approx([20.0, 1.0, 0.0])


# ----------------------------------------------------------------------------------------------
# Baselines
# ----------------------------------------------------------------------------------------------


def test_monte_carlo_batch_and_none():
    # returns [1, 0, 0.5, 0.5], batch mean 0.5 -> [0.5, -0.5, 0, 0]
    G = [1.0, 0.0, 0.5, 0.5]
    assert monte_carlo_advantages(G).tolist() == pytest.approx([0.5, -0.5, 0.0, 0.0])
    assert monte_carlo_advantages(G, baseline=None).tolist() == pytest.approx(G)


def test_monte_carlo_state_baseline():
    # states a, b, a, c, a with returns 1, 2, 0, 5, 2:
    # mean(a) = (1 + 0 + 2) / 3 = 1, mean(b) = 2, mean(c) = 5 -> [0, 0, -1, 0, 1]
    G = torch.tensor([1.0, 2.0, 0.0, 5.0, 2.0])
    A = monte_carlo_advantages(G, "state", ["a", "b", "a", "c", "a"])
    assert A.tolist() == pytest.approx([0.0, 0.0, -1.0, 0.0, 1.0])
    # dict states (info["state"]) and integer tensors as ids
    states = [{"pos": 1, "has_key": False, "t": 0}, {"pos": 2, "has_key": False, "t": 0}, {"t": 0, "has_key": False, "pos": 1}]
    assert monte_carlo_advantages([3.0, 1.0, 1.0], "state", states).tolist() == pytest.approx([1.0, 0.0, -1.0])
    assert monte_carlo_advantages([3.0, 1.0, 1.0], "state", torch.tensor([7, 8, 7])).tolist() == pytest.approx([1.0, 0.0, -1.0])
    # (n-1)/n shrinkage of the leave-one-out estimate: state a, visit 3: 2 - mean(1, 0) = 1.5; * 2/3 = 1
    assert A[4].item() == pytest.approx(2 / 3 * 1.5)


def test_rwr_weights_hand_and_large():
    # beta = 1, returns [0, log 3] -> exp = [1, 3], mean 2 -> [0.5, 1.5]; max-normalised [1/3, 1]
    G = [0.0, math.log(3)]
    assert rwr_weights(G).tolist() == pytest.approx([0.5, 1.5])
    assert rwr_weights(G, normalise="max").tolist() == pytest.approx([1 / 3, 1.0])
    assert rwr_weights(G, normalise=False).tolist() == pytest.approx([1.0, 3.0])
    # beta = 2 halves the exponent: [0, log 9] / 2 -> [1, 3]
    assert rwr_weights([0.0, math.log(9)], beta=2.0, normalise=False).tolist() == pytest.approx([1.0, 3.0])
    # large returns: exp(1000) would overflow, the normalised weights do not
    w = rwr_weights(torch.tensor([1000.0, 1000.0 + math.log(3)], dtype=torch.float64))
    assert w.tolist() == pytest.approx([0.5, 1.5])
    assert rwr_weights([1000.0, 999.0], normalise="max").tolist() == pytest.approx([1.0, math.exp(-1)])
    with pytest.raises(ValueError, match="overflow"):
        rwr_weights([1000.0], normalise=False)


# GiGPO on hand-made groups. Seed 1: episodes A (x, y, x, g; reward 1 at the end: x visited twice),
# B (x, z; fails) and C (x, y; reward 0.5). Seed 2: D (x; reward 1) and E (w, x; fails): its "x" is
# another initial state's, so it never shares an anchor group with seed 1's.
GIGPO_ROWS = [  # (episode, step, reward, group, anchor state)
    ("A", 0, 0.0, 1, "x"), ("A", 1, 0.0, 1, "y"), ("A", 2, 0.0, 1, "x"), ("A", 3, 1.0, 1, "g"),
    ("B", 0, 0.0, 1, "x"), ("B", 1, 0.0, 1, "z"),
    ("C", 0, 0.0, 1, "x"), ("C", 1, 0.5, 1, "y"),
    ("D", 0, 1.0, 2, "x"),
    ("E", 0, 0.0, 2, "w"), ("E", 1, 0.0, 2, "x"),
]


def _gigpo(rows, **kwargs):
    episode, step, reward, group, anchor = zip(*rows)
    return gigpo_advantages(list(reward), list(episode), list(step), list(group), list(anchor), **kwargs)


def test_gigpo_mean_norm_equals_a_hand_computation():
    # gamma 0.5: returns-to-go A: 1/8, 1/4, 1/2, 1; B: 0, 0; C: 1/4, 1/2; D: 1; E: 0, 0
    # episode level: seed 1 returns (1, 0, 0.5), mean 1/2 -> A +1/2, B -1/2, C 0; seed 2 (1, 0) -> D +1/2, E -1/2
    # anchor x of seed 1: (1/8, 1/2, 0, 1/4), mean 7/32; y: (1/4, 1/2), mean 3/8; g, z and seed 2's w are
    # singletons (step advantage 0); x of seed 2: (1, 0), mean 1/2
    advantages, episode_level, step_level = _gigpo(GIGPO_ROWS, gamma=0.5, mode="mean_norm")
    step_hand = [1 / 8 - 7 / 32, 1 / 4 - 3 / 8, 1 / 2 - 7 / 32, 0.0, -7 / 32, 0.0, 1 / 4 - 7 / 32, 1 / 2 - 3 / 8, 0.5, 0.0, -0.5]
    episode_hand = [0.5] * 4 + [-0.5] * 2 + [0.0] * 2 + [0.5] + [-0.5] * 2
    assert step_level.tolist() == pytest.approx(step_hand)
    assert episode_level.tolist() == pytest.approx(episode_hand)
    assert advantages.tolist() == pytest.approx([e + s for e, s in zip(episode_hand, step_hand)])
    # the step weight scales only the step term; rows in any order give the same per-row values
    weighted, _, _ = _gigpo(GIGPO_ROWS, gamma=0.5, mode="mean_norm", step_weight=0.25)
    assert weighted.tolist() == pytest.approx([e + 0.25 * s for e, s in zip(episode_hand, step_hand)])
    order = [7, 2, 10, 0, 5, 3, 9, 1, 8, 6, 4]
    shuffled, _, _ = _gigpo([GIGPO_ROWS[i] for i in order], gamma=0.5, mode="mean_norm")
    assert shuffled.tolist() == pytest.approx([advantages[i].item() for i in order])


def test_gigpo_mean_std_norm_divides_by_the_unbiased_group_std():
    import statistics

    advantages, episode_level, step_level = _gigpo(GIGPO_ROWS, gamma=0.5)
    x1 = [1 / 8, 1 / 2, 0.0, 1 / 4]
    norm = lambda v, values: (v - statistics.mean(values)) / (statistics.stdev(values) + 1e-6)  # noqa: E731
    step_hand = [norm(1 / 8, x1), norm(1 / 4, [1 / 4, 1 / 2]), norm(1 / 2, x1), 0.0, norm(0.0, x1), 0.0,
                 norm(1 / 4, x1), norm(1 / 2, [1 / 4, 1 / 2]), norm(1.0, [1.0, 0.0]), 0.0, norm(0.0, [1.0, 0.0])]
    episode_hand = ([norm(1.0, [1, 0, 0.5])] * 4 + [norm(0.0, [1, 0, 0.5])] * 2 + [0.0] * 2
                    + [norm(1.0, [1, 0])] + [norm(0.0, [1, 0])] * 2)
    assert step_level.tolist() == pytest.approx(step_hand, abs=1e-6)
    assert episode_level.tolist() == pytest.approx(episode_hand, abs=1e-6)
    assert advantages.tolist() == pytest.approx([e + s for e, s in zip(episode_hand, step_hand)], abs=1e-6)
    assert episode_level[0].item() == pytest.approx(1.0, abs=1e-5)   # seed 1: std 0.5 -> A_E = 0.5 / 0.5
    # gamma 1: every return-to-go of A is 1; an episode alone in its group gets A_E = 0
    alone, episode_alone, _ = _gigpo([("A", 0, 0.0, 1, "x"), ("A", 1, 1.0, 1, "x")], gamma=1.0)
    assert episode_alone.tolist() == [0.0, 0.0] and alone.tolist() == [0.0, 0.0]


def test_gigpo_validates_its_inputs():
    with pytest.raises(ValueError, match="share one group id"):
        _gigpo([("A", 0, 0.0, 1, "x"), ("A", 1, 0.0, 2, "y")])
    with pytest.raises(ValueError, match="two rows for step 0"):
        _gigpo([("A", 0, 0.0, 1, "x"), ("A", 0, 1.0, 1, "y")])
    with pytest.raises(ValueError, match="mode must be one of"):
        _gigpo(GIGPO_ROWS, mode="std")
    with pytest.raises(ValueError, match="gamma must be in"):
        _gigpo(GIGPO_ROWS, gamma=1.5)
    with pytest.raises(ValueError, match="step_weight"):
        _gigpo(GIGPO_ROWS, step_weight=-1.0)
    with pytest.raises(ValueError, match="shape mismatch"):
        gigpo_advantages([0.0, 1.0], ["A", "A"], [0, 1], [1, 1], ["x"])


# ----------------------------------------------------------------------------------------------
# Validation
# ----------------------------------------------------------------------------------------------

GOOD = [[0.5, 0.5]]


@pytest.mark.parametrize(
    "base, icl, match",
    [
        (log(GOOD), log([[0.5, 0.3, 0.2]]), "shape mismatch"),
        (log([0.5, 0.5]), log([0.5, 0.5]), "logp_icl must be"),
        (log(GOOD), torch.tensor([[math.nan, 0.0]]), "logp_icl contains NaN"),
        (torch.tensor([[math.nan, 0.0]]), log(GOOD), "logp_base contains NaN"),
        (log(GOOD), torch.tensor([[math.inf, 0.0]]), r"logp_icl contains \+inf"),
        (torch.tensor([[NEG_INF, NEG_INF]]), log(GOOD), "logp_base has a row that is all -inf"),
        (log([[0.5, 0.4]]), log(GOOD), "logp_base must hold log-probabilities renormalised"),
        (log(GOOD), torch.tensor([[0.0, 0.0]]), "logp_icl must hold log-probabilities renormalised"),
        (log([[1.0, 0.0]]), log([[0.5, 0.5]]), "same positions"),
    ],
)
def test_validation_errors_action_set(base, icl, match):
    with pytest.raises(ValueError, match=match):
        ricl_advantages(base, icl)
    with pytest.raises(ValueError, match=match):
        ricl_target(base, icl, 0.5)


def test_validation_errors_scalars():
    for beta in (0.0, -1.0, math.nan, math.inf):
        with pytest.raises(ValueError, match="beta"):
            ricl_advantages(log(GOOD), log(GOOD), beta=beta)
        with pytest.raises(ValueError, match="beta"):
            token_ricl_advantages(torch.zeros(1, 2), torch.zeros(1, 2), torch.tensor([0]), beta=beta)
        with pytest.raises(ValueError, match="beta"):
            rwr_weights([1.0], beta=beta)
        with pytest.raises(ValueError, match="beta"):
            token_awr_weights(torch.zeros(2), alpha=0.5, beta=beta)
    for alpha in (-0.1, math.inf, math.nan):
        with pytest.raises(ValueError, match=r"alpha must be a finite number >= 0"):
            ricl_target(log(GOOD), log(GOOD), alpha)
        with pytest.raises(ValueError, match=r"alpha must be a finite number >= 0"):
            token_awr_weights(torch.zeros(2), alpha=alpha)


def test_alpha_above_one_extrapolates_along_the_same_advantage():
    # pi = [0.5, 0.3, 0.2], pi' = [0.7, 0.2, 0.1]: pi* ∝ pi (pi'/pi)^alpha, here with alpha = 3
    pi, pi_prime = torch.tensor([[0.5, 0.3, 0.2]]), torch.tensor([[0.7, 0.2, 0.1]])
    hand = pi * (pi_prime / pi) ** 3
    hand = hand / hand.sum()
    target = ricl_target(pi.log(), pi_prime.log(), 3.0)
    assert torch.allclose(target, hand, atol=1e-6)
    assert target[0, 0] > pi_prime[0, 0] > pi[0, 0]          # sharper than pi' on the favoured action


def test_validation_errors_samples():
    # padding that differs between feedback samples
    icl = torch.stack([log([[1.0, 0.0]]), log([[0.0, 1.0]])])
    base = torch.stack([log([[1.0, 0.0]]), log([[0.0, 1.0]])])
    with pytest.raises(ValueError, match="every feedback sample"):
        ricl_advantages(base, icl)
    with pytest.raises(ValueError, match="shape mismatch"):
        ricl_advantages(log([[0.5, 0.5]]).expand(2, 1, 2), log([[0.5, 0.5]]))


def test_validation_errors_tokens():
    lb, li, tokens = _token_case(B=1, T=2, V=3)
    with pytest.raises(ValueError, match="shape mismatch: logits_base"):
        token_ricl_advantages(lb, li[..., :2], tokens)
    with pytest.raises(ValueError, match="shape mismatch: tokens"):
        token_ricl_advantages(lb, li, tokens[:, :1])
    with pytest.raises(ValueError, match="shape mismatch: mask"):
        token_ricl_advantages(lb, li, tokens, mask=torch.ones(1, 3))
    with pytest.raises(ValueError, match="logits_base must be"):
        token_ricl_advantages(lb[0, 0], li[0, 0], tokens[0, 0])
    with pytest.raises(ValueError, match="outside 0..2"):
        token_ricl_advantages(lb, li, torch.tensor([[0, 3]]))
    with pytest.raises(ValueError, match="integer token ids"):
        token_ricl_advantages(lb, li, tokens.double())
    bad = li.clone()
    bad[0, 1, 0] = math.nan
    with pytest.raises(ValueError, match="logits_icl contains NaN"):
        token_ricl_advantages(lb, bad, tokens)
    bad[0, 1, 0] = math.inf
    with pytest.raises(ValueError, match=r"logits_icl contains \+inf"):
        token_ricl_advantages(lb, bad, tokens)
    bad[0, 1] = NEG_INF
    with pytest.raises(ValueError, match="logits_icl is all -inf"):
        token_ricl_advantages(lb, bad, tokens)


def test_validation_errors_weights_and_baselines():
    with pytest.raises(ValueError, match="shape mismatch: mask"):
        token_awr_weights(torch.zeros(2, 3), alpha=0.5, mask=torch.ones(2, 2))
    with pytest.raises(ValueError, match="mask selects no token"):
        token_awr_weights(torch.zeros(2), alpha=0.5, mask=torch.zeros(2))
    with pytest.raises(ValueError, match="advantages contains NaN"):
        token_awr_weights(torch.tensor([0.0, math.nan]), alpha=0.5)
    for clip in ((2.0, 1.0), (-1.0, 1.0), 0.0, (1.0,)):
        with pytest.raises(ValueError, match="clip"):
            token_awr_weights(torch.zeros(2), alpha=0.5, clip=clip)
    with pytest.raises(ValueError, match="returns must be 1-D"):
        monte_carlo_advantages(torch.zeros(2, 2))
    with pytest.raises(ValueError, match="returns contains NaN"):
        monte_carlo_advantages([1.0, math.nan])
    with pytest.raises(ValueError, match="returns contains an infinite"):
        rwr_weights([1.0, math.inf])
    with pytest.raises(ValueError, match="returns is empty"):
        rwr_weights([])
    with pytest.raises(ValueError, match="state_ids is required"):
        monte_carlo_advantages([1.0], baseline="state")
    with pytest.raises(ValueError, match="state_ids has 1 entries"):
        monte_carlo_advantages([1.0, 2.0], baseline="state", state_ids=["a"])
    with pytest.raises(ValueError, match="baseline must be"):
        monte_carlo_advantages([1.0], baseline="episode")
    with pytest.raises(ValueError, match="hashable"):
        monte_carlo_advantages([1.0], baseline="state", state_ids=[{1, 2}])
    with pytest.raises(ValueError, match="normalise must be"):
        rwr_weights([1.0], normalise="sum")


def test_padding_is_gradient_safe():
    # no NaN gradients leak from the -inf padding (masked before subtracting)
    base = log([[0.5, 0.5, 0.0]]).requires_grad_()
    icl = log([[0.8, 0.2, 0.0]]).requires_grad_()
    A, log_z = ricl_advantages(base, icl)
    (A.sum() + log_z.sum() + ricl_target(base, icl, 0.5).sum()).backward()
    assert torch.isfinite(base.grad).all() and torch.isfinite(icl.grad).all()


def test_invariance_to_adding_a_constant_to_a_row():
    # Scores are log-probabilities up to a per-row constant (e.g. unnormalised summed token
    # log-probs): with renormalise=True the advantages and the target ignore such constants.
    torch.manual_seed(0)
    base = torch.log_softmax(torch.randn(5, 4), -1)
    icl = torch.log_softmax(torch.randn(5, 4), -1)
    shift_base = torch.randn(5, 1) * 10
    shift_icl = torch.randn(5, 1) * 10
    a_ref, z_ref = ricl_advantages(base, icl, beta=0.7)
    a, z = ricl_advantages(base + shift_base, icl + shift_icl, beta=0.7, renormalise=True)
    assert torch.allclose(a, a_ref, atol=1e-5) and torch.allclose(z, z_ref, atol=1e-5)
    t_ref = ricl_target(base, icl, alpha=0.4)
    t = ricl_target(base + shift_base, icl + shift_icl, alpha=0.4, renormalise=True)
    assert torch.allclose(t, t_ref, atol=1e-6)
    # without renormalise, unnormalised rows are rejected rather than silently misread
    with pytest.raises(ValueError, match="renormalised over the action set"):
        ricl_advantages(base + shift_base, icl)


def test_tilted_target_is_the_ricol_target_when_the_critic_is_the_policy():
    from ricol_trl.advantages import tilted_target

    torch.manual_seed(0)
    base = torch.log_softmax(torch.randn(5, 4), -1)
    icl = torch.log_softmax(torch.randn(5, 4), -1)
    A, _ = ricl_advantages(base, icl, beta=0.7)
    for alpha in (0.3, 1.0, 2.5):
        assert torch.allclose(tilted_target(base, A, alpha, beta=0.7), ricl_target(base, icl, alpha), atol=1e-6)
    # another policy tilted by the same advantages: pi_k * (pi'/pi)^alpha, normalised
    policy = torch.log_softmax(torch.randn(5, 4), -1)
    hand = policy.exp() * (icl - base).mul(2.0).exp()
    assert torch.allclose(tilted_target(policy, A, 2.0, beta=0.7), hand / hand.sum(-1, keepdim=True), atol=1e-6)


def test_base_anchored_target_mixes_the_trust_region_between_pi_k_and_the_base():
    from ricol_trl.advantages import tilted_target

    torch.manual_seed(1)
    policy = torch.log_softmax(torch.randn(3, 4), -1)
    base = torch.log_softmax(torch.randn(3, 4), -1)
    icl = torch.log_softmax(torch.randn(3, 4), -1)
    A, _ = ricl_advantages(base, icl)
    # eta = 0 is the plain tilt of pi_k, whatever logp_base says
    assert torch.allclose(tilted_target(policy, A, 1.0, logp_base=base, base_anchor=0.0), tilted_target(policy, A, 1.0))
    # eta = 1 forgets pi_k: the base tilted by the critic's shift is the critic's in-context policy
    assert torch.allclose(tilted_target(policy, A, 1.0, logp_base=base, base_anchor=1.0), icl.exp(), atol=1e-6)
    # between: pi_k^(1-eta) pi_base^eta exp(alpha A / beta), normalised, by hand
    hand = (0.75 * policy + 0.25 * base + 2.0 * A / 0.5).exp()
    assert torch.allclose(tilted_target(policy, A, 2.0, 0.5, logp_base=base, base_anchor=0.25),
                          hand / hand.sum(-1, keepdim=True), atol=1e-6)
    # an action pi_k has all but forgotten gets the critic's lift back from the base's share
    policy = torch.log(torch.tensor([[0.5, 0.5 - 3e-6, 3e-6]]))
    base = torch.log(torch.tensor([[0.4, 0.5988, 0.0012]]))
    lift = torch.tensor([[0.0, 0.0, math.log(340.0)]])
    assert tilted_target(policy, lift, 1.0)[0, 2] < 0.01
    assert tilted_target(policy, lift, 1.0, logp_base=base, base_anchor=1.0)[0, 2] > 0.2
    # padding stays zero; bad input is refused
    padded = torch.tensor([[math.log(0.5), math.log(0.5), -math.inf]])
    out = tilted_target(padded, torch.zeros(1, 3), 1.0, logp_base=padded, base_anchor=0.5)
    assert out[0, 2] == 0 and torch.allclose(out[0, :2], torch.tensor([0.5, 0.5]))
    with pytest.raises(ValueError, match="needs logp_base"):
        tilted_target(policy, lift, 1.0, base_anchor=0.5)
    with pytest.raises(ValueError, match=r"base_anchor must be a number in \[0, 1\]"):
        tilted_target(policy, lift, 1.0, logp_base=base, base_anchor=1.5)
