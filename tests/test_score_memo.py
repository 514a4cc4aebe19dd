"""The score memo: a state scored again by the same function is read back, never by another
function (a weight change, an optimizer step that bumps no version counter, the adapter on or
off), the same numbers as scoring afresh, bounded, saved and loaded; and in the trainer: the
reference critic reuses the rollout's scores at the first iteration, a resumed run reads the
memo back, and the saved rows equal a run without it."""

from __future__ import annotations

from pathlib import Path

import datasets
import pytest
import torch
from peft import LoraConfig, get_peft_model
from precision_tolerance import RUN_PRECISION, assert_close
from test_trainer import config, trainer_for

from ricol_trl.models import make_tiny_model
from ricol_trl.scoring import ActionScorer, FunctionFingerprint, ScoreMemo

pytestmark = pytest.mark.precision   # CI runs this file under fp32 and bf16

ACTIONS = ["go forward", "turn left", "turn right", "pick up"]


def prompts(n: int, distinct: int) -> list[list[dict]]:
    return [[{"role": "user", "content": f"You see a key {i % distinct} steps ahead."}] for i in range(n)]


@pytest.fixture
def adapted():
    model, tokenizer = make_tiny_model(seed=0)
    return get_peft_model(model, LoraConfig(r=4, lora_alpha=8, target_modules="all-linear", lora_dropout=0.0)), tokenizer


def nudge_adapter(model, by: float = 0.05) -> None:
    with torch.no_grad():
        for name, p in model.named_parameters():
            if "lora_B" in name:
                p.add_(by)


def test_a_memo_hit_returns_what_scoring_afresh_computes(adapted):
    model, tokenizer = adapted
    memo = ScoreMemo()
    scorer = ActionScorer(model, tokenizer, memo=memo, precision=RUN_PRECISION)
    fresh = ActionScorer(model, tokenizer, precision=RUN_PRECISION)
    batch = prompts(8, distinct=3)
    first = scorer.score(batch, ACTIONS)
    # each distinct state of a call runs once; its repeats are hits
    assert (memo.misses, memo.hits, len(memo)) == (3, 5, 3)
    forwards = scorer.stats["tokens_forwarded"]
    again = scorer.score(batch[::-1], ACTIONS)
    assert scorer.stats["tokens_forwarded"] == forwards   # nothing ran
    assert memo.hits == 13
    assert torch.equal(again.logprobs, first.logprobs.flip(0))
    expected = fresh.score(batch, ACTIONS)
    assert_close(first.logprobs, expected.logprobs, fp32=1e-5)
    assert_close(first.sequence_logprobs, expected.sequence_logprobs, fp32=1e-5)
    for got, want in zip(first.token_logprobs, expected.token_logprobs):
        for a, b in zip(got, want):
            assert_close(a, b, fp32=1e-5)
    # a different action set is a different entry
    scorer.score(batch[:1], ACTIONS[:2])
    assert memo.misses == 4
    # logits are never memoised: return_logits scores (and leaves the counts alone)
    scorer.score(batch[:2], ACTIONS, return_logits=True)
    assert (memo.misses, memo.hits) == (4, 13)


def test_another_function_misses_the_memo(adapted):
    model, tokenizer = adapted
    memo = ScoreMemo()
    scorer = ActionScorer(model, tokenizer, memo=memo, precision=RUN_PRECISION)
    batch = prompts(3, distinct=3)
    scorer.score(batch, ACTIONS)
    start = scorer.function_fingerprint()
    # a fresh LoRA adds exactly zero: with the adapter off the function is the same
    with model.disable_adapter():
        assert scorer.function_fingerprint() == start
        scorer.score(batch, ACTIONS)
    assert memo.misses == 3 and memo.hits == 3
    # a changed adapter is another function; with the adapter off it is the base again
    nudge_adapter(model)
    changed = scorer.function_fingerprint()
    assert changed != start
    moved = scorer.score(batch, ACTIONS)
    assert memo.misses == 6
    with model.disable_adapter():
        assert scorer.function_fingerprint() == start
    # another temperature or precision is another function too
    assert ActionScorer(model, tokenizer, temperature=0.5).function_fingerprint() != ActionScorer(model, tokenizer).function_fingerprint()
    assert ActionScorer(model, tokenizer, precision="bf16").function_fingerprint() != ActionScorer(model, tokenizer).function_fingerprint()
    assert_close(moved.logprobs, ActionScorer(model, tokenizer, precision=RUN_PRECISION).score(batch, ACTIONS).logprobs, fp32=1e-5)


def test_a_fused_optimizer_step_is_seen_although_it_bumps_no_version_counter(adapted):
    model, tokenizer = adapted
    scorer = ActionScorer(model, tokenizer, memo=ScoreMemo())
    nudge_adapter(model)   # B != 0, so the adapter's step changes the function
    before = scorer.function_fingerprint()
    trainable = [p for p in model.parameters() if p.requires_grad]
    versions = [p._version for p in trainable]
    optimizer = torch.optim.AdamW(trainable, lr=0.1, fused=True)
    for p in trainable:
        p.grad = torch.ones_like(p)
    optimizer.step()
    assert [p._version for p in trainable] == versions   # what makes version counters unusable here
    assert scorer.function_fingerprint() != before


def test_a_frozen_weight_changed_in_place_is_another_function():
    model, tokenizer = make_tiny_model(seed=0)
    for p in model.parameters():
        p.requires_grad_(False)
    fingerprint = FunctionFingerprint(model)
    before = fingerprint()
    with torch.no_grad():
        next(model.parameters())[0, 0] += 1.0
    assert fingerprint() != before


def test_the_memo_is_bounded_and_survives_a_save_and_a_load(tmp_path, adapted):
    model, tokenizer = adapted
    memo = ScoreMemo(max_entries=4)
    scorer = ActionScorer(model, tokenizer, memo=memo)
    scores = scorer.score(prompts(6, distinct=6), ACTIONS)
    assert len(memo) == 4   # the two least recently used went
    memo.save(tmp_path / "memo.bin")
    loaded = ScoreMemo(max_entries=10)
    assert loaded.load(tmp_path / "memo.bin") == 4
    again = ActionScorer(model, tokenizer, memo=loaded).score(prompts(6, distinct=6)[2:], ACTIONS)
    assert loaded.hits == 4 and loaded.misses == 0
    assert torch.equal(again.logprobs, scores.logprobs[2:])
    assert ScoreMemo().load(tmp_path / "absent.bin") == 0
    data = (tmp_path / "memo.bin").read_bytes()
    (tmp_path / "cut.bin").write_bytes(data[:-3])
    with pytest.raises(ValueError, match="truncated"):
        ScoreMemo().load(tmp_path / "cut.bin")
    (tmp_path / "other.bin").write_bytes(b"not a memo")
    with pytest.raises(ValueError, match="not a ricol-trl score memo"):
        ScoreMemo().load(tmp_path / "other.bin")
    with pytest.raises(ValueError, match="max_entries"):
        ScoreMemo(max_entries=0)


def rows_of(out: Path, iteration: int) -> datasets.Dataset:
    return datasets.load_from_disk(str(out / "trajectories" / f"iteration-{iteration:04d}" / "rows"))


def test_the_reference_critic_reads_the_rollouts_scores_and_a_resume_reads_the_memo(tmp_path):
    with_memo = trainer_for(tmp_path / "memo", icl_scorer="reference", num_iterations=2, updates_per_iteration=None)
    with_memo.train()
    without = trainer_for(tmp_path / "plain", icl_scorer="reference", num_iterations=1, updates_per_iteration=None,
                          score_memo_size=0)
    without.train()
    records = with_memo.iteration_records()
    rows = rows_of(tmp_path / "memo" / "out", 0)
    # iteration 0: the fresh adapter is the base, so every plain prompt the critic scores is the
    # rollout's (a hit); only the prompts with feedback are scored
    assert records[0]["score_memo/hits"] >= len(rows)
    assert records[0]["score_memo/misses"] > 0
    assert "score_memo/hits" not in without.iteration_records()[0]
    # the same rows and scores as the run without a memo
    plain = rows_of(tmp_path / "plain" / "out", 0)
    assert rows["action"] == plain["action"]
    for column in ("logprobs_base", "logprobs_icl", "train_weights"):
        assert_close(torch.tensor(rows[column]), torch.tensor(plain[column]), fp32=1e-5)
    # the memo is saved with the run; a trainer started on the folder (a resume) reads it back
    saved = tmp_path / "memo" / "out" / "score_memo-rank0.bin"
    assert saved.exists()
    resumed = trainer_for(tmp_path / "memo", icl_scorer="reference", num_iterations=2, updates_per_iteration=None)
    assert len(resumed.score_memo) == len(with_memo.score_memo)
    hits = resumed.score_memo.hits
    with resumed.model.disable_adapter():   # the critic's plain prompts of iteration 1 are known
        resumed.scorer.score(rows_of(tmp_path / "memo" / "out", 1)["prompt"], rows_of(tmp_path / "memo" / "out", 1)["actions"])
    assert resumed.score_memo.hits - hits == len(rows_of(tmp_path / "memo" / "out", 1))
    with pytest.raises(ValueError, match="score_memo_size"):
        config(tmp_path, score_memo_size=-1)
