"""Smoke tests of benchmarks/learning/goto_eval.py and benchmarks/learning/learning_curves.py with a tiny model."""

from __future__ import annotations

import json

import pytest
from benchmark_loader import load_benchmark, run_benchmark


def test_goto_eval_reports_greedy_and_sampled_success_with_intervals(tmp_path):
    results = run_benchmark("learning/goto_eval", ["none", "--model", "tiny", "--episodes", "2"], tmp_path)
    for mode in ("greedy", "sampled"):
        low, high = results[mode]["interval"]
        assert results[mode]["episodes"] == 2 and 0.0 <= low <= results[mode]["success_rate"] <= high <= 1.0
    assert results["sampled"]["mean_length"] >= 1


def smoke_argv(tmp_path, methods: str, episodes: int = 2, agreement_states: int = 4) -> list[str]:
    """learning_curves' arguments for a one-iteration run of a tiny model."""
    return ["--model", "tiny", "--iterations", "1", "--episodes", str(episodes), "--eval-episodes", "2",
            "--eval-every", "1", "--seeds", "0", "--methods", methods, "--agreement-states", str(agreement_states),
            "--max-steps", "4", "--workdir", str(tmp_path / "work"), "--output", str(tmp_path / "goto.json")]


@pytest.mark.slow
def test_goto_learning_runs_resumes_and_reports(tmp_path):
    bench = load_benchmark("learning/learning_curves")
    argv = smoke_argv(tmp_path, "ricol,expert")
    summary = bench.main(argv)
    assert set(summary["methods"]) == {"ricol", "expert"}
    for row in summary["methods"].values():
        assert row["curve"][0]["iterations"] == 0 and row["curve"][-1]["iterations"] == 1
        assert row["curve"][-1]["seeds"] == 1
    saved = sorted(p.name for p in (tmp_path / "work/results").iterdir())
    assert saved == ["expert-seed0.json", "ricol-seed0.json", "untrained-h0-e2.json"]
    stamps = {p.name: p.stat().st_mtime_ns for p in (tmp_path / "work/results").iterdir()}
    again = bench.main(argv + ["--report"])           # aggregates the saved runs, trains nothing
    assert {p.name: p.stat().st_mtime_ns for p in (tmp_path / "work/results").iterdir()} == stamps
    assert again["methods"].keys() == summary["methods"].keys()
    assert (tmp_path / "goto.png").exists()
    assert summary["runs"][0]["settings"]["unseen"] == "search"
    with pytest.raises(SystemExit, match=r"other settings \(lr\)"):   # never mixes runs of two recipes
        bench.main(argv + ["--lr", "0.01"])
    # how often a run was evaluated is not part of its recipe
    assert bench.main(argv + ["--report", "--eval-every", "2"])["methods"].keys() == summary["methods"].keys()


@pytest.mark.slow
def test_goto_learning_trains_on_another_environment(tmp_path):
    bench = load_benchmark("learning/learning_curves")
    summary = bench.main(["--model", "tiny", "--env", "keydoor", "--env-kwargs", '{"start": "random", "length": 5}',
                          "--iterations", "1", "--episodes", "2", "--eval-episodes", "2", "--seeds", "0",
                          "--methods", "expert", "--agreement-states", "0", "--max-steps", "4",
                          "--workdir", str(tmp_path / "work"), "--output", str(tmp_path / "kd.json")])
    run = summary["runs"][0]
    assert run["settings"]["env"] == "keydoor" and bench.step_cap(bench.parse_args(["--env", "keydoor"])) == 21
    rows = __import__("datasets").load_from_disk(str(tmp_path / "work/expert-seed0/trajectories/iteration-0000/rows"))
    assert set(rows["env_id"]) == {"keydoor"} and all(a in ("go left", "go right") for a in rows["action_played"])
    # the corridor's optimal policy is known exactly: its mean return on the evaluation seeds, and
    # when (if ever) every seed's greedy policy reached it
    optimal = summary["optimal_mean_return"]
    assert 0 < optimal < 1 and "episodes_to_optimal" in summary["methods"]["expert"]
    curve = summary["methods"]["expert"]["curve"]
    reached = summary["methods"]["expert"]["episodes_to_optimal"]
    assert (reached is not None) == any(abs(r - optimal) < 1e-4 for c in curve[1:] for r in c["per_seed_return"])


def test_goto_learning_compares_gigpo_and_self_distillation_under_the_same_budget(tmp_path):
    from ricol_trl import RICOLConfig

    bench = load_benchmark("learning/learning_curves")
    assert bench.METHODS["gigpo"]["advantage_estimator"] == "gigpo"
    assert bench.METHODS["self_distill"]["loss_type"] == "self_distill" and "self_distill" in bench.REFLECTED
    defaults = bench.parse_args([])
    assert {"gigpo", "self_distill"} <= set(defaults.methods.split(","))
    for method, settings in bench.METHODS.items():   # every method is a valid config at the default budget
        RICOLConfig(output_dir=str(tmp_path / method), episodes_per_iteration=defaults.episodes, use_cpu=True, **settings)


@pytest.mark.slow
def test_goto_learning_runs_gigpo_and_self_distillation(tmp_path):
    bench = load_benchmark("learning/learning_curves")
    summary = bench.main(smoke_argv(tmp_path, "gigpo,self_distill", episodes=4, agreement_states=0))
    assert set(summary["methods"]) == {"gigpo", "self_distill"}
    for row in summary["methods"].values():
        assert row["curve"][-1]["iterations"] == 1 and row["curve"][-1]["seeds"] == 1


@pytest.mark.slow
def test_goto_learning_runs_the_grpo_baseline_with_its_evaluation(tmp_path):
    bench = load_benchmark("learning/learning_curves")
    summary = bench.main(smoke_argv(tmp_path, "grpo", episodes=4, agreement_states=0))
    run = summary["runs"][0]
    # its own starting point (the conversation policy), then after the iteration
    assert run["method"] == "grpo" and [p["iterations"] for p in run["points"]] == [0, 1]
    start, after = run["points"]
    assert start["episodes"] == after["episodes"] == 2 and start["env_steps"] == 0 and after["env_steps"] > 0
    assert run["train_episodes"] == 4 and 0 <= run["train_successes"] <= 4
    # an adapter still exactly zero is the untrained policy: its evaluation is the start's
    assert after.get("unchanged", False) == (not run["adapter_changed"])
    if not run["adapter_changed"]:
        assert after["success_rate"] == start["success_rate"]
    assert summary["methods"]["grpo"]["curve"][0]["success_rate"] == start["success_rate"]


@pytest.mark.slow
def test_iteration_cost_measures_every_phase_of_each_method_on_the_same_rows(tmp_path):
    result = run_benchmark("cost/iteration_cost",
                           ["--model", "tiny", "--episodes", "2", "--max-steps", "4", "--repeats", "1"], tmp_path)
    (round_,) = result["rounds"]
    assert round_["same_rows"] and round_["F"] > 0   # one rollout seed and a fresh adapter: the same episodes
    assert round_["ricol_reference"]["time/reflect"] > 0 and round_["rwr"]["time/reflect"] < round_["ricol"]["time/reflect"]
    for method in ("ricol_reference", "ricol"):
        assert result["summary"][f"ratio_{method}_over_rwr"]["median"] > 0


@pytest.mark.slow
def test_update_precision_times_both_precisions_on_the_same_states(tmp_path):
    result = run_benchmark("cost/update_precision",
                           ["--model", "tiny", "--states", "4", "--batch-size", "2", "--rounds", "2"], tmp_path)
    first, second = result["rounds"]
    assert (first["first"], second["first"]) == ("fp32", "bf16")   # the order alternates
    for round_ in result["rounds"]:
        assert set(round_["seconds_per_state"]) == {"fp32", "bf16"} and min(round_["seconds_per_state"].values()) > 0
        # bf16 rounds the gradient, it does not turn it: close to fp32's, never equal to it
        assert 0.99 < round_["gradient_cosine"] < 1.0 and 0 < round_["gradient_relative_difference"] < 0.1
    assert result["median_fp32_over_bf16"] > 0


@pytest.mark.slow
def test_folded_rows_benchmark_times_both_layouts_and_measures_memory_apart(tmp_path):
    result = run_benchmark("cost/folded_rows",
                           ["--model", "tiny", "--states", "4", "--batch-size", "2", "--rounds", "2", "--precision", "fp32"], tmp_path)
    for key in ("update_seconds_per_state", "scoring_seconds_per_state"):
        assert set(result[key]) == {"fold", "rows"} and all(len(v) == 2 and min(v) > 0 for v in result[key].values())
    assert len(result["update_ratio_fold_over_rows"]["per_round"]) == 2
    # each layout's memory was measured in a process of its own: a real, positive growth
    assert all(v > 0 for v in result["update_peak_resident_growth_gb"].values())
    # in fp32 the folded layout computes the same step, to float rounding
    check = result["first_micro_batch_check"]
    assert check["max_abs_diff_logprobs"] < 1e-4 and check["lora_grad_relative_difference"] < 1e-4


@pytest.mark.slow
def test_chunked_update_benchmark_times_every_layout_and_gets_one_pass_gradient(tmp_path):
    result = run_benchmark("cost/chunked_update",
                           ["--model", "tiny", "--states", "4", "--batch-size", "4", "--chunks", "1,3", "--rounds", "3"], tmp_path)
    assert set(result["seconds_per_state"]) == {"one_pass", "chunks_1", "chunks_3"}
    assert all(len(v) == 3 and min(v) > 0 for v in result["seconds_per_state"].values())
    assert set(result["ratio_to_one_pass"]) == {"chunks_1", "chunks_3"}
    # each layout's memory in a process of its own; the chunks give one pass's gradient to float rounding
    assert all(v > 0 for v in result["update_peak_resident_growth_gb"].values())
    assert all(v < 1e-4 for v in result["lora_gradient_relative_difference_max"].values())


@pytest.mark.slow
def test_one_pass_scoring_benchmark_scores_the_same_rows_both_ways(tmp_path):
    result = run_benchmark("cost/one_pass_scoring",
                           ["--model", "tiny", "--episodes", "2", "--max-steps", "4", "--rounds", "2", "--precision", "fp32"], tmp_path)
    assert result["rows"] == 8 and result["rows_with_feedback"] > 0
    assert all(len(v) == 2 and min(v) > 0 for v in result["seconds_per_row"].values())
    # the shared observation runs once: fewer tokens, the same scores to float rounding
    assert result["tokens_forwarded_per_row"]["shared"] < result["tokens_forwarded_per_row"]["apart"]
    assert max(result["max_abs_difference"].values()) < 1e-4


@pytest.mark.slow
def test_update_sweep_trains_every_point_on_the_same_rows_and_resumes(tmp_path):
    bench = load_benchmark("learning/update_sweep")
    argv = ["--model", "tiny", "--episodes", "2", "--max-steps", "4", "--agreement-states", "4",
            "--workdir", str(tmp_path / "work"), "--output", str(tmp_path / "sweep.json"),
            "--points", "base,learning_rate=0.05,lora_r=4"]
    summary = bench.main(argv)
    base, fast, small = summary["points"]
    assert [p["point"] for p in summary["points"]] == ["base", "learning_rate=0.05", "lora_r=4"]
    assert fast["settings"] == dict(bench.BASE, learning_rate=0.05) and small["settings"]["lora_r"] == 4
    # every point trains on the one collected set of rows, from the same untrained policy
    assert base["rows"] == fast["rows"] == small["rows"] > 0
    assert base["agreement_argmax_before"] == fast["agreement_argmax_before"] == small["agreement_argmax_before"]
    assert base["fit_kl_before"] == pytest.approx(fast["fit_kl_before"], abs=1e-6)
    # a 50x learning rate moves the policy further from the base than the base recipe
    assert fast["kl_to_base_after"] > base["kl_to_base_after"] >= 0
    stamps = {p.name: p.stat().st_mtime_ns for p in (tmp_path / "work/results").iterdir()}
    assert bench.main(argv)["points"] == summary["points"]          # a rerun reads the saved points
    assert {p.name: p.stat().st_mtime_ns for p in (tmp_path / "work/results").iterdir()} == stamps
    with pytest.raises(SystemExit, match="NAME=VALUE"):
        bench.main(argv[:-1] + ["beta=2"])


@pytest.mark.slow
def test_precision_effect_compares_every_precision_on_the_same_states(tmp_path):
    result = run_benchmark("signal/precision_effect",
                           ["--model", "tiny", "--episodes", "2", "--max-steps", "4"], tmp_path)
    assert result["states"] >= 2 and result["judged_states"] >= 1
    for name in ("bf16", "bf16_head_fp32"):
        figures = result[name]
        assert figures["logp_change_max"] >= figures["logp_change_mean"] > 0   # bf16 rounds: never bit-equal
        assert 0 < figures["target_tv_to_fp32"] < 1 and 0 <= figures["target_argmax_changed"] <= 1
        assert figures["seconds"] > 0 and figures["time_ratio_to_fp32"] > 0


@pytest.mark.slow
def test_fresh_block_trains_evaluates_in_each_precision_and_resumes(tmp_path):
    bench = load_benchmark("learning/fresh_block")
    argv = ["--model", "tiny", "--seeds", "3", "--episodes", "2", "--conditions", "bf16", "--workdir", str(tmp_path / "w"),
            "--output", str(tmp_path / "report.json")]
    argv += [f"--train-arg={flag}" for flag in ("--num_iterations", "1", "--episodes_per_iteration", "2", "--num_envs", "2",
                                               "--max_episode_steps", "3", "--agreement_states", "4")]
    result = bench.main(argv)
    (run,) = result["conditions"]["bf16"]["seeds"]
    assert run["seed"] == 3 and run["test_seeds"] == [1_000_000, 1_000_001]
    # RICOL_TRL_PRECISION=bf16 reached the run; the condition keeps the update in fp32 (--bf16 false)
    assert run["run_precision"] == {"acting": "bf16", "critic": "bf16", "update": "fp32"}
    assert set(run["test_success"]) == {"fp32", "bf16"} and run["training_success"] and run["train_seconds"] > 0
    for precision in ("fp32", "bf16"):
        summary = json.loads((tmp_path / f"w/bf16/seed3/eval_test_{precision}/summary.json").read_text())
        assert summary["precision"] == precision and summary["seeds"] == [1_000_000, 1_000_001]
        assert summary["envs"] == ["babyai/goto"]   # the config's environment, trained and evaluated
    stamp = (tmp_path / "w/bf16/seed3/summary.json").stat().st_mtime
    again = bench.main(argv)   # finished runs are kept, not trained again
    assert (tmp_path / "w/bf16/seed3/summary.json").stat().st_mtime == stamp
    assert again["conditions"] == result["conditions"]


def test_fresh_block_resumes_an_interrupted_training_from_its_checkpoint(tmp_path):
    bench = load_benchmark("learning/fresh_block")
    argv = ["--model", "tiny", "--seeds", "0", "--episodes", "2", "--conditions", "fp32", "--eval-precisions", "fp32",
            "--workdir", str(tmp_path / "w"), "--output", str(tmp_path / "report.json")]
    argv += [f"--train-arg={flag}" for flag in ("--num_iterations", "2", "--episodes_per_iteration", "2", "--num_envs", "2",
                                               "--max_episode_steps", "3", "--agreement_states", "0")]
    bench.main(argv)
    run = tmp_path / "w/fp32/seed0"
    checkpoints = sorted(run.glob("checkpoint-*"))
    assert len(checkpoints) == 1   # saved every 5 steps, one kept
    rows = sorted((run / "trajectories").iterdir())
    assert [r.name for r in rows] == ["iteration-0000", "iteration-0001"]
    stamps = [r.stat().st_mtime for r in rows]
    # as if the training had been killed before it finished: no summary, no evaluation yet
    (run / "summary.json").unlink()
    for folder in run.glob("eval_test_*"):
        import shutil

        shutil.rmtree(folder)
    bench.main(argv)
    # it resumed: the saved iterations were kept, not moved aside and played again
    assert not list(run.glob("trajectories-previous-*"))
    assert [r.stat().st_mtime for r in sorted((run / "trajectories").iterdir())] == stamps
    assert (run / "summary.json").exists() and (run / "eval_test_fp32/summary.json").exists()


@pytest.mark.slow
def test_loop_escape_evaluates_each_adapter_and_the_untrained_model_both_ways_and_resumes(tmp_path):
    fresh_block, bench = load_benchmark("learning/fresh_block"), load_benchmark("learning/loop_escape")
    train = ["--model", "tiny", "--seeds", "0,1", "--episodes", "2", "--conditions", "fp32", "--eval-precisions", "fp32",
             "--workdir", str(tmp_path / "w"), "--output", str(tmp_path / "fb.json")]
    train += [f"--train-arg={flag}" for flag in ("--num_iterations", "1", "--episodes_per_iteration", "2", "--num_envs",
                                                "2", "--max_episode_steps", "3", "--agreement_states", "4")]
    fresh_block.main(train)
    argv = ["--model", "tiny", "--env", "babyai/goto", "--runs", str(tmp_path / "w/fp32"), "--seeds", "0,1",
            "--episodes", "2", "--precision", "fp32", "--output", str(tmp_path / "le.json")]
    result = bench.main(argv)
    assert [s["seed"] for s in result["seeds"]] == [0, 1] and set(result["untrained"]) == {"greedy", "loop_escape"}
    for seed in (0, 1):
        plain = json.loads((tmp_path / f"w/fp32/seed{seed}/eval_test_fp32/summary.json").read_text())
        escape = json.loads((tmp_path / f"w/fp32/seed{seed}/eval_test_fp32_loop_escape/summary.json").read_text())
        assert escape["loop_escape"] and not plain.get("loop_escape") and escape["adapter"] == plain["adapter"]
        assert escape["seeds"] == [1_000_000, 1_000_001]
    untrained = json.loads((tmp_path / "w/fp32/untrained_babyai_goto/eval_test_fp32_loop_escape/summary.json").read_text())
    assert untrained["adapter"] is None and untrained["loop_escape"]
    assert result["summary"]["loop_escape"]["rates"] == [s["loop_escape"]["success"] for s in result["seeds"]]
    assert "paired_loop_escape_minus_greedy" in result
    stamp = (tmp_path / "w/fp32/seed1/eval_test_fp32_loop_escape/summary.json").stat().st_mtime
    assert bench.main(argv)["seeds"] == result["seeds"]   # finished evaluations are kept
    assert (tmp_path / "w/fp32/seed1/eval_test_fp32_loop_escape/summary.json").stat().st_mtime == stamp


def test_fresh_block_pairs_conditions_by_the_seeds_both_evaluated():
    paired = load_benchmark("learning/fresh_block").paired_differences
    seeds = lambda rates: [{"seed": s, "test_success": {"bf16": r}} for s, r in rates.items()]  # noqa: E731
    table = {"bf16": {"seeds": seeds({0: 0.6, 1: 0.9, 2: 0.86})},
             "bf16_update_bf16": {"seeds": seeds({0: 0.5, 1: 0.9, 3: 0.2})}}   # seeds 2 and 3 unpaired
    result = paired(table, ["bf16", "fp32"])
    (entry,) = result["bf16_update_bf16 - bf16"].values()
    assert list(result["bf16_update_bf16 - bf16"]) == ["acting_bf16"]   # nothing was evaluated in fp32
    assert entry["seeds"] == [0, 1] and entry["differences"] == pytest.approx([-0.1, 0.0])
    assert entry["mean"] == pytest.approx(-0.05) and entry["t_interval"][0] < -0.05 < entry["t_interval"][1]
    assert paired({"bf16": table["bf16"]}, ["bf16"]) == {}   # one condition: nothing to pair


def test_babyai_solution_lengths_measures_every_task_against_both_caps(tmp_path):
    out = tmp_path / "lengths.json"
    report = load_benchmark("signal/babyai_solution_lengths").main(["--episodes", "3", "--output", str(out)])
    assert json.loads(out.read_text()) == report
    assert set(report["tasks"]) == {"goto", "pickup", "open", "putnext", "pick_up_seq_go_to"}
    for row in report["tasks"].values():
        assert row["episodes"] == 3 and row["unsolved_by_planner"] == 0
        assert 1 <= row["median"] <= row["max"] <= row["env_cap"]   # every mission takes at least one action
        assert 0.0 <= row["within_training_cap"] <= row["within_env_cap"] == 1.0


def test_target_label_mass_reads_what_pi_star_puts_on_the_named_action():
    import math

    import datasets

    bench = load_benchmark("signal/target_label_mass")
    actions = ["turn left", "turn right", "go forward"]
    rows = datasets.Dataset.from_list([
        # named "go forward": pi_k 0.1 -> pi* 0.7, its argmax
        {"actions": actions, "feedback_action": ["go forward"], "train_weights": [0.2, 0.1, 0.7],
         "logprobs_policy": [math.log(0.6), math.log(0.3), math.log(0.1)]},
        # named "turn left": pi_k 0.2 -> pi* 0.3, not its argmax
        {"actions": actions, "feedback_action": ["turn left"], "train_weights": [0.3, 0.6, 0.1],
         "logprobs_policy": [math.log(0.2), math.log(0.7), math.log(0.1)]},
        {"actions": actions, "feedback_action": [""], "train_weights": [0.2, 0.3, 0.5],   # no label
         "logprobs_policy": [math.log(0.2), math.log(0.3), math.log(0.5)]},
    ])
    mass = bench.iteration_mass(rows)
    assert (mass["rows"], mass["labelled"], mass["unlabelled"]) == (3, 2, 1)
    assert mass["by_label"]["go forward"] == {"n": 1, "policy_mass": 0.1, "target_mass": 0.7, "target_argmax_is_label": 1.0}
    assert mass["by_label"]["turn left"]["target_argmax_is_label"] == 0.0
    assert mass["target_mass_on_label"] == 0.5 and mass["target_argmax_is_label"] == 0.5
    # with the reference critic's scores: its probability of the named action without and with the feedback
    critic_rows = rows.add_column("logprobs_base", [[math.log(0.5), math.log(0.3), math.log(0.2)]] * 3).add_column(
        "logprobs_icl", [[[math.log(0.1), math.log(0.1), math.log(0.8)]]] * 3).add_column(
        "action_played", ["turn left", "go forward", "turn left"])
    named = bench.iteration_mass(critic_rows)["by_label"]["go forward"]
    assert (named["base_mass"], named["critic_mass_with_feedback"]) == (0.2, 0.8)
    assert bench.iteration_mass(critic_rows)["actions_taken"] == {"turn left": 2, "go forward": 1}
    assert "base_mass" not in mass["by_label"]["go forward"] and mass["actions_taken"] is None
    assert mass["after_three_left_turns"] is None    # no episode_id / step columns


def test_target_label_mass_counts_the_labels_of_steps_after_three_left_turns():
    import datasets

    bench = load_benchmark("signal/target_label_mass")
    # episode "a" (rows out of order): four left turns, then forward; episode "b": two turns only
    played = {"a": ["turn left"] * 4 + ["go forward", "turn left"], "b": ["turn left", "turn left", "go forward"]}
    labels = {"a": ["turn left", "turn left", "go forward", "turn left", "", "turn left"],
              "b": ["turn left"] * 3}
    rows = [{"episode_id": e, "step": t, "action_played": a, "feedback_action": [labels[e][t]]}
            for e in played for t, a in enumerate(played[e])]
    census = bench.labels_after_left_turns(datasets.Dataset.from_list(rows[::-1]))
    # after three turns: a's steps 3 (labelled "turn left") and 4 (no label); the run resets after forward
    assert census == {"steps": 2, "labelled": {"": 1, "turn left": 1}}
    assert bench.labels_after_left_turns(datasets.Dataset.from_list(rows), turns=1)["steps"] == 6


def test_greedy_episodes_counts_where_babaisai_and_carrying_episodes_stopped(tmp_path):
    import datasets

    bench = load_benchmark("signal/greedy_episodes")
    level = "Active rules:\nball is win\nbaba is you\n\nObjects on the map:\nrule `ball` 2 steps up\n"

    def steps(episode, mission, observations, actions, success, carried=()):
        return [{"episode_id": episode, "step": t, "mission": mission, "observation": o,
                 "next_observation": ("You carry a red ball\n" if t in carried else "") + o, "action": a,
                 "episode_success": success} for t, (o, a) in enumerate(zip(observations, actions))]

    baba = (steps("a", "win the level", [level + "ball 1 step up", level + "ball 1 step up"], ["up", "down"], False)
            + steps("b", "win the level", [level + "ball 2 steps down"], ["down"], True)
            + steps("c", "win the level", [level + "ball 1 step to the left"] * 3, ["left", "up", "left"], False))
    report = bench.census(datasets.Dataset.from_list(baba[::-1]))   # rows out of order
    assert report["by_win_object_side"] == {"above": {"episodes": 1, "success": 0, "first up": 1},
                                            "below": {"episodes": 1, "success": 1, "first down": 1},
                                            "same row": {"episodes": 1, "success": 0, "first left": 1}}
    # "a" ends by undoing its move (up, down); "c" does not
    assert (report["success"], report["failures"], report["failures_ending_in_a_two_cycle"]) == (1, 2, 1)
    mission = "put the red ball next to the green key"
    carry = (steps("p", mission, ["a wall"] * 3, ["pick up", "go forward", "drop"], True, carried=(0, 1))
             + steps("q", mission, ["a wall"] * 2, ["turn left", "turn left"], False)
             + steps("r", "put the blue box next to the red ball", ["a wall"], ["pick up"], False, carried=(0,)))
    assert bench.census(datasets.Dataset.from_list(carry)) == {
        "episodes": 3, "carried the mission's object": 1, "carried anything": 2, "pressed drop": 1, "success": 1}
    # the command line: a missing evaluation names the seed; a report lists each seed's census
    runs = tmp_path / "fp32"
    datasets.Dataset.from_list(carry).save_to_disk(str(runs / "seed0" / "eval_test_fp32" / "trajectories"))
    assert bench.main(["--runs", str(runs), "--seeds", "0", "--output", str(tmp_path / "out.json")]) == 0
    assert json.loads((tmp_path / "out.json").read_text())["seeds"]["0"]["pressed drop"] == 1
    with pytest.raises(SystemExit):
        bench.main(["--runs", str(runs), "--seeds", "0,1"])


def test_fresh_block_merges_an_earlier_reports_seeds_only_when_it_describes_the_same_runs(tmp_path):
    bench = load_benchmark("learning/fresh_block")
    flags = ["--train-arg=--advantage_estimator", "--train-arg=labels"]
    earlier = {"config": "examples/x.yaml", "env": "babyai/open", "test_block": [1_000_000, 1_000_099],
               "command": "python benchmarks/learning/fresh_block.py --report-only " + " ".join(flags) + " --note a note",
               "conditions": {"fp32": {"seeds": [{"seed": 2, "test_success": {"fp32": 0.92}},
                                                 {"seed": 7, "test_success": {"fp32": 0.5}}]}}}
    path = tmp_path / "earlier.json"
    path.write_text(json.dumps(earlier))
    argv = ["--report-only", "--config", "examples/x.yaml", "--env", "babyai/open", "--conditions", "fp32",
            "--eval-precisions", "fp32", "--seeds", "0,2", "--workdir", str(tmp_path / "none"),
            "--output", str(tmp_path / "r.json"), "--merge", str(path), *flags]
    result = bench.main(argv)
    (record,) = result["conditions"]["fp32"]["seeds"]   # seed 7 is not asked for; seed 0 has no run anywhere
    assert record["seed"] == 2 and record["from"] == str(path) and record["test_success"] == {"fp32": 0.92}
    assert result["conditions"]["fp32"]["acting_fp32"]["pooled"]["rate"] == pytest.approx(0.92)
    with pytest.raises(ValueError, match="train_args"):   # other flags: other runs, not merged
        bench.main(argv[:-2] + ["--train-arg=--advantage_estimator", "--train-arg=ricol"])
    with pytest.raises(ValueError, match="env"):
        bench.main([a if a != "babyai/open" else "babyai/goto" for a in argv])
    # the same flags recorded the other way argparse takes a value that is not a flag itself
    spaced = dict(earlier, command=earlier["command"].replace("--train-arg=labels", "--train-arg labels"))
    path.write_text(json.dumps(spaced))
    assert bench.main(argv)["conditions"]["fp32"]["seeds"][0]["seed"] == 2


def test_reflector_accuracy_reads_an_llm_reflectors_answers_into_the_same_comparison(tmp_path, monkeypatch):
    import re

    from fake_openai import FakeOpenAI

    from ricol_trl.reflectors import HINDSIGHT_TEMPLATE, BabyAITrajectoryReflector

    bench = load_benchmark("signal/trajectory_reflector_accuracy")
    args = ("babyai/goto", 3, 12, bench.SEED)
    scripted = bench.measure(*args)
    assert scripted["labelled"]["hits"] > 0 and scripted["accuracy"]["rate"] > scripted["chance_accuracy"] > 0
    assert "pose_errors" in scripted and "answers" not in scripted
    # a stand-in model on a real HTTP server that answers the hindsight prompt with the trajectory
    # reflector's own labels: read back, it must score exactly what the reflector scores
    groups = bench.play(*args)
    labels = BabyAITrajectoryReflector().reflect(groups)

    def answer(messages):
        user = messages[-1]["content"]
        first, last = map(int, re.search(r"For every step from (\d+) to (\d+)", user).groups())
        for rows, reflections in zip(groups, labels):
            if HINDSIGHT_TEMPLATE.trajectory(rows[first:]) in user:
                return "\n".join(f"Step {k}: {reflections[k].recommended_action or 'unknown'}" for k in range(first, last + 1))
        raise AssertionError("the prompt shows no episode of the benchmark")

    monkeypatch.setenv("OPENAI_API_KEY", "sk-test")
    with FakeOpenAI() as server:
        server.mode, server.respond = "model", answer
        llm = bench.measure(*args, reflector=bench.make_llm_reflector("openai", reflector_model="stand-in", base_url=server.url))
        assert len(server.requests) == 3   # one request per episode
        server.respond = lambda messages: "I am not sure."
        unsure = bench.measure(*args, reflector=bench.make_llm_reflector("openai", reflector_model="stand-in", base_url=server.url))
    for key in ("labelled", "accuracy"):
        assert llm[key] == scripted[key]
    assert llm["chance_accuracy"] == scripted["chance_accuracy"]
    assert "pose_errors" not in llm and llm["answers"][0].startswith("Step 0: ")
    assert unsure["labelled"]["hits"] == 0 and unsure["answers"] == ["I am not sure."] * 2
    # the command line: HFReflector on a tiny model runs end to end; openai needs a model name
    report = run_benchmark("signal/trajectory_reflector_accuracy", ["--reflector", "self", "--model", "tiny", "--envs",
                           "babyai/goto", "--episodes", "2", "--also", "", "--max-episode-steps", "4"], tmp_path)
    assert report["reflector"]["kind"] == "self" and report["results"][0]["steps"] == 8
    with pytest.raises(SystemExit):
        bench.main(["--reflector", "openai", "--output", str(tmp_path / "x.json")])
