"""One process of ``tests/test_synced.py``: a tiny LoRA model sharded with FSDP2 (``fully_shard``)
over gloo on the CPU, running RICOL's phases with work that differs between the two processes.

    accelerate launch --multi_gpu --num_processes 2 tests/sharded_worker.py OUT_DIR on|off

Phases, each with this process's own amount of work:

* rollout: greedy episodes of key-door (rank 0: 1 episode of at most 3 steps; rank 1: 3 episodes of
  at most 8), acted by scoring every action;
* scoring: rank 0 scores 2 prompts, rank 1 scores 13 in forwards of 4;
* update: rank 0 runs the target loss on 3 states and a no-gradient reference forward; rank 1 has
  no state and runs one forward of a padding token with a zero loss (what the trainer does with an
  empty micro-batch); then a backward and an optimizer step.

With ``on``, every phase runs inside :class:`ricol_trl.synced.SyncedForwards`; with ``off`` it does
not, and the process group's 20-second timeout bounds the hang. Each process writes
``OUT_DIR/rank<R>.json`` after each phase: the phases it finished, its forward counts, and its
results next to those of an unsharded copy of the same model run alone.
"""

from __future__ import annotations

import copy
import datetime
import json
import sys
from pathlib import Path

import torch
import torch.distributed as dist

torch.set_num_threads(1)


def main(out: Path, sync: bool) -> None:
    from peft import LoraConfig, get_peft_model
    from torch.distributed.fsdp import fully_shard

    from ricol_trl.losses import packed_action_logprobs, target_loss
    from ricol_trl.models import make_tiny_model
    from ricol_trl.prompts import WindowedPrompter
    from ricol_trl.rollout import RolloutSettings, ScoringPolicy, run_rollouts
    from ricol_trl.scoring import ActionScorer
    from ricol_trl.synced import SyncedForwards, forwards_synced, is_sharded

    dist.init_process_group("gloo", timeout=datetime.timedelta(seconds=20))
    rank = dist.get_rank()
    report = {"rank": rank, "phases": []}

    def save() -> None:
        (out / f"rank{rank}.json").write_text(json.dumps(report))

    model, tokenizer = make_tiny_model(seed=0)
    torch.manual_seed(0)   # the same LoRA initialisation on both processes
    model = get_peft_model(model, LoraConfig(r=4, target_modules="all-linear"))
    generator = torch.Generator().manual_seed(1)
    for name, parameter in model.named_parameters():   # a LoRA that changes the function
        if "lora_B" in name:
            parameter.data = torch.randn(parameter.shape, generator=generator) * 0.05
    alone = copy.deepcopy(model)        # the same model, unsharded, run by this process alone
    report["whole_before_sharding"] = forwards_synced(model)   # remembered, then asked again below
    for layer in model.get_base_model().model.layers:
        fully_shard(layer)
    fully_shard(model)
    report["sharded"] = is_sharded(model)
    report["whole_after_sharding"] = forwards_synced(model)
    padding = torch.tensor([[tokenizer.eos_token_id]])

    def phase(name: str):
        return SyncedForwards(model, padding) if sync else _Counted(model)

    # rollout
    episodes, cap = (1, 3) if rank == 0 else (3, 8)
    prompter, settings = WindowedPrompter(history_window=2), RolloutSettings(greedy=True, max_episode_steps=cap, progress=False)
    with phase("rollout") as counted:
        rows = run_rollouts(ScoringPolicy(ActionScorer(model, tokenizer)), "keydoor", num_episodes=episodes,
                            num_envs=2, seeds=list(range(100 * rank, 100 * rank + episodes)), prompter=prompter,
                            settings=settings).rows
    expected = run_rollouts(ScoringPolicy(ActionScorer(alone, tokenizer)), "keydoor", num_episodes=episodes,
                            num_envs=2, seeds=list(range(100 * rank, 100 * rank + episodes)), prompter=prompter,
                            settings=settings).rows
    report["rollout"] = {"forwards": counted.forwards, "padding": counted.padding, "steps": len(rows),
                         "same_actions": rows["action"] == expected["action"],
                         "max_logprob_gap": max(abs(a - b) for x, y in zip(rows["action_logprobs"], expected["action_logprobs"])
                                                for a, b in zip(x, y))}
    report["phases"].append("rollout")
    save()

    # scoring
    prompts = [f"state {i} of rank {rank}" for i in range(2 if rank == 0 else 13)]
    actions = ["go left", "go right", "stay"]
    with phase("scoring") as counted:
        scores = ActionScorer(model, tokenizer, batch_size=4).score(prompts, actions).logprobs
    expected = ActionScorer(alone, tokenizer, batch_size=4).score(prompts, actions).logprobs
    report["scoring"] = {"forwards": counted.forwards, "padding": counted.padding,
                         "max_gap": float((scores - expected).abs().max())}
    report["phases"].append("scoring")
    save()

    # update: one forward with gradients on each process, a no-gradient one on rank 0 only
    encode = lambda text: tokenizer(text, add_special_tokens=False)["input_ids"]
    states = [encode(f"update state {i}") for i in range(3)]
    action_ids = [[encode(a) for a in actions] for _ in states]
    weights = [[0.2, 0.5, 0.3]] * len(states)

    def loss_of(net):
        logp, valid = packed_action_logprobs(net, states, action_ids, share_prefix=False)
        return target_loss(logp, torch.tensor(weights), valid)

    model.train()
    with phase("update") as counted:
        if rank == 0:
            loss = loss_of(model)
            with torch.no_grad(), model.disable_adapter():
                packed_action_logprobs(model, states, action_ids, share_prefix=False)
        else:
            loss = model(input_ids=padding).logits.sum() * 0.0
    loss.backward()
    alone.train()
    (loss_of(alone) / 2).backward()   # FSDP averages the two processes' gradients: rank 0's loss / 2
    gaps = []
    for (name, sharded), (_, plain) in zip(model.named_parameters(), alone.named_parameters()):
        if sharded.requires_grad:
            full = sharded.grad.full_tensor()   # a collective: both processes, same order
            gaps.append(float((full - plain.grad).abs().max()))
    report["update"] = {"forwards": counted.forwards, "padding": counted.padding, "max_grad_gap": max(gaps),
                        "grad_norm": float(sum(float(p.grad.full_tensor().norm()) for p in model.parameters()
                                                if p.requires_grad))}
    report["phases"].append("update")
    save()
    dist.destroy_process_group()


class _Counted:
    """Counts the forwards of ``model`` without synchronising them (the ``off`` runs)."""

    def __init__(self, model):
        self.model, self.forwards, self.padding = model, 0, 0

    def __enter__(self):
        self._handle = self.model.register_forward_pre_hook(self._count)
        return self

    def _count(self, module, args):
        self.forwards += 1

    def __exit__(self, *exc):
        self._handle.remove()


if __name__ == "__main__":
    main(Path(sys.argv[1]), sys.argv[2] == "on")
