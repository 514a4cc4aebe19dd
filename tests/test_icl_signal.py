"""Smoke test of benchmarks/signal/icl_signal.py: the whole pipeline with a tiny model and tiny sizes."""

from __future__ import annotations

import json
import math

import numpy as np
from benchmark_loader import load_benchmark



def _in_unit(x: float) -> bool:
    return isinstance(x, float) and 0.0 <= x <= 1.0


def test_icl_signal_smoke(tmp_path, capsys):
    bench = load_benchmark("signal/icl_signal")
    output = tmp_path / "icl_signal.json"
    results = bench.main([
        "--model", "tiny", "--states", "4", "--grid-states", "2", "--histories", "0,2",
        "--styles", "action,brief,recommend", "--positions", "after_observation,system",
        "--episode-steps", "4", "--output", str(output),
    ])
    assert "### Signal" in capsys.readouterr().out
    saved = json.loads(output.read_text())
    assert set(saved) >= {"command", "state_count", "states_total", "seconds", "cells", "sources", "summary_markdown",
                          "prompts_scored", "prompts_from_rollouts"}
    assert "--model tiny" in saved["command"] and saved["seconds"] > 0
    assert saved["prompts_scored"] == results["prompts_scored"] > 0
    # the model's own plain prompts are never scored again: their pi comes from the rollouts
    assert saved["prompts_from_rollouts"] > 0
    assert saved["state_count"] == {"random": {"0": 4, "2": 2}, "model": {"0": 4, "2": 2}}
    assert saved["states_total"] == 12
    # random-policy states are the same at every history window
    assert saved["random_states_paired_across_h"] == {"2": {"same_states_as_primary": 2, "of": 2}}

    cells = saved["cells"]
    keys = {(c["source"], c["history_window"], c["style"], c["position"]) for c in cells}
    assert len(keys) == len(cells)
    # every position at the first history window; only the primary position at the others
    assert keys == {(s, h, style, p) for s in ("random", "model") for style in ("action", "brief", "recommend")
                    for h, positions in ((0, ("after_observation", "system")), (2, ("after_observation",)))
                    for p in positions}
    primary = [c for c in cells if c["primary"]]
    assert {(c["source"], c["history_window"], c["style"], c["position"]) for c in primary} == {
        (s, 0, style, "after_observation") for s in ("random", "model") for style in ("action", "brief")}
    assert all(c["n_states"] == 4 for c in primary) and all(c["n_states"] == 2 for c in cells if not c["primary"])
    # primary cells also carry their figures on the secondary cells' states (paired comparisons)
    assert all(c["on_grid_states"]["n_states"] == 2 for c in primary)
    assert "### Paired" in saved["summary_markdown"]

    moved = 0.0
    for c in cells:
        for name in ("optimal_mass_pi", "optimal_mass_pi_prime"):
            m = c[name]
            assert _in_unit(m["mean"]) and m["n"] == c["n_states"]
            assert m["low"] <= m["mean"] <= m["high"]
        for name in ("agreement_pi", "agreement_pi_prime"):
            a = c[name]
            assert _in_unit(a["rate"]) and 0.0 <= a["low"] <= a["rate"] <= a["high"] <= 1.0
            assert a["n"] == c["n_states"] and a["hits"] == round(a["rate"] * a["n"])
        assert set(c["pi_star"]) == {"0.25", "0.5", "1.0"}
        for star in c["pi_star"].values():
            assert _in_unit(star["optimal_mass"]["mean"]) and _in_unit(star["agreement"]["rate"])
        # alpha = 1 is pi' itself
        assert abs(c["pi_star"]["1.0"]["optimal_mass"]["mean"] - c["optimal_mass_pi_prime"]["mean"]) < 1e-9
        assert all(math.isfinite(c[k]["mean"]) for k in ("delta_logp_recommended", "delta_logp_others"))
        assert sum(c["argmax_counts_pi"].values()) == c["n_states"]
        moved = max(moved, abs(c["delta_logp_recommended"]["mean"]))

    # pi' really differs from pi (per state, for every cell), and probabilities are distributions
    for source in saved["sources"].values():
        for group in source.values():
            for state in group["states"]:
                pi = np.asarray(state["pi"])
                assert np.all((pi >= 0) & (pi <= 1)) and abs(pi.sum() - 1) < 1e-3
                assert state["recommended"] in state["optimal"]
                for probs in state["pi_prime"].values():
                    p = np.asarray(probs)
                    assert np.all((p >= 0) & (p <= 1)) and abs(p.sum() - 1) < 1e-3
                    assert np.abs(p - pi).max() > 1e-6
    assert moved > 0
    assert saved["feedback_examples"]["action"].endswith("is the best action here.")


def test_intervals():
    bench = load_benchmark("signal/icl_signal")
    w = bench.wilson(0, 10)
    assert w["rate"] == 0.0 and w["low"] == 0.0 and 0.25 < w["high"] < 0.35  # Wilson: 0.278
    w = bench.wilson(5, 10)
    assert abs(w["low"] - 0.2366) < 1e-3 and abs(w["high"] - 0.7634) < 1e-3
    m = bench.mean_ci([1.0, 2.0, 3.0])
    assert m["mean"] == 2.0 and abs(m["high"] - 2.0 - 1.96 / math.sqrt(3)) < 1e-12
    assert math.isnan(bench.mean_ci([1.0])["low"])
