"""Shared-prefix training forwards (ricol_trl.losses): running a micro-batch's common prompt prefix
once through a KV cache gives the same log-probs, losses and LoRA gradients as packing every
prompt whole, for LoRA (PEFT) and DDP-wrapped models, sdpa and eager attention, fp32 and bf16; it
falls back to whole prompts where no prefix can be shared."""

import contextlib
import copy
import importlib

import pytest
import torch
from peft import LoraConfig, get_peft_model

from ricol_trl import losses
from ricol_trl.losses import (
    MIN_SHARED_PREFIX,
    completion_token_logits,
    packed_action_logprobs,
    reference_model,
    target_loss,
    token_awr_loss,
)
from ricol_trl.models import make_tiny_model
from ricol_trl.prompts import build_messages
from ricol_trl.scoring import FOLD_TOKENS, ActionScorer, common_prefix_length, encode_prompt, expanded_cache

from precision_tolerance import RUN_PRECISION, assert_close

pytestmark = pytest.mark.precision   # CI runs this file under fp32 and bf16

ACTIONS = ["turn left", "turn right", "go forward", "pick up", "drop", "toggle"]
# BabyAI-like: the game, its actions with descriptions, tips, the goal last (BALROG's structure)
INSTRUCTION = (
    "You are an agent in a grid world. You see what is in front of you and around you.\n"
    "Actions:\n- turn left: turn to the left\n- turn right: turn to the right\n- go forward: one step forward\n"
    "- pick up: pick up the object in front of you\n- drop: drop the object you carry\n"
    "- toggle: open the door in front of you\n"
    "Tips: a wall blocks you; the door is on your right.\nYour goal: go to the red ball."
)
TEMPERATURE = 0.7


def babyai_messages(i: int, instruction: str = INSTRUCTION):
    history = [(f"a wall {j + 1} steps left", ACTIONS[j % 6]) for j in range(i % 3)]
    return build_messages(instruction, f"a wall {i} steps forward\na red ball {i + 1} steps left", history, history_window=2)


def lora_model(arch="llama", seed=0):
    """A tiny model with an all-linear LoRA whose B matrices are non-zero (so every LoRA weight
    gets a gradient) and its tokenizer; the same ``seed`` gives the same weights, LoRA's included
    (PEFT draws its A matrices from the global generator, whose state depends on earlier tests)."""
    model, tokenizer = make_tiny_model(arch, seed=seed)
    model = get_peft_model(model, LoraConfig(r=4, lora_alpha=8, target_modules="all-linear", lora_dropout=0.0))
    generator = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for name, weight in model.named_parameters():
            if "lora_A" in name:   # PEFT's own scale: uniform in +-1/sqrt(fan_in)
                weight.copy_((torch.rand(weight.shape, generator=generator) * 2 - 1) / weight.shape[1] ** 0.5)
            elif "lora_B" in name:
                weight.copy_(torch.randn(weight.shape, generator=generator) * 0.3)
    return model, tokenizer


@pytest.fixture(scope="module", params=["llama", "qwen2"])
def tiny_lora(request):
    return lora_model(request.param, seed=3)


def states(model, tokenizer, n=4, sizes=(6, 5, 4, 3)):
    """n prompts sharing the instruction prefix, and action sets of different sizes."""
    scorer = ActionScorer(model, tokenizer)
    prompt_ids = [encode_prompt(tokenizer, babyai_messages(i)) for i in range(n)]
    action_ids = [[scorer.completion_ids(a) for a in ACTIONS[: sizes[i % len(sizes)]]] for i in range(n)]
    return prompt_ids, action_ids


def pi_star(valid, seed=0):
    target = torch.softmax(torch.randn(valid.shape, generator=torch.Generator().manual_seed(seed)), -1)
    target = torch.where(valid, target, torch.zeros_like(target))
    return target / target.sum(-1, keepdim=True)


def target_step(model, prompt_ids, action_ids, share_prefix, context=contextlib.nullcontext, fold_tokens=FOLD_TOKENS):
    """``(log-probs, valid, loss, {trainable parameter: gradient})`` of one target-loss step."""
    model.zero_grad(set_to_none=True)
    with context():
        logp, valid = packed_action_logprobs(model, prompt_ids, action_ids, TEMPERATURE, share_prefix=share_prefix,
                                             fold_tokens=fold_tokens)
        loss = target_loss(logp, pi_star(valid), valid)
    loss.backward()
    grads = {n: p.grad.detach().clone() for n, p in model.named_parameters() if p.requires_grad}
    return logp.detach(), valid, loss.detach(), grads


@contextlib.contextmanager
def recorded_forwards(model):
    """The ``input_ids`` shape of every forward of ``model`` (read off its embedding layer)."""
    shapes = []
    handle = model.get_input_embeddings().register_forward_hook(lambda m, args, out: shapes.append(tuple(args[0].shape)))
    try:
        yield shapes
    finally:
        handle.remove()


def assert_same_step(shared, unshared, atol=1e-5):
    logp, valid, loss, grads = shared
    assert torch.equal(valid, unshared[1])
    assert torch.equal(torch.isfinite(logp), valid)
    assert torch.allclose(logp[valid], unshared[0][valid], atol=atol, rtol=0)
    assert torch.allclose(loss, unshared[2], atol=atol, rtol=0)
    assert grads.keys() == unshared[3].keys() and grads
    for name, grad in grads.items():
        assert torch.allclose(grad, unshared[3][name], atol=atol, rtol=0), name


# ----------------------------------------------------------------------------- fp32, sdpa and eager
@pytest.mark.parametrize("attention", ["sdpa", "eager"])
def test_shared_prefix_gives_the_same_logprobs_loss_and_gradients(tiny_lora, attention, monkeypatch):
    model, tokenizer = tiny_lora
    prompt_ids, action_ids = states(model, tokenizer)
    shared_length = common_prefix_length(prompt_ids)
    assert shared_length >= 60     # the instruction, rendered by the chat template
    eager_calls = []   # the attention really runs eager (its float masks) when asked to
    for arch in ("llama", "qwen2"):
        modeling = importlib.import_module(f"transformers.models.{arch}.modeling_{arch}")
        eager = modeling.eager_attention_forward
        monkeypatch.setattr(modeling, "eager_attention_forward",
                            lambda *a, _eager=eager, **k: eager_calls.append(1) or _eager(*a, **k))
    monkeypatch.setattr(model.config, "_attn_implementation", attention)

    unshared = target_step(model, prompt_ids, action_ids, share_prefix=False, fold_tokens=0)
    with recorded_forwards(model) as shapes:
        shared = target_step(model, prompt_ids, action_ids, share_prefix=True, fold_tokens=0)
    # the prefix ran once (batch 1), then the B packed tails without it
    segments = [len(p) - shared_length + sum(map(len, a)) for p, a in zip(prompt_ids, action_ids)]
    assert shapes == [(1, shared_length), (len(prompt_ids), max(segments))]
    assert bool(eager_calls) == (attention == "eager")
    assert_same_step(shared, unshared)
    # folded (the default): the B tails in one row after the prefix, and the same step again
    assert sum(segments) <= FOLD_TOKENS
    with recorded_forwards(model) as shapes:
        folded = target_step(model, prompt_ids, action_ids, share_prefix=True)
    assert shapes == [(1, shared_length), (1, sum(segments))]
    assert_same_step(folded, unshared)
    # folded without a shared prefix: whole prompts, two to a row of 2 * their length
    width = max(map(len, prompt_ids)) + max(sum(map(len, a)) for a in action_ids)
    with recorded_forwards(model) as shapes:
        folded_whole = target_step(model, prompt_ids, action_ids, share_prefix=False, fold_tokens=2 * width)
    assert len(shapes) == 1 and shapes[0][0] == (len(prompt_ids) + 1) // 2
    assert_same_step(folded_whole, unshared)
    assert max(g.abs().max() for g in shared[3].values()) > 1e-2     # gradients are not trivially equal


def test_gradients_flow_through_the_prefix_cache(tiny_lora, monkeypatch):
    """The exact gradients need the prefix's keys/values in the graph: detaching them changes the
    gradients by far more than the tolerance the other tests use."""
    model, tokenizer = tiny_lora
    prompt_ids, action_ids = states(model, tokenizer)
    shared = target_step(model, prompt_ids, action_ids, share_prefix=True)
    monkeypatch.setattr(losses, "expanded_cache",
                        lambda layers, batch: expanded_cache([(k.detach(), v.detach()) for k, v in layers], batch))
    detached = target_step(model, prompt_ids, action_ids, share_prefix=True)
    assert torch.allclose(detached[0][detached[1]], shared[0][shared[1]], atol=1e-6)   # same forward
    gap = max((detached[3][n] - g).abs().max().item() for n, g in shared[3].items())
    assert gap > 1e-3


def test_prefix_reaches_the_tails(tiny_lora):
    """Changing one early instruction token changes every state's log-probs (well beyond 1e-5):
    the tails really read the cached prefix."""
    model, tokenizer = tiny_lora
    prompt_ids, action_ids = states(model, tokenizer)
    edited = [ids[:5] + [(ids[5] + 1) % len(tokenizer)] + ids[6:] for ids in prompt_ids]
    with torch.no_grad():
        logp, valid = packed_action_logprobs(model, prompt_ids, action_ids, share_prefix=True)
        logp_edited, _ = packed_action_logprobs(model, edited, action_ids, share_prefix=True)
    assert (logp - logp_edited)[valid].abs().amax() > 1e-3


def test_a_prompt_that_is_the_prefix_of_another_keeps_its_last_token(tiny_lora):
    model, tokenizer = tiny_lora
    prompt_ids, action_ids = states(model, tokenizer, n=3)
    prompt_ids[1] = prompt_ids[0] + prompt_ids[1][-12:]
    assert common_prefix_length(prompt_ids[:2]) == len(prompt_ids[0]) - 1
    with recorded_forwards(model) as shapes:
        shared = target_step(model, prompt_ids[:2], action_ids[:2], share_prefix=True)
    assert shapes[0] == (1, len(prompt_ids[0]) - 1)
    assert_same_step(shared, target_step(model, prompt_ids[:2], action_ids[:2], share_prefix=False))


@pytest.mark.parametrize("case", ["no_common_prefix", "short_common_prefix", "one_prompt"])
def test_falls_back_to_whole_prompts(tiny_lora, case):
    model, tokenizer = tiny_lora
    prompt_ids, action_ids = states(model, tokenizer, n=3)
    if case == "no_common_prefix":     # a rendered string next to chat prompts: different first token
        prompt_ids[1] = encode_prompt(tokenizer, "Observation: a wall 2 steps left. Your goal: go to the red ball.")
        assert common_prefix_length(prompt_ids) == 0
    elif case == "short_common_prefix":
        prompt_ids = [ids[:4] + [(ids[4] + 1 + b) % len(tokenizer)] + ids[5:] for b, ids in enumerate(prompt_ids)]
        assert 0 < common_prefix_length(prompt_ids) < MIN_SHARED_PREFIX
    else:
        prompt_ids, action_ids = prompt_ids[:1], action_ids[:1]
    with recorded_forwards(model) as shapes:
        shared = target_step(model, prompt_ids, action_ids, share_prefix=True)
    # one forward of the whole prompts (folded into rows), no prefix forward before it
    assert len(shapes) == 1 and shapes[0][1] >= max(map(len, prompt_ids))
    unshared = target_step(model, prompt_ids, action_ids, share_prefix=False)
    assert torch.equal(shared[0], unshared[0]) and torch.equal(shared[2], unshared[2])
    assert all(torch.equal(g, unshared[3][n]) for n, g in shared[3].items())


def test_training_logprobs_equal_the_scorers(tiny_lora):
    """The shared-prefix training forward computes what the (prefix-caching) scorer acts with."""
    model, tokenizer = tiny_lora
    messages = [babyai_messages(i) for i in range(5)]
    scorer = ActionScorer(model, tokenizer, precision=RUN_PRECISION)   # CI runs both precisions
    scores = scorer.score(messages, ACTIONS)
    assert scorer.stats["prefix_misses"] == 1
    with torch.no_grad(), scorer.autocast():   # both sides in the same precision, other batch shapes
        logp, _ = packed_action_logprobs(model, [encode_prompt(tokenizer, m) for m in messages],
                                         [[scorer.completion_ids(a) for a in ACTIONS]] * len(messages))
    assert_close(logp, scores.logprobs, fp32=1e-5)


def test_reference_forward_without_gradients(tiny_lora):
    """The KL term's reference (adapter disabled, no grad) shares the prefix too."""
    model, tokenizer = tiny_lora
    prompt_ids, action_ids = states(model, tokenizer)
    with reference_model(model) as reference:
        shared, _ = packed_action_logprobs(reference, prompt_ids, action_ids, share_prefix=True)
        unshared, valid = packed_action_logprobs(reference, prompt_ids, action_ids, share_prefix=False)
    assert not shared.requires_grad
    assert torch.allclose(shared[valid], unshared[valid], atol=1e-5)
    adapted, _ = packed_action_logprobs(model, prompt_ids, action_ids)
    assert (adapted.detach() - shared)[valid].abs().amax() > 1e-3    # the adapter really was off


# ----------------------------------------------------------------------------- token_awr
def test_completion_token_logits_shared_prefix(tiny_lora):
    model, tokenizer = tiny_lora
    prompt_ids, action_ids = states(model, tokenizer)
    completions = [actions[b % len(actions)] for b, actions in enumerate(action_ids)]   # different lengths
    results = {}
    for share in (False, True):
        model.zero_grad(set_to_none=True)
        with recorded_forwards(model) as shapes:
            logits, targets, mask = completion_token_logits(model, prompt_ids, completions, TEMPERATURE, share_prefix=share)
        token_logp = torch.log_softmax(logits, -1).gather(-1, targets[..., None]).squeeze(-1)
        weights = torch.linspace(-1.0, 2.0, mask.numel()).view(mask.shape)
        token_awr_loss(token_logp, weights, mask).backward()
        grads = {n: p.grad.clone() for n, p in model.named_parameters() if p.requires_grad}
        results[share] = (logits.detach(), targets, mask, grads, len(shapes))
    (logits, targets, mask, grads, calls), unshared = results[True], results[False]
    assert calls == 2 and unshared[4] == 1
    assert torch.equal(targets, unshared[1]) and torch.equal(mask, unshared[2])
    assert torch.allclose(logits[mask], unshared[0][mask], atol=1e-5)
    for name, grad in grads.items():
        assert torch.allclose(grad, unshared[3][name], atol=1e-5), name


# ----------------------------------------------------------------------------- bf16
@pytest.mark.parametrize("precision", ["autocast", "weights"])
def test_bf16(precision):
    model, tokenizer = lora_model(seed=5)
    prompt_ids, action_ids = states(model, tokenizer)
    fp32 = target_step(model, prompt_ids, action_ids, share_prefix=False)
    context = contextlib.nullcontext
    if precision == "autocast":
        context = lambda: torch.autocast("cpu", dtype=torch.bfloat16)  # noqa: E731
    else:
        model.to(torch.bfloat16)
    with recorded_forwards(model) as shapes:
        shared = target_step(model, prompt_ids, action_ids, share_prefix=True, context=context)
    unshared = target_step(model, prompt_ids, action_ids, share_prefix=False, context=context)
    assert len(shapes) == 2
    valid = fp32[1]
    flat = {name: torch.cat([g.float().flatten() for g in step[3].values()]) for name, step in
            (("shared", shared), ("unshared", unshared), ("fp32", fp32))}
    # bf16 rounding (~3 significant digits) bounds the agreement, shared vs unshared and vs fp32.
    # Shared vs unshared gradients: cosine >= 0.9996 over LoRA seeds 0-19 (AMD EPYC, 1 and 2
    # threads), while a prefix run one position off gives 0.991-0.996, so 0.999 tells them apart
    assert torch.allclose(shared[0][valid].float(), unshared[0][valid].float(), atol=2e-2)
    assert torch.allclose(shared[0][valid].float(), fp32[0][valid], atol=5e-2)
    assert torch.nn.functional.cosine_similarity(flat["shared"], flat["unshared"], dim=0) > 0.999
    # pure bf16 weights also round the LoRA matrices and their gradients (cosine >= 0.996 with fp32
    # over the same seeds); autocast keeps fp32 weights
    floor = 0.99 if precision == "autocast" else 0.95
    assert torch.nn.functional.cosine_similarity(flat["shared"], flat["fp32"], dim=0) > floor


# ----------------------------------------------------------------------------- wrappers
@pytest.mark.parametrize("find_unused_parameters", [False, True])   # True: what HF's Trainer picks for PEFT
def test_ddp_wrapped_model(tmp_path, find_unused_parameters):
    """Through ``DistributedDataParallel`` (gloo, one process): the prefix forward and the tail
    forward both go through DDP before one backward, and the reduced gradients are exact."""
    import torch.distributed as dist
    from torch.nn.parallel import DistributedDataParallel

    model, tokenizer = lora_model(seed=7)
    plain = copy.deepcopy(model)
    prompt_ids, action_ids = states(model, tokenizer)
    dist.init_process_group("gloo", init_method=f"file://{tmp_path / 'store'}", rank=0, world_size=1)
    try:
        wrapped = DistributedDataParallel(model, find_unused_parameters=find_unused_parameters)
        with recorded_forwards(model) as shapes:
            shared = target_step(wrapped, prompt_ids, action_ids, share_prefix=True)
        del wrapped
    finally:
        dist.destroy_process_group()
    assert len(shapes) == 2 and shapes[0][0] == 1
    unshared = target_step(plain, prompt_ids, action_ids, share_prefix=False)
    logp, valid, loss, grads = shared
    assert_same_step((logp, valid, loss, {n.removeprefix("module."): g for n, g in grads.items()}), unshared)


def test_gradient_checkpointing_falls_back_to_whole_prompts():
    """Gradient checkpointing drops KV caches, so the prefix is not shared there (and the
    gradients stay exact)."""
    model, tokenizer = make_tiny_model(seed=2)
    prompt_ids, action_ids = states(model, tokenizer)
    reference = target_step(model, prompt_ids, action_ids, share_prefix=False)
    model.activation_checkpointing_enable(activation_checkpointing_kwargs={"use_reentrant": False})
    model.train()
    try:
        with recorded_forwards(model) as shapes:
            checkpointed = target_step(model, prompt_ids, action_ids, share_prefix=True)
    finally:
        model.activation_checkpointing_disable()
        model.eval()
    # one forward of the whole prompts (folded into rows), no prefix forward before it
    assert len(shapes) == 1 and shapes[0][1] >= max(len(p) + sum(map(len, a)) for p, a in zip(prompt_ids, action_ids))
    assert_same_step(checkpointed, reference)


# ---------------------------------------------------------------------------------- self-distillation
def _per_row_mean(per_token, mask):
    return torch.stack([per_token[b][mask[b]].mean() for b in range(per_token.shape[0])]).mean()


def test_self_distill_loss_equals_hand_written_divergences():
    from ricol_trl.losses import self_distill_loss

    compute_sampled_token_self_distillation_loss = losses._sdpo_helpers().compute_sampled_token_self_distillation_loss

    generator = torch.Generator().manual_seed(0)
    student = torch.randn(2, 3, 7, generator=generator, dtype=torch.float64, requires_grad=True)
    teacher = torch.log_softmax(torch.randn(2, 3, 7, generator=generator, dtype=torch.float64), -1)
    targets = torch.tensor([[1, 4, 6], [0, 2, 0]])
    mask = torch.tensor([[True, True, True], [True, True, False]])   # row 1 has two tokens
    logp = torch.log_softmax(student, -1)
    p, q = logp.exp(), teacher.exp()
    reverse = (p * (logp - teacher)).sum(-1)                          # KL(p_theta || p')
    forward = (q * (teacher - logp)).sum(-1)                          # KL(p' || p_theta)
    m = 0.5 * (p + q)
    jsd = 0.5 * (p * (logp - m.log())).sum(-1) + 0.5 * (q * (teacher - m.log())).sum(-1)
    for alpha, hand in ((1.0, reverse), (0.0, forward), (0.5, jsd)):
        loss = self_distill_loss(student, targets, mask, teacher, mode="full_logits", alpha=alpha)
        assert torch.allclose(loss, _per_row_mean(hand, mask), atol=1e-10), alpha
    # top-k over the whole vocabulary is the full divergence; with a tail bucket at k=2 by hand
    full = self_distill_loss(student, targets, mask, teacher, mode="topk_logits", topk=7)
    assert torch.allclose(full, _per_row_mean(reverse, mask), atol=1e-10)
    top = logp.topk(2, dim=-1).indices
    s2, t2 = logp.gather(-1, top), teacher.gather(-1, top)
    s3 = torch.cat([s2, torch.log1p(-s2.exp().sum(-1, keepdim=True))], -1)
    t3 = torch.cat([t2, torch.log1p(-t2.exp().sum(-1, keepdim=True))], -1)
    tail = self_distill_loss(student, targets, mask, teacher, mode="topk_logits", topk=2, add_tail=True)
    assert torch.allclose(tail, _per_row_mean((s3.exp() * (s3 - t3)).sum(-1), mask), atol=1e-10)

    # sampled token: sg(log p_theta(y) - log p'(y)) log p_theta(y), TRL's function on the taken tokens only
    taken = teacher.gather(-1, targets[..., None]).squeeze(-1)
    sampled = self_distill_loss(student, targets, mask, taken)
    trl_per_token = compute_sampled_token_self_distillation_loss(student, teacher, targets, distillation_alpha=1.0)
    assert torch.allclose(sampled, _per_row_mean(trl_per_token, mask), atol=1e-12)
    s_taken = logp.gather(-1, targets[..., None]).squeeze(-1)
    assert torch.allclose(sampled, _per_row_mean((s_taken - taken) * s_taken, mask), atol=1e-12)
    # the importance ratio to the acting policy, clipped, multiplies each token's term
    old = s_taken.detach() - torch.tensor([[0.1, 2.0, 0.0], [-0.3, 0.0, 0.0]], dtype=torch.float64)
    clipped = self_distill_loss(student, targets, mask, taken, old_logp=old, is_clip=2.0)
    ratio = (s_taken - old).detach().exp().clamp(max=2.0)
    assert torch.allclose(clipped, _per_row_mean(ratio * (s_taken - taken) * s_taken, mask), atol=1e-12)
    # masked positions give no gradient
    clipped.backward()
    assert student.grad[1, 2].abs().max() == 0 and student.grad[0].abs().max() > 0
    with pytest.raises(ValueError, match="reverse KL only"):
        self_distill_loss(student, targets, mask, taken, alpha=0.5)


@pytest.mark.parametrize("chunk_size", [1, 3, 8])
def test_the_chunked_backward_gives_the_one_pass_loss_and_gradients(tiny_lora, chunk_size):
    model, tokenizer = tiny_lora
    prompt_ids, action_ids = states(model, tokenizer, n=5)
    one_pass = target_step(model, prompt_ids, action_ids, share_prefix=True)
    valid = one_pass[1]
    target = [row[: len(a)].tolist() for row, a in zip(pi_star(valid), action_ids)]
    model.zero_grad(set_to_none=True)
    fold_tokens = FOLD_TOKENS if chunk_size == 3 else 0
    with recorded_forwards(model) as shapes:
        loss = losses.target_loss_backward(model, prompt_ids, action_ids, target, TEMPERATURE, chunk_size=chunk_size,
                                           fold_tokens=fold_tokens)
    # the prefix ran once, then the states in chunks (with fold_tokens, each chunk's states in one row)
    rows = [1 if fold_tokens else min(chunk_size, 5 - i) for i in range(0, 5, chunk_size)]
    assert shapes[0][0] == 1 and [s[0] for s in shapes[1:]] == rows
    assert_close(loss, one_pass[2], fp32=1e-5, precision="fp32")   # both computed in fp32 (no autocast)
    for name, p in model.named_parameters():
        if p.requires_grad:
            assert_close(p.grad, one_pass[3][name], fp32=1e-5, precision="fp32")
    assert max(g.abs().max() for g in one_pass[3].values()) > 1e-2     # gradients are not trivially equal
    # scaled (gradient accumulation) and added to the gradients already there
    losses.target_loss_backward(model, prompt_ids, action_ids, target, TEMPERATURE, chunk_size=chunk_size, scale=0.5)
    for name, p in model.named_parameters():
        if p.requires_grad:
            assert_close(p.grad, 1.5 * one_pass[3][name], fp32=1e-5, precision="fp32")


def test_a_non_finite_chunk_adds_no_gradient(tiny_lora):
    model, tokenizer = tiny_lora
    prompt_ids, action_ids = states(model, tokenizer, n=4)
    target = [[1.0 / len(a)] * len(a) for a in action_ids]
    target[3][0] = float("nan")          # the last chunk's loss is NaN: the first chunks' gradients must not land
    model.zero_grad(set_to_none=True)
    loss = losses.target_loss_backward(model, prompt_ids, action_ids, target, TEMPERATURE, chunk_size=2)
    assert not torch.isfinite(loss)
    assert all(p.grad is None for p in model.parameters())
    with pytest.raises(ValueError, match="chunk_size"):
        losses.target_loss_backward(model, prompt_ids, action_ids, target, chunk_size=0)
