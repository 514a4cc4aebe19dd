"""Smoke test of benchmarks/signal/ricl_evidence.py: the whole pipeline with a tiny model and tiny sizes."""

from __future__ import annotations

import json
import math

import numpy as np
from benchmark_loader import load_benchmark



def _probability(x) -> bool:
    return isinstance(x, float) and 0.0 <= x <= 1.0


def test_ricl_evidence_smoke(tmp_path, capsys):
    bench = load_benchmark("signal/ricl_evidence")
    output = tmp_path / "evidence.json"
    plot = tmp_path / "keydoor.png"
    results = bench.main([
        "--model", "tiny", "--seeds", "2", "--trajectories", "1,5", "--keydoor-lengths", "5",
        "--babyai-episodes", "1", "--babyai-steps", "6", "--babyai-states", "4", "--priming-states", "2",
        "--output", str(output), "--plot", str(plot),
    ])
    assert "Key-door" in capsys.readouterr().out
    saved = json.loads(output.read_text())
    assert plot.stat().st_size > 1000
    assert set(saved) >= {"keydoor", "babyai", "priming", "recommendation", "elapsed_seconds", "prompts_scored", "summary_markdown"}
    assert saved["prompts_scored"] == results["prompts_scored"] > 0

    (kd,) = saved["keydoor"]
    assert kd["length"] == 5 and kd["seeds"] == [0, 1]
    assert 0.0 <= kd["success_probability_exact"] <= 1.0
    for name in ("ricl", "ricl_positive", "monte_carlo", "monte_carlo_pooled"):
        curve = kd["curves"][name]
        assert curve["n"] == [1, 5]
        for value in curve["agreement"]["mean"] + curve["agreement_visited"]["mean"]:
            assert 0.0 <= value <= 1.0
        for value in curve["nmse"]["mean"]:
            assert math.isfinite(value) and 0.0 <= value <= 1.0 + 1e-9  # best scale c >= 0 never exceeds 1
    for state in kd["states"]:
        assert abs(sum(state["pi"]) - 1) < 1e-6
        for taken in ("go left", "go right"):
            advantage = np.asarray(state["ricl_given_taken"][taken])
            # RICL advantages have zero mean under pi (docs/method.md, section 4)
            assert abs(float(np.dot(state["pi"], advantage))) < 1e-5
        assert state["feedback"]["positive_only"].startswith(("'go left' is the best", "'go right' is the best"))

    babyai = saved["babyai"]
    assert 0 < babyai["states"] <= 4
    assert set(babyai["conditions"]) == {"base", "per_step_recommend", "per_step_brief", "trajectory"}
    for condition in babyai["conditions"].values():
        assert _probability(condition["agreement"])
        assert _probability(condition["optimal_mass"]["mean"])
    assert _probability(babyai["random_policy_agreement"])
    assert babyai["trajectory_feedback"][0].startswith("Looking back at your whole last attempt")

    priming = saved["priming"]
    assert 1 <= priming["states"] <= 2
    assert set(priming["table"]) == {"after_observation", "before_observation", "system"}
    for per_position in priming["table"].values():
        assert set(per_position) == set(bench.PHRASINGS)
        for cell in per_position.values():
            assert math.isfinite(cell["delta_logp_optimal_x"]["mean"]) and math.isfinite(cell["delta_logp_wrong_y"]["mean"])
            assert _probability(cell["frac_wrong_y_raised"]) and _probability(cell["argmax_in_optimal"])
    assert saved["recommendation"]["supported_style"] in ("brief", "recommend")


def test_advantage_errors_metric():
    bench = load_benchmark("signal/ricl_evidence")
    exact = np.zeros((2, 3, 2, 2))
    exact[..., 0], exact[..., 1] = 0.2, -0.1
    d = np.ones((2, 3, 2))
    visits = np.ones((2, 3, 2))
    # exact up to a positive scale: perfect
    perfect = bench.advantage_errors(3.0 * exact, exact, d, visits)
    assert perfect["agreement"] == 1.0 and perfect["nmse"] < 1e-12 and abs(perfect["scale"] - 1 / 3) < 1e-12
    # no estimate anywhere: chance agreement, no information
    none = bench.advantage_errors(np.full_like(exact, np.nan), exact, d, visits)
    assert none["agreement"] == 0.5 and none["nmse"] == 1.0
    # the wrong sign: zero agreement, and a negative scale is not allowed
    wrong = bench.advantage_errors(-exact, exact, d, visits)
    assert wrong["agreement"] == 0.0 and wrong["nmse"] == 1.0 and wrong["scale"] == 0.0
