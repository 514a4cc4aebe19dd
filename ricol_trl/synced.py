"""The same number of forward passes on every process, for models whose parameters are sharded.

Under FSDP or DeepSpeed ZeRO-3 each forward pass gathers the parameters from all processes: a
collective call that every process must make, in the same order. RICOL's phases make as many
forwards as their data asks for -- one scoring call per step of the live episodes, one forward
per batch of states to score -- and that differs from process to process (an episode ends when
it succeeds), so the process with less work would leave a forward the others wait in forever.

:class:`SyncedForwards` is the remedy ``generate(synced_gpus=True)`` uses for generation, made
general: inside the context, before each forward of the model, every process says whether it is
about to run one (one ``all_reduce`` of a flag); a process whose work is done keeps answering
"no" and runs a one-token forward of its own whenever another process still runs a real one, until
no process does. Every process thus makes the same number of forwards, whatever its data::

    with SyncedForwards(model, dummy_input_ids):
        scores = scorer.score(prompts_of_this_process, actions)

The hook sits on ``model`` itself, so every forward must go through it (the scorer then calls the
whole model, not its decoder and head apart: :func:`forwards_synced`). Forwards that build a
graph for a backward must still be equal in number on every process (the backward gathers the
parameters once per forward's graph); only forwards without gradients are padded.
"""

from __future__ import annotations

import contextlib
import weakref
from typing import Any

import torch
import torch.distributed as dist

__all__ = ["SyncedForwards", "SyncedPhases", "forwards_synced", "is_sharded", "local_tensor"]

# models whose forwards are synchronised now (weakly held: a context never keeps a model alive)
_SYNCED: "weakref.WeakSet[torch.nn.Module]" = weakref.WeakSet()
# is_sharded's answer per model, with the structure token it was found under (see _structure_token)
_SHARDED: "weakref.WeakKeyDictionary[torch.nn.Module, tuple]" = weakref.WeakKeyDictionary()


def is_sharded(model: torch.nn.Module) -> bool:
    """Whether ``model``'s parameters are sharded over processes: FSDP2 (``fully_shard``: the
    parameters are ``DTensor``s), FSDP1 (a ``FullyShardedDataParallel`` module inside) or DeepSpeed
    ZeRO-3 (parameters carry a ``ds_id``)."""
    from torch.distributed.fsdp import FullyShardedDataParallel
    from torch.distributed.tensor import DTensor

    if any(isinstance(p, DTensor) or hasattr(p, "ds_id") for p in model.parameters()):
        return True
    return any(isinstance(m, FullyShardedDataParallel) for m in model.modules())


def local_tensor(tensor: torch.Tensor) -> torch.Tensor:
    """This process's shard of a sharded parameter (FSDP2's ``DTensor``), else the tensor itself:
    what a per-process check of the weights may read without a collective call."""
    from torch.distributed.tensor import DTensor

    return tensor.to_local() if isinstance(tensor, DTensor) else tensor


def _structure_token(model: torch.nn.Module) -> tuple:
    """What sharding a model changes, read in O(1): the root's class (FSDP2's ``fully_shard``
    swaps it), and the first parameter's identity and kind (FSDP2 replaces parameters by
    ``DTensor``s, FSDP1 by a flat parameter, ZeRO-3 tags them with ``ds_id``)."""
    first = next(model.parameters(), None)
    return type(model), id(first), type(first), hasattr(first, "ds_id")


def _sharded_now(model: torch.nn.Module) -> bool:
    """:func:`is_sharded`, scanned again only when the model's :func:`_structure_token` changed:
    the scan reads every parameter and module (milliseconds on a 135M model with LoRA), and the
    scorer asks before every forward."""
    token = _structure_token(model)
    known = _SHARDED.get(model)
    if known is None or known[0] != token:
        known = (token, is_sharded(model))
        _SHARDED[model] = known
    return known[1]


def forwards_synced(model: torch.nn.Module) -> bool:
    """Whether ``model`` (or the model a PEFT wrapper or DDP holds) is inside a
    :class:`SyncedForwards` context, or sharded: then every forward must be a call of the whole
    model, which gathers its parameters and passes the synchronising hook."""
    candidates = [model, getattr(model, "module", None)]
    if hasattr(model, "get_base_model"):
        candidates.append(model.get_base_model())
    return any(m is not None and m in _SYNCED for m in candidates) or _sharded_now(model)


class SyncedForwards:
    """Inside this context every process makes the same number of forwards of ``model``.

    Args:
        model: the module every forward goes through (the model the trainer holds: a PEFT
            model, or the plain causal LM); under FSDP2, the root that ``fully_shard`` wrapped.
        dummy_input_ids: the input of a padding forward, ``[1, n]`` token ids (one token is enough).
        group: the process group (default: the whole world).

    Nothing happens when ``torch.distributed`` is not initialised or the group has one process.
    After the context, :attr:`forwards` counts this process's own forwards and :attr:`padding`
    the padding forwards it made for the others; ``forwards + padding`` is the same on every
    process. An exception inside the context is raised at once, without padding: the other
    processes then fail in their next collective (or at the process group's timeout) instead of
    this one waiting for them.
    """

    def __init__(self, model: torch.nn.Module, dummy_input_ids: torch.Tensor, group: Any = None):
        if dummy_input_ids.dim() != 2 or dummy_input_ids.shape[0] != 1 or dummy_input_ids.shape[1] < 1:
            raise ValueError(f"dummy_input_ids must have shape [1, n >= 1], got {tuple(dummy_input_ids.shape)}")
        self.model = model
        self.dummy_input_ids = dummy_input_ids
        self.group = group
        self.forwards = 0
        self.padding = 0
        self._padding_now = False
        self._handle = None
        self.active = dist.is_available() and dist.is_initialized() and dist.get_world_size(group) > 1

    def _device(self) -> torch.device:
        if dist.get_backend(self.group) == "nccl":   # NCCL reduces CUDA tensors only
            return torch.device("cuda", torch.cuda.current_device())
        return torch.device("cpu")

    def _others_forward(self, mine: int) -> int:
        """One round: say whether this process runs a forward (``mine``); return how many do."""
        flag = torch.tensor([mine], dtype=torch.int64, device=self._device())
        dist.all_reduce(flag, group=self.group)
        return int(flag.item())

    def _before_forward(self, module, args) -> None:
        if self._padding_now:
            return
        self.forwards += 1
        self._others_forward(1)

    def __enter__(self) -> "SyncedForwards":
        self.forwards = self.padding = 0
        if self.active:
            self._handle = self.model.register_forward_pre_hook(self._before_forward)
            _SYNCED.add(self.model)
        return self

    def __exit__(self, exc_type, exc, traceback) -> None:
        if not self.active:
            return
        try:
            if exc_type is None:
                device = next(self.model.parameters()).device
                while self._others_forward(0):
                    self._padding_now = True
                    try:
                        with torch.no_grad():
                            self.model(input_ids=self.dummy_input_ids.to(device))
                    finally:
                        self._padding_now = False
                    self.padding += 1
        finally:
            self._handle.remove()
            self._handle = None
            _SYNCED.discard(self.model)


class SyncedPhases:
    """How one training run synchronises its phases: :meth:`phase` is the context a phase's
    forwards run in (a fresh :class:`SyncedForwards` on ``model`` when ``on``, else nothing), and
    :meth:`zero_loss` the loss of a process with nothing to train.

    Args:
        model: the trained model (every forward goes through it).
        padding_token_id: the token of the padding forwards (``None``: token 0).
        on: whether to synchronise (several processes, sharded parameters).
    """

    def __init__(self, model: torch.nn.Module, padding_token_id: int | None, on: bool):
        self.model = model
        self.padding_input = torch.tensor([[padding_token_id if padding_token_id is not None else 0]])
        self.on = bool(on)

    def phase(self):
        """The context of one phase. Collectives of other kinds (sums of metrics) run between
        phases, never inside one."""
        return SyncedForwards(self.model, self.padding_input) if self.on else contextlib.nullcontext()

    def zero_loss(self, model: torch.nn.Module, instead_of: torch.Tensor | None = None) -> torch.Tensor:
        """A loss of 0 with a graph to every trainable parameter of ``model`` (the model as the
        Trainer wraps it), for a process with nothing to train or ``instead_of`` a non-finite loss.
        Synchronised, it runs through one forward -- the one ``instead_of`` came from, or one of
        the padding token -- since the backward of every process must follow as many forwards
        with gradients as the others'."""
        if self.on and instead_of is not None:
            return instead_of.nan_to_num(0.0, 0.0, 0.0) * 0.0
        if self.on:
            device = next(self.model.parameters()).device
            return model(input_ids=self.padding_input.to(device)).logits.sum() * 0.0
        return sum((p * 0.0).sum() for p in model.parameters() if p.requires_grad)
