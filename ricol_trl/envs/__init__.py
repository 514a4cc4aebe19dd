"""Text environments and their registry.

``make_env("babyai/goto")``, ``make_env("babaisai/goto_win")`` or ``make_env("keydoor")`` build an
environment from its id and ``step_cap("babyai/goto")`` reads its own step cap (64);
:func:`as_text_env` turns an environment written for TRL's ``GRPOTrainer(environment_factory=...)``
into one (:class:`TRLEnvironmentAdapter`). Each family lives in its own module, which exposes
``ENV_IDS`` (the ids it serves, without the family prefix) and ``make(name, **kwargs)``; families
are imported only when first used, so importing :mod:`ricol_trl.envs` stays cheap.
"""

from __future__ import annotations

import difflib
import importlib
import numbers
from typing import Any, Callable

from .checker import TextEnvCheckError, check_text_env
from .wrappers import OrderEnforcing, TextEnvWrapper, TimeLimit
from .trl_environment import TRLEnvironmentAdapter, as_text_env
from .base import (
    GymnasiumTextEnv,
    TextEnv,
    invalid_action_notice,
    is_text_env,
    parse_action,
    resolve_action,
    validate_action_set,
)

__all__ = [
    "TextEnv",
    "GymnasiumTextEnv",
    "is_text_env",
    "parse_action",
    "resolve_action",
    "validate_action_set",
    "invalid_action_notice",
    "make_env",
    "step_cap",
    "register_env",
    "list_envs",
    "check_text_env",
    "TextEnvCheckError",
    "TextEnvWrapper",
    "OrderEnforcing",
    "TimeLimit",
    "TRLEnvironmentAdapter",
    "as_text_env",
]

# family prefix -> module (relative to this package) that provides ENV_IDS and make(name, **kw)
_FAMILIES: dict[str, str] = {
    "babyai": ".babyai",
    "babaisai": ".babaisai",
    "keydoor": ".keydoor",
}
_CUSTOM: dict[str, Callable[..., Any]] = {}


def register_env(env_id: str, factory: Callable[..., Any]) -> None:
    """Register ``factory(**kwargs) -> text env`` under ``env_id`` for :func:`make_env`. The factory
    may also build a TRL environment (a class for ``GRPOTrainer(environment_factory=...)``):
    :func:`make_env` wraps it with :func:`as_text_env`."""
    if not env_id or not isinstance(env_id, str):
        raise ValueError("env_id must be a non-empty string")
    _CUSTOM[env_id] = factory


def _family_module(family: str):
    return importlib.import_module(_FAMILIES[family], __name__)


def list_envs() -> list[str]:
    """Every environment id :func:`make_env` accepts."""
    ids = list(_CUSTOM)
    for family in _FAMILIES:
        module = _family_module(family)
        ids += [f"{family}/{name}" if name else family for name in module.ENV_IDS]
    return ids


def make_env(env_id: str, **kwargs: Any):
    """Build the text environment named ``env_id`` (see :func:`list_envs`), wrapped in
    :class:`~ricol_trl.envs.wrappers.OrderEnforcing` (``step`` outside an episode raises;
    ``env.unwrapped`` is the environment itself).

    Raises ``ValueError`` naming the closest known ids when ``env_id`` is unknown.
    """
    if env_id in _CUSTOM:
        return OrderEnforcing(as_text_env(_CUSTOM[env_id](**kwargs)))
    family, _, name = env_id.partition("/")
    if family in _FAMILIES:
        module = _family_module(family)
        if name in module.ENV_IDS:
            return OrderEnforcing(module.make(name, **kwargs))
    known = list_envs()
    close = difflib.get_close_matches(env_id, known, n=5, cutoff=0.5)
    hint = f" Did you mean: {', '.join(close)}?" if close else f" Known ids: {', '.join(known[:12])}, ..."
    raise ValueError(f"unknown environment id {env_id!r}.{hint}")


def step_cap(spec: Any, **env_kwargs: Any) -> int | None:
    """The environment's own step cap, at which an episode is truncated: its ``max_steps``
    (``step_cap("babyai/goto") == 64``; BabyAI pickup 64, the other BabyAI tasks 128, BabaIsAI
    100, key-door ``3 * length``: 21 by default), or ``None`` when it has none.

    Args:
        spec: an environment id (see :func:`list_envs`; the environment is built by
            :func:`make_env` with ``env_kwargs``, read, and closed; an unknown id raises
            :func:`make_env`'s ``ValueError`` naming the closest known ids), or a text-environment
            instance or factory, whose ``max_steps`` attribute is read (nothing is built).
        **env_kwargs: the keyword arguments the id is built with (they may set the cap, e.g.
            ``max_steps`` or key-door's ``length``: ``step_cap("keydoor", length=5) == 15``).
    """
    env = make_env(spec, **env_kwargs) if isinstance(spec, str) else spec
    try:
        cap = getattr(env, "max_steps", None)
        return int(cap) if isinstance(cap, numbers.Integral) else None
    finally:
        if env is not spec and hasattr(env, "close"):
            env.close()
