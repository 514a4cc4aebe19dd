"""How a RICOL run lays out its work: the reset seeds each iteration plays on each process (or its
share of an offline dataset), the optimizer steps an iteration takes, the rows of each
micro-batch, and the iteration a global step belongs to (which is what lets a resumed run land
mid-iteration) or at which one ended.

Pure functions of the configuration and counts; :class:`~ricol_trl.trainer.RICOLTrainer` calls
them. ``PacingDataset`` is what the ``transformers.Trainer`` iterates: micro-batch numbers only
(:func:`pacing_datasets`).
"""

from __future__ import annotations

import math
from typing import Any, Callable

import torch

__all__ = ["PacingDataset", "collate_pacing", "pacing_datasets", "process_share", "env_specs", "steps_for",
           "max_steps_bound", "process_seeds", "training_seeds", "plan_micro_batches", "plan_iteration",
           "aggregated_iterations", "iteration_at", "iteration_end_steps"]


class PacingDataset(torch.utils.data.Dataset):
    """The Trainer's "dataset": micro-batch numbers only; the rows come from the iteration's buffer."""

    def __init__(self, length: int):
        self.length = length

    def __len__(self) -> int:
        return self.length

    def __getitem__(self, index: int) -> dict[str, int]:
        return {"micro_batch": index}


def collate_pacing(features: list[dict[str, int]]) -> dict[str, torch.Tensor]:
    """The collator of :class:`PacingDataset`."""
    return {"micro_batch": torch.tensor([f["micro_batch"] for f in features])}


def pacing_datasets(args) -> tuple[PacingDataset, PacingDataset | None]:
    """The Trainer's train and eval datasets: a micro-batch number for every micro-batch of
    ``args.max_steps`` optimizer steps on every process, and one item when the Trainer evaluates
    (``eval_strategy`` not ``"no"``; else ``None``)."""
    per_step = args.per_device_train_batch_size * args.gradient_accumulation_steps * args.world_size
    return PacingDataset(args.max_steps * per_step), (PacingDataset(1) if args.eval_strategy != "no" else None)


def process_share(data, world_size: int, rank: int):
    """Process ``rank``'s contiguous share of an offline trajectory dataset (all of it when alone)."""
    return data.shard(world_size, rank, contiguous=True) if world_size > 1 else data


def env_specs(env: Any) -> list:
    """``env`` as a list of environment specs (ids or factories); ``[]`` for ``None``."""
    if env is None:
        return []
    return list(env) if isinstance(env, (list, tuple)) else [env]


def steps_for(rows: int, args) -> int:
    """Optimizer steps of ``epochs_per_iteration`` passes over ``rows`` rows (a micro-batch never
    spans two passes), or the fixed ``updates_per_iteration``."""
    if args.updates_per_iteration is not None:
        return args.updates_per_iteration
    micro_batches = args.epochs_per_iteration * math.ceil(max(rows, 1) / args.per_device_train_batch_size)
    return math.ceil(micro_batches / args.gradient_accumulation_steps)


def max_steps_bound(args, env: Any, offline_rows: int | None, step_caps: dict[str, int | None]) -> int:
    """An upper bound of the optimizer steps of the whole run: every episode at its step cap
    (``step_caps``: the own cap of each environment given by id), or ``offline_rows`` rows per
    iteration in offline mode."""
    if args.updates_per_iteration is not None:
        return args.num_iterations * args.updates_per_iteration
    if offline_rows is not None:
        rows = math.ceil(offline_rows / args.world_size)
    else:
        if args.max_episode_steps:
            cap = args.max_episode_steps
        else:
            caps = [step_caps.get(spec) if isinstance(spec, str) else None for spec in env_specs(env)]
            if not all(caps):
                raise ValueError("the step cap of every environment must be known to train on all rows: set "
                                 "max_episode_steps, or a fixed updates_per_iteration")
            cap = max(int(c) for c in caps)
        episodes = math.ceil(args.episodes_per_iteration / args.world_size)
        if args.advantage_estimator == "gigpo":   # whole groups per process
            episodes = math.ceil(args.episodes_per_iteration // args.group_size / args.world_size) * args.group_size
        rows = episodes * cap
    return args.num_iterations * steps_for(rows, args)


def process_seeds(iteration: int, count: int, base: int, world_size: int, rank: int) -> list[int]:
    """Process ``rank``'s share of an iteration's ``count`` episode seeds from ``base`` (episode i
    goes to rank i % world_size)."""
    return [base + iteration * count + i for i in range(count) if i % world_size == rank]


def training_seeds(args, iteration: int, kinds: int) -> list[int]:
    """This process's reset seeds of iteration ``iteration``'s training episodes.

    ``gigpo`` plays the first ``episodes_per_iteration / group_size`` seeds of the iteration's
    block ``group_size`` times each, a whole group on one process (group j on rank j % W) and on
    one environment kind: with ``kinds`` kinds, episode l of the process plays kind l % kinds, so
    the seeds are laid out ``kinds`` groups at a time, group m of a chunk at the positions
    l % kinds = m."""
    if args.advantage_estimator != "gigpo":
        return process_seeds(iteration, args.episodes_per_iteration, args.rollout_seed, args.world_size, args.process_index)
    start = args.rollout_seed + iteration * args.episodes_per_iteration
    groups = [start + j for j in range(args.episodes_per_iteration // args.group_size)][args.process_index :: args.world_size]
    return [seed for c in range(0, len(groups), kinds) for _ in range(args.group_size) for seed in groups[c : c + kinds]]


def plan_micro_batches(rows: int, batch_size: int, needed: int, seed: int) -> list[list[int]]:
    """At least ``needed`` micro-batches of row indices: shuffled passes over all ``rows`` rows
    (each row once per pass, the order drawn from ``seed``)."""
    if not rows:
        return []
    generator = torch.Generator().manual_seed(seed)
    batches: list[list[int]] = []
    while len(batches) < needed:
        order = torch.randperm(rows, generator=generator).tolist()
        batches += [order[i : i + batch_size] for i in range(0, rows, batch_size)]
    return batches


def plan_iteration(args, iteration: int, rows: int, start_step: int, update_steps: int, global_step: int
                   ) -> tuple[int, list[list[int]], int]:
    """``(end step, micro-batches, cursor)`` of iteration ``iteration``, begun at ``start_step``
    with ``rows`` trainable rows and ``update_steps`` optimizer steps: the micro-batches are
    shuffled passes over all rows, as many as its steps need (more than ``epochs_per_iteration``
    only for a rank with fewer rows, or a fixed ``updates_per_iteration``; :func:`plan_micro_batches`,
    seeded ``args.seed + iteration``), and the cursor the index of the next one at ``global_step``
    (a resumed run continues mid-iteration where the checkpoint stopped)."""
    micro_batches = plan_micro_batches(rows, args.per_device_train_batch_size,
                                       update_steps * args.gradient_accumulation_steps, args.seed + iteration)
    return start_step + update_steps, micro_batches, (global_step - start_step) * args.gradient_accumulation_steps


def aggregated_iterations(count: int, iteration: int) -> list[int]:
    """The earlier iterations whose rows iteration ``iteration``'s update also draws from, newest
    first: the ``count`` before it (``RICOLConfig.aggregate_iterations``; -1: all, 0: none)."""
    first = 0 if count == -1 else max(iteration - count, 0)
    return list(range(iteration - 1, first - 1, -1))


def iteration_at(step: int, update_steps: Callable[[int], int | None]) -> tuple[int, int]:
    """The iteration that optimizer step ``step`` belongs to and the step it began at, given each
    iteration's ``update_steps(k)`` (``None`` for one not yet built)."""
    iteration, start = 0, 0
    while True:
        steps = update_steps(iteration)
        if steps is None or step < start + steps:
            return iteration, start
        iteration, start = iteration + 1, start + steps


def iteration_end_steps(records: list[dict], default_steps: int | None) -> list[int]:
    """The global step at which each iteration's update ended: the cumulative ``update_steps`` of
    its saved ``records`` (``default_steps``, or 0, for a record without them). An evaluation
    logged at step s came after ``sum(end <= s for end in ends)`` iterations."""
    ends, total = [], 0
    for record in records:
        total += record.get("update_steps", default_steps or 0)
        ends.append(total)
    return ends
