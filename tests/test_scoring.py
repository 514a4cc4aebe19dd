"""ActionScorer. The scorers here are fp32 (the default) unless they say otherwise; the method
equivalences (packed / cache_copy / naive / kept prompts) run in the test run's precision
(``RUN_PRECISION``: CI runs them in fp32 and in bf16) with tolerances from
``precision_tolerance``."""

import math

import pytest
import torch

from ricol_trl.models import make_tiny_model
from ricol_trl.prompts import build_conversation, build_messages, with_feedback
from ricol_trl.scoring import (
    CONVERSATION_CACHES,
    ActionScorer,
    completion_suffix,
    conversation_cache,
    encode_prompt,
    pack_continuations,
    pack_states,
)

from precision_tolerance import RUN_PRECISION, assert_close, tolerance

pytestmark = pytest.mark.precision   # CI runs this file under fp32 and bf16

ACTIONS = ["turn left", "turn right", "go forward", "pick up", "drop", "toggle"]
INSTRUCTION = (
    "You are an agent in a grid world.\nActions:\n- turn left\n- turn right\n- go forward\n"
    "- pick up\n- drop\n- toggle\nTips: be quick.\nYour goal: go to the red ball."
)


def make_prompts(n=5, mission_variety=False):
    prompts = []
    for i in range(n):
        instruction = INSTRUCTION.replace("red ball", f"blue key {i}") if mission_variety and i % 2 else INSTRUCTION
        history = [(f"a wall {j + 1} steps left", ACTIONS[j % 6]) for j in range(i)]
        prompts.append(build_messages(instruction, f"a wall {i} steps forward\na red ball 1 step left", history,
                                      history_window=2))
    return prompts


@pytest.fixture(scope="module", params=["llama", "qwen2"])
def tiny(request):
    return make_tiny_model(request.param, seed=3)


def naive_reference(model, tokenizer, prompt, action, precision="fp32"):
    """Score one action the obvious way: the full sequence, no cache, no batching."""
    prompt_ids = encode_prompt(tokenizer, prompt)
    completion = tokenizer(action + completion_suffix(tokenizer), add_special_tokens=False)["input_ids"]
    ids = torch.tensor([prompt_ids + completion])
    with torch.no_grad(), ActionScorer(model, tokenizer, precision=precision).autocast():
        logits = model(input_ids=ids).logits[0]
    logprobs = torch.log_softmax(logits.float(), -1)
    return sum(logprobs[len(prompt_ids) - 1 + j, t].item() for j, t in enumerate(completion))


@pytest.mark.parametrize("method", ["packed", "cache_copy", "naive"])
def test_methods_equal_unbatched_reference(tiny, method):
    model, tokenizer = tiny
    # longest first: the scorer sorts by length internally and must return input order
    prompts = make_prompts(5, mission_variety=True)[::-1]
    scores = ActionScorer(model, tokenizer, method=method, batch_size=3, min_extension=1,
                          precision=RUN_PRECISION).score(prompts, ACTIONS)
    for b, prompt in enumerate(prompts):
        for k, action in enumerate(ACTIONS):
            expected = naive_reference(model, tokenizer, prompt, action, RUN_PRECISION)
            assert scores.sequence_logprobs[b, k].item() == pytest.approx(expected, abs=tolerance(1e-5, scale=abs(expected)))


def test_packed_equals_naive_and_renormalises(tiny):
    model, tokenizer = tiny
    prompts = make_prompts(7)
    packed = ActionScorer(model, tokenizer, method="packed", batch_size=4, precision=RUN_PRECISION).score(prompts, ACTIONS)
    naive = ActionScorer(model, tokenizer, method="naive", batch_size=5, precision=RUN_PRECISION).score(prompts, ACTIONS)
    assert_close(packed.sequence_logprobs, naive.sequence_logprobs, fp32=1e-5)
    assert_close(packed.logprobs, naive.logprobs, fp32=1e-5)
    assert torch.allclose(packed.probs.sum(-1), torch.ones(len(prompts)), atol=1e-6)   # renormalised in fp32
    for b in range(len(prompts)):
        for k in range(len(ACTIONS)):
            assert_close(packed.token_logprobs[b][k], naive.token_logprobs[b][k], fp32=1e-5)
            assert packed.token_logprobs[b][k].sum().item() == pytest.approx(packed.sequence_logprobs[b, k].item(), abs=1e-6)


def test_pack_states_folds_segments_into_rows_within_the_budget():
    tails = [[5, 6, 7], [8, 9], [10, 11, 12, 13], [14]]
    actions = [[[1], [2, 3]]] * 4      # segments of 6, 5, 7 and 4 tokens
    packed = pack_states(tails, actions, offset=2, fold_tokens=12)
    # greedy in order: 6 + 5 = 11 <= 12, then 7 + 4 = 11
    assert packed.row_of == [0, 0, 1, 1] and tuple(packed.input_ids.shape) == (2, 11)
    assert packed.input_ids[0].tolist() == [5, 6, 7, 1, 2, 3, 8, 9, 1, 2, 3]
    # the second state of row 0 starts at 6: positions restart after the prefix, predictors are in-row
    assert packed.positions[0, 6:].tolist() == [2, 3, 4, 4, 5]
    assert packed.predictors[1] == [[7], [7, 9]] and packed.targets[1] == [[1], [2, 3]]
    allowed = packed.allowed[0]
    assert allowed[:, :2].all()                                   # everyone sees the shared prefix
    assert not allowed[6:, 2:8].any() and not allowed[:6, 8:].any()   # segments never see each other
    assert allowed[8, 2 + 6 : 2 + 8].all() and not allowed[8, 2 + 9 : 2 + 11].any()   # "1" sees its prompt only
    assert not allowed[3, 2 + 10]
    # a state longer than the budget gets a row of its own; 0 gives one row per state, as before
    alone = pack_states(tails, actions, fold_tokens=5)
    assert alone.row_of == [0, 1, 2, 3] and tuple(alone.input_ids.shape) == (4, 7)
    assert alone.allowed[3, 4:].sum(-1).tolist() == [1, 1, 1] and alone.allowed[3, 5, 5]   # padding sees itself
    unfolded = pack_states(tails, actions, offset=2)
    assert unfolded.row_of == [0, 1, 2, 3]
    assert all(torch.equal(a, b) for a, b in zip(pack_continuations(tails, actions, offset=2)[:3], unfolded[:3]))


@pytest.mark.parametrize("fold_tokens", [0, 64, 100_000])
def test_folded_rows_score_like_one_row_per_state(tiny, fold_tokens):
    model, tokenizer = tiny
    prompts = make_prompts(6, mission_variety=True)
    scores = ActionScorer(model, tokenizer, batch_size=6, min_extension=1, fold_tokens=fold_tokens,
                          precision=RUN_PRECISION).score(prompts, ACTIONS, return_logits=True)
    naive = ActionScorer(model, tokenizer, method="naive", precision=RUN_PRECISION).score(prompts, ACTIONS, return_logits=True)
    assert_close(scores.sequence_logprobs, naive.sequence_logprobs, fp32=1e-5)
    for b in range(len(prompts)):
        for k in range(len(ACTIONS)):
            assert_close(scores.token_logits[b][k], naive.token_logits[b][k], fp32=1e-4)
    with pytest.raises(ValueError, match="fold_tokens"):
        ActionScorer(model, tokenizer, fold_tokens=-1)


def test_pack_states_runs_a_groups_shared_trunk_once():
    # two prompts sharing [5, 6, 7] (the observation) and differing after it (feedback or not)
    tails = [[5, 6, 7, 8], [5, 6, 7, 20, 21, 8], [30, 8]]
    actions = [[[1], [2, 3]], [[1], [2, 3]], [[1]]]
    packed = pack_states(tails, actions, offset=2, groups=[[0, 1], [2]])
    assert packed.row_of == [0, 0, 1]
    # the trunk once, then each branch with its continuations
    assert packed.input_ids[0].tolist() == [5, 6, 7, 8, 1, 2, 3, 20, 21, 8, 1, 2, 3]
    assert packed.positions[0].tolist() == [2, 3, 4, 5, 6, 6, 7, 5, 6, 7, 8, 8, 9]
    assert packed.predictors[0] == [[3], [3, 5]] and packed.predictors[1] == [[9], [9, 11]]
    seen = packed.allowed[0, :, 2:]
    assert seen[9, :3].all() and not seen[9, 3:7].any() and seen[9, 7:10].all()   # branch 2 sees the trunk, not branch 1
    assert seen[11].nonzero().flatten().tolist() == [0, 1, 2, 7, 8, 9, 11]        # "2" of branch 2: trunk, its prompt, itself
    assert seen[4].nonzero().flatten().tolist() == [0, 1, 2, 3, 4]               # "1" of branch 1
    with pytest.raises(ValueError, match="exactly once"):
        pack_states(tails, actions, groups=[[0, 1]])


def test_a_prompt_and_its_feedback_version_share_their_observation_in_one_call(tiny):
    model, tokenizer = tiny
    plain = make_prompts(4, mission_variety=True)
    with_fb = [with_feedback(p, f"'{ACTIONS[i]}' is the best action here.") for i, p in enumerate(plain)]
    prompts = plain + with_fb
    shared = ActionScorer(model, tokenizer, precision=RUN_PRECISION, batch_size=8)
    apart = ActionScorer(model, tokenizer, precision=RUN_PRECISION, batch_size=8, share_trunks=False)
    one_call = shared.score(prompts, ACTIONS, return_logits=True)
    separately = apart.score(prompts, ACTIONS, return_logits=True)
    naive = ActionScorer(model, tokenizer, method="naive", precision=RUN_PRECISION).score(prompts, ACTIONS)
    assert_close(one_call.sequence_logprobs, naive.sequence_logprobs, fp32=1e-5)
    assert_close(one_call.sequence_logprobs, separately.sequence_logprobs, fp32=1e-5)
    for b in range(len(prompts)):
        for k in range(len(ACTIONS)):
            assert_close(one_call.token_logits[b][k], separately.token_logits[b][k], fp32=1e-4)
    # the observation ran once per state, not twice
    assert shared.stats["tokens_forwarded"] < apart.stats["tokens_forwarded"]
    assert one_call.rows(4, 8).actions == [ACTIONS] * 4 and one_call.rows(4, 8).logprobs.shape == (4, len(ACTIONS))
    with pytest.raises(ValueError, match="min_trunk"):
        ActionScorer(model, tokenizer, min_trunk=0)


def test_prefix_cache_reused_and_invalidated_by_weight_change():
    model, tokenizer = make_tiny_model(seed=1)
    scorer = ActionScorer(model, tokenizer, batch_size=8)
    prompts = make_prompts(4)
    first = scorer.score(prompts, ACTIONS)
    assert scorer.stats["prefix_misses"] == 1
    again = scorer.score(prompts, ACTIONS)
    assert scorer.stats["prefix_hits"] >= 1 and scorer.stats["prefix_misses"] == 1
    assert torch.equal(first.logprobs, again.logprobs)
    # An in-place weight update (what an optimizer step does) must not reuse stale keys/values.
    with torch.no_grad():
        for p in model.parameters():
            p.add_(0.05 * torch.randn_like(p))
    updated = scorer.score(prompts, ACTIONS)
    fresh = ActionScorer(model, tokenizer, method="naive").score(prompts, ACTIONS)
    assert torch.allclose(updated.sequence_logprobs, fresh.sequence_logprobs, atol=1e-5)
    assert not torch.allclose(updated.sequence_logprobs, first.sequence_logprobs, atol=1e-3)


def test_single_prompt_batches_reuse_but_do_not_store_prefix():
    model, tokenizer = make_tiny_model(seed=1)
    scorer = ActionScorer(model, tokenizer, batch_size=1)
    scorer.score(make_prompts(3), ACTIONS)
    assert len(scorer._prefix_cache) == 0
    scorer.batch_size = 8
    scorer.score(make_prompts(3), ACTIONS)
    assert len(scorer._prefix_cache) == 1
    scorer.batch_size = 1
    scores = scorer.score(make_prompts(2), ACTIONS)
    assert scorer.stats["prefix_hits"] >= 2 and len(scorer._prefix_cache) == 1
    reference = ActionScorer(model, tokenizer, method="naive").score(make_prompts(2), ACTIONS)
    assert torch.allclose(scores.sequence_logprobs, reference.sequence_logprobs, atol=1e-5)


def test_kept_prompts_score_growing_conversations_from_their_last_turn(tiny):
    model, tokenizer = tiny
    scorer = ActionScorer(model, tokenizer, prompt_cache_size=2, precision=RUN_PRECISION)
    reference = ActionScorer(model, tokenizer, method="naive", precision=RUN_PRECISION)
    # two conversations in lockstep, each turn extending the last one's messages
    histories = [[], []]
    for turn in range(3):
        conversations = [build_conversation(INSTRUCTION, f"a wall {turn + c} steps forward", histories[c]) for c in (0, 1)]
        before = scorer.stats["tokens_forwarded"]
        scores = scorer.score(conversations, ACTIONS)
        forwarded = scorer.stats["tokens_forwarded"] - before
        expected = reference.score(conversations, ACTIONS)
        assert_close(scores.sequence_logprobs, expected.sequence_logprobs, fp32=1e-5)
        for b in range(2):
            for k in range(len(ACTIONS)):
                assert_close(scores.token_logprobs[b][k], expected.token_logprobs[b][k], fp32=1e-5)
        continuations = 2 * sum(len(scorer.completion_ids(a)) for a in ACTIONS)
        full = sum(len(encode_prompt(tokenizer, c)) for c in conversations)
        if turn:    # only the new turns ran (plus the continuations), not the whole conversations
            assert forwarded - continuations < full / 2
        # one kept prompt per conversation: each turn replaces the one it extends
        assert len(scorer._prompt_cache) == 2
        for c in (0, 1):
            histories[c].append((f"a wall {turn + c} steps forward", ACTIONS[turn]))
    with pytest.raises(ValueError, match="prompt_cache_size needs method='packed'"):
        ActionScorer(model, tokenizer, method="naive", prompt_cache_size=2)


@pytest.mark.parametrize("mode", CONVERSATION_CACHES)
def test_kept_prompts_are_invalidated_by_a_weight_change(mode):
    model, tokenizer = make_tiny_model(seed=1)
    scorer = ActionScorer(model, tokenizer, prompt_cache_size=4, conversation_cache=mode)
    first = build_conversation(INSTRUCTION, "a wall 2 steps forward")
    scorer.score([first], ACTIONS)
    with torch.no_grad():
        for p in model.parameters():
            p.add_(0.05 * torch.randn_like(p))
    longer = build_conversation(INSTRUCTION, "a ball", [("a wall 2 steps forward", "go forward")])
    scores = scorer.score([longer], ACTIONS)
    expected = ActionScorer(model, tokenizer, method="naive").score([longer], ACTIONS)
    assert torch.allclose(scores.sequence_logprobs, expected.sequence_logprobs, atol=1e-5)


def test_in_place_and_copied_conversation_caches_score_like_the_plain_scorer(tiny):
    model, tokenizer = tiny
    kept = {mode: ActionScorer(model, tokenizer, prompt_cache_size=2, conversation_cache=mode, precision=RUN_PRECISION)
            for mode in CONVERSATION_CACHES}
    plain = ActionScorer(model, tokenizer, precision=RUN_PRECISION)
    histories = {0: [], 1: []}
    buffers = set()     # where conversation 0's first-layer keys live, turn after turn
    for turn in range(5):
        if turn == 2:   # conversation 1 ends and a new one, 2, takes its place (1's kept cache is evicted)
            histories = {0: histories[0], 2: []}
        conversations = {c: build_conversation(INSTRUCTION, f"a wall {turn + c} steps forward", history)
                         for c, history in histories.items()}
        expected = plain.score(list(conversations.values()), ACTIONS)
        for scorer in kept.values():
            # all live conversations in one call on even turns, one at a time (last first) on odd ones
            calls = [list(conversations)] if turn % 2 == 0 else [[c] for c in reversed(conversations)]
            for call in calls:
                scores = scorer.score([conversations[c] for c in call], ACTIONS)
                for j, c in enumerate(call):
                    b = list(conversations).index(c)
                    assert_close(scores.sequence_logprobs[j], expected.sequence_logprobs[b], fp32=1e-5)
                    for k in range(len(ACTIONS)):
                        assert_close(scores.token_logprobs[j][k], expected.token_logprobs[b][k], fp32=1e-5)
            assert len(scorer._prompt_cache) == 2       # one kept prompt per live conversation
        ids = encode_prompt(tokenizer, conversations[0])
        cache = next(v for (tokens, _), v in kept["in_place"]._prompt_cache.items() if tokens == tuple(ids))
        assert cache.length == len(ids)
        buffers.add(cache.layers[0].keys.data_ptr())
        for c in histories:
            histories[c].append((f"a wall {turn + c} steps forward", ACTIONS[turn]))
    # both kept modes ran the same tokens (each turn's new ones); in place, the buffers were
    # replaced only when full (doubling), not every turn
    assert kept["in_place"].stats["tokens_forwarded"] == kept["copy"].stats["tokens_forwarded"]
    assert len(buffers) <= 3
    with pytest.raises(ValueError, match="conversation_cache must be one of"):
        ActionScorer(model, tokenizer, prompt_cache_size=2, conversation_cache="shared")


def test_conversation_cache_grows_in_place_and_keeps_what_it_holds():
    keys = torch.randn(1, 2, 3, 4)
    cache = conversation_cache([(keys, -keys)])
    assert cache.length == 3
    more = torch.randn(1, 2, 5, 4)
    held, values = cache.update(more, -more, 0)       # past its capacity: doubled, contents kept
    assert torch.equal(held, torch.cat([keys, more], dim=2)) and torch.equal(values, -held)
    capacity, where = cache.layers[0].keys.shape[2], cache.layers[0].keys.data_ptr()
    assert capacity >= 8
    cache.truncate(4)               # positions 4.. are free again: the next update writes there
    last = torch.randn(1, 2, 1, 4)
    held, _ = cache.update(last, -last, 0)
    assert torch.equal(held, torch.cat([keys, more[:, :, :1], last], dim=2))
    assert cache.layers[0].keys.data_ptr() == where and cache.length == 5
    with pytest.raises(ValueError, match="cannot hold"):
        cache.truncate(6)


def test_temperature_and_per_state_action_sets(tiny):
    model, tokenizer = tiny
    prompts = make_prompts(2)
    sets = [ACTIONS[:2], ACTIONS]
    hot = ActionScorer(model, tokenizer, temperature=2.0).score(prompts, sets)
    assert hot.logprobs.shape == (2, 6)
    assert math.isinf(hot.logprobs[0, 2].item()) and hot.logprobs[0, 2] < 0
    assert hot.probs[0, :2].sum().item() == pytest.approx(1.0, abs=1e-6)
    # temperature divides logits: compare the first token of one action by hand
    prompt_ids = encode_prompt(tokenizer, prompts[1])
    with torch.no_grad():
        logits = model(input_ids=torch.tensor([prompt_ids])).logits[0, -1]
    first_token = hot.completion_ids[1][3][0]
    expected = torch.log_softmax(logits / 2.0, -1)[first_token].item()
    assert hot.token_logprobs[1][3][0].item() == pytest.approx(expected, abs=1e-5)
    naive = ActionScorer(model, tokenizer, temperature=2.0, method="naive").score(prompts, sets)
    assert torch.allclose(hot.sequence_logprobs[1], naive.sequence_logprobs[1], atol=1e-5)


def test_return_logits_match_logprobs(tiny):
    model, tokenizer = tiny
    scores = ActionScorer(model, tokenizer).score(make_prompts(2), ACTIONS, return_logits=True)
    logits = scores.token_logits[1][4]
    ids = torch.tensor(scores.completion_ids[1][4])
    recomputed = torch.log_softmax(logits, -1).gather(-1, ids[:, None]).squeeze(-1)
    assert torch.allclose(recomputed, scores.token_logprobs[1][4], atol=1e-6)
    assert logits.shape == (len(ids), model.config.vocab_size)


def test_completion_ids_end_with_eos(tiny):
    model, tokenizer = tiny
    scorer = ActionScorer(model, tokenizer)
    assert completion_suffix(tokenizer) == "<|im_end|>"
    assert scorer.completion_ids("drop")[-1] == tokenizer.eos_token_id
    no_end = ActionScorer(model, tokenizer, include_end=False)
    assert no_end.completion_ids("drop")[-1] != tokenizer.eos_token_id


def test_bf16_close_to_fp32():
    model, tokenizer = make_tiny_model(seed=2)
    prompts = make_prompts(3)
    fp32 = ActionScorer(model, tokenizer).score(prompts, ACTIONS)
    bf16 = ActionScorer(model, tokenizer, precision="bf16").score(prompts, ACTIONS)
    assert (fp32.logprobs - bf16.logprobs).abs().max().item() < 0.2


def test_eager_attention_gives_same_scores():
    model, tokenizer = make_tiny_model(seed=4)
    prompts = make_prompts(3)
    sdpa = ActionScorer(model, tokenizer).score(prompts, ACTIONS)
    model.config._attn_implementation = "eager"
    try:
        eager = ActionScorer(model, tokenizer).score(prompts, ACTIONS)
    finally:
        model.config._attn_implementation = "sdpa"
    assert torch.allclose(sdpa.sequence_logprobs, eager.sequence_logprobs, atol=1e-5)


def test_bad_inputs_raise_clear_errors(tiny):
    model, tokenizer = tiny
    with pytest.raises(ValueError, match="method"):
        ActionScorer(model, tokenizer, method="fast")
    with pytest.raises(ValueError, match="temperature"):
        ActionScorer(model, tokenizer, temperature=0)
    scorer = ActionScorer(model, tokenizer)
    with pytest.raises(ValueError, match="no prompts"):
        scorer.score([], ACTIONS)
    with pytest.raises(ValueError, match="empty"):
        scorer.score(make_prompts(1), [[]])
    with pytest.raises(ValueError, match="2 action sets for 1 prompts"):
        scorer.score(make_prompts(1), [ACTIONS, ACTIONS])


def test_tokenizer_without_chat_template_is_a_clear_error():
    model, tokenizer = make_tiny_model(seed=0)
    tokenizer.chat_template = None
    with pytest.raises(ValueError, match="chat template"):
        ActionScorer(model, tokenizer).score(make_prompts(1), ACTIONS)
    # rendered strings still work
    scores = ActionScorer(model, tokenizer).score(["<|im_start|>user\nhi<|im_end|>\n<|im_start|>assistant\n"], ACTIONS)
    assert scores.logprobs.shape == (1, 6)


def test_scoring_a_peft_model_uses_the_adapter():
    from peft import LoraConfig, get_peft_model

    model, tokenizer = make_tiny_model(seed=5)
    prompts = make_prompts(3)
    base = ActionScorer(model, tokenizer).score(prompts, ACTIONS)
    peft_model = get_peft_model(model, LoraConfig(r=4, target_modules="all-linear", init_lora_weights=False))
    adapted = ActionScorer(peft_model, tokenizer).score(prompts, ACTIONS)
    naive = ActionScorer(peft_model, tokenizer, method="naive").score(prompts, ACTIONS)
    assert torch.allclose(adapted.sequence_logprobs, naive.sequence_logprobs, atol=1e-5)
    assert not torch.allclose(adapted.sequence_logprobs, base.sequence_logprobs, atol=1e-4)
    with peft_model.disable_adapter():
        disabled = ActionScorer(peft_model, tokenizer).score(prompts, ACTIONS)
    assert torch.allclose(disabled.sequence_logprobs, base.sequence_logprobs, atol=1e-5)


def test_one_scorer_follows_adapter_enable_and_disable():
    from peft import LoraConfig, get_peft_model

    model, tokenizer = make_tiny_model(seed=6)
    prompts = make_prompts(4)
    base = ActionScorer(model, tokenizer, method="naive").score(prompts, ACTIONS)
    peft_model = get_peft_model(model, LoraConfig(r=4, target_modules="all-linear", init_lora_weights=False))
    scorer = ActionScorer(peft_model, tokenizer)
    adapted = scorer.score(prompts, ACTIONS)
    with peft_model.disable_adapter():
        disabled = scorer.score(prompts, ACTIONS)
    again = scorer.score(prompts, ACTIONS)
    assert torch.allclose(disabled.sequence_logprobs, base.sequence_logprobs, atol=1e-5)
    assert torch.allclose(again.sequence_logprobs, adapted.sequence_logprobs, atol=1e-6)


def test_reference_scores_the_base_and_the_caches_follow_the_switch():
    from peft import LoraConfig, get_peft_model

    model, tokenizer = make_tiny_model(seed=6)
    prompts = make_prompts(4)
    base = ActionScorer(model, tokenizer, method="naive").score(prompts, ACTIONS)
    with pytest.raises(ValueError, match="needs a model with adapters"):
        with ActionScorer(model, tokenizer).reference():
            pass
    peft_model = get_peft_model(model, LoraConfig(r=4, target_modules="all-linear", init_lora_weights=False))
    scorer = ActionScorer(peft_model, tokenizer)
    adapted = scorer.score(prompts, ACTIONS)
    assert scorer._prefix_cache   # the shared prefix is kept for the adapted policy
    adapted_keys = set(scorer._prefix_cache)
    with scorer.reference() as same:
        assert same is scorer
        reference = scorer.score(prompts, ACTIONS)
        # the switch emptied the adapted policy's entries: only the reference's own are held
        assert scorer._prefix_cache and not adapted_keys & set(scorer._prefix_cache)
    again = scorer.score(prompts, ACTIONS)
    assert torch.allclose(reference.sequence_logprobs, base.sequence_logprobs, atol=1e-5)
    assert not torch.allclose(reference.sequence_logprobs, adapted.sequence_logprobs, atol=1e-4)
    assert torch.allclose(again.sequence_logprobs, adapted.sequence_logprobs, atol=1e-6)


def test_a_fused_optimizer_step_invalidates_the_cached_prefix():
    # a fused AdamW step (the transformers Trainer's default) bumps no version counter
    model, tokenizer = make_tiny_model(seed=1)
    scorer = ActionScorer(model, tokenizer)
    batch = [build_conversation(INSTRUCTION, f"a wall {n} steps forward") for n in (2, 3)]
    scorer.score(batch, ACTIONS)
    assert scorer.stats["prefix_misses"] == 1   # the shared instruction is cached
    params = list(model.parameters())
    versions = [p._version for p in params]
    optimizer = torch.optim.AdamW(params, lr=0.05, fused=True)
    for p in params:
        p.grad = torch.randn_like(p)
    optimizer.step()
    assert [p._version for p in params] == versions
    scores = scorer.score(batch, ACTIONS)
    assert scorer.stats["prefix_misses"] == 2   # recomputed, not reused
    expected = ActionScorer(model, tokenizer, method="naive").score(batch, ACTIONS)
    assert torch.allclose(scores.sequence_logprobs, expected.sequence_logprobs, atol=1e-5)
