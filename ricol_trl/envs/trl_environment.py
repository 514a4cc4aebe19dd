"""Environments written for TRL's ``GRPOTrainer(environment_factory=...)``, as ricol-trl text environments.

TRL's environments are plain classes: ``reset(**kwargs)`` starts an episode and returns the first
observation text (or ``None``), every public method is a tool the model may call, and an optional
``get_reward()`` scores the finished episode. :class:`TRLEnvironmentAdapter` plays such an object
through the text-environment protocol of :mod:`ricol_trl.envs.base`:

* ``reset()`` (given ``seed`` when it takes one) -> ``reset(seed)``; its return value is the first
  observation;
* each public method without required arguments -> an action, named after the method;
* the method's return value -> the next observation;
* a ``done`` attribute truthy after a call -> ``terminated``;
* ``get_reward()`` read at the episode's end -> the reward of the last step (0 on every other step).

:func:`as_text_env` makes this decision for anything given as an environment: text environments
pass through, other objects with a ``reset`` method are wrapped. The rollout (``envs`` of
:func:`~ricol_trl.rollout.run_rollouts`, ``env=`` of ``RICOLTrainer``) and :func:`~ricol_trl.envs.make_env`
call it, so a TRL environment class, factory or instance can be given as it is.
"""

from __future__ import annotations

import asyncio
import inspect
import math
import threading
from typing import Any, Callable, Sequence

from .base import TextEnv, is_text_env, validate_action_set

__all__ = ["TRLEnvironmentAdapter", "as_text_env", "NON_TOOL_METHODS"]

#: Public methods that are never actions: TRL's own non-tools (``reset``, ``get_reward``) and
#: ``close``, a lifecycle method the adapter's :meth:`~TRLEnvironmentAdapter.close` calls (TRL would
#: expose it as a tool; playing it as an action would end the environment's resources mid-episode).
NON_TOOL_METHODS = ("reset", "get_reward", "close")


class _EventLoop:
    """An event loop on a daemon thread of its own, for an environment's ``async`` methods (as TRL
    runs them): one loop for the environment's lifetime, so what ``reset`` opens on it (a client
    session) still works in the tools, and it runs even where a loop is already running (a notebook)."""

    def __init__(self):
        self.loop = asyncio.new_event_loop()
        self.thread = threading.Thread(target=self.loop.run_forever, name="TRLEnvironmentAdapter-loop", daemon=True)
        self.thread.start()

    def run(self, awaitable: Any) -> Any:
        async def wait() -> Any:
            return await awaitable

        return asyncio.run_coroutine_threadsafe(wait(), self.loop).result()

    def close(self) -> None:
        self.loop.call_soon_threadsafe(self.loop.stop)
        self.thread.join(timeout=5)
        if not self.thread.is_alive():
            self.loop.close()


def _as_text(value: Any) -> str:
    """An observation as text: ``None`` is ``""``; a list of chat content parts keeps its text parts
    (TRL lets a tool return ``[{"type": "text", "text": ...}, {"type": "image", ...}]``)."""
    if value is None:
        return ""
    if isinstance(value, str):
        return value
    if isinstance(value, list) and all(isinstance(part, dict) for part in value):
        return "\n".join(str(part["text"]) for part in value if part.get("type") == "text" and "text" in part)
    return str(value)


def _required_parameters(method: Callable[..., Any]) -> list[str]:
    """The parameters of a bound method a call without arguments would leave unfilled."""
    try:
        parameters = inspect.signature(method).parameters.values()
    except (TypeError, ValueError):   # a builtin without a signature: assume it takes none
        return []
    return [p.name for p in parameters
            if p.default is inspect.Parameter.empty and p.kind not in (p.VAR_POSITIONAL, p.VAR_KEYWORD)]


def _accepts_keyword(function: Callable[..., Any], name: str) -> bool:
    """Whether ``function`` can be called with the keyword argument ``name``."""
    try:
        parameters = inspect.signature(function).parameters.values()
    except (TypeError, ValueError):
        return False
    return any(p.kind == p.VAR_KEYWORD or (p.name == name and p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY))
               for p in parameters)


def _first_line(text: str | None) -> str:
    lines = inspect.cleandoc(text).splitlines() if text else []
    return lines[0].strip() if lines else ""


class TRLEnvironmentAdapter(TextEnv):
    """Play an environment written for TRL's ``GRPOTrainer(environment_factory=...)`` as a text environment.

    The actions are the wrapped object's tool methods, listed as TRL lists them: the public
    functions of its class (``inspect.getmembers``, hence **sorted by name**), less ``reset``,
    ``get_reward`` and ``close`` (:data:`NON_TOOL_METHODS`). Each must be callable without
    arguments: ricol-trl scores a finite action set, one action per method, and has no way to fill in
    tool arguments. A step calls the method; its return value, as text, is the next observation.

    **Termination and reward.** The episode terminates when the object has a ``done`` attribute
    (not a method) that is truthy after a call. Like TRL, which calls ``get_reward()`` once per
    finished rollout, the adapter reads the episode's reward once, at its end, and gives it to the
    last step; every other step has reward 0, so the episode's return is ``get_reward()`` read at
    its end. The end is whichever comes first:

    * ``done`` becomes truthy: ``terminated=True``;
    * ``max_steps`` steps were played: ``truncated=True``;
    * a step cap outside the adapter (the rollout's ``RolloutSettings.max_episode_steps`` and the
      trainer's ``max_episode_steps``, i.e. :class:`~ricol_trl.envs.wrappers.TimeLimit`) truncates
      the episode: ``TimeLimit`` calls :meth:`on_truncation` on that step and adds the reward to it.

    The last step's ``info["success"]`` is the object's ``success`` attribute when it has one (not
    a method), else ``reward > 0``. Without ``get_reward`` (and without ``reward_fn``) every reward
    is 0.

    **Tool errors.** An exception raised by a tool method does not end the episode: as TRL feeds a
    failing tool's error back to the model, the next observation is ``str({"error": str(error)})``,
    the text TRL shows, and ``info["tool_error"]`` names the exception (``raise_tool_errors=True``
    lets it propagate instead; the rollout then drops the episode). An exception raised by
    ``reset`` or by ``get_reward`` always propagates.

    Text naming no action plays ``fallback_action``, and the next observation says so
    (:meth:`~ricol_trl.envs.base.TextEnv.step`). ``step`` before ``reset`` or after
    the episode ended raises ``RuntimeError``. ``async`` methods (``reset``, tools, ``get_reward``)
    are run to completion on an event loop the adapter keeps on a thread of its own, as TRL does.

    Args:
        env (`object`):
            The TRL environment instance (its class is what ``environment_factory`` builds).
        mission (`str` or `Callable` or `None`, defaults to `None`):
            The goal stated in the instruction: a string, or ``mission(env) -> str`` evaluated after
            every reset (for a goal that ``reset`` draws). ``None``: the first line of the class's
            docstring (``""`` when it has none). TRL puts the task in the prompt or in what ``reset``
            returns; here the first observation is ``reset``'s return value.
        actions (`list[str]` or `None`, defaults to `None`):
            The names of the methods to play, in this order, instead of every tool method.
        ignore_methods_with_arguments (`bool`, defaults to `False`):
            Leave tool methods with required arguments out of the action set instead of raising
            ``ValueError`` (they cannot be played: ricol-trl does not generate tool arguments).
        max_steps (`int` or `None`, defaults to `None`):
            Truncate the episode after this many steps (and read its reward then). ``None``: no cap
            of its own; the episode runs until ``done`` or the rollout's ``max_episode_steps``.
        reward_fn (`Callable` or `None`, defaults to `None`):
            ``reward_fn(env) -> float``, read at the episode's end instead of ``env.get_reward()``
            (e.g. ``lambda env: env.reward`` for an environment scored by a TRL reward function
            that reads ``environments``).
        reset_kwargs (`dict` or `None`, defaults to `None`):
            Extra keyword arguments for every ``reset`` call (TRL passes the dataset row's columns
            there; here there is no dataset row). ``seed`` is passed when ``reset`` takes a
            ``seed`` parameter or ``**kwargs``; otherwise ``reset(seed)`` is deterministic only if the
            environment is.
        fallback_action (`str` or `None`, defaults to `None`):
            The action played for text that names no action. ``None``: the first action.
        raise_tool_errors (`bool`, defaults to `False`):
            Let an exception raised by a tool method propagate instead of showing it as the
            observation.
        env_id (`str` or `None`, defaults to `None`):
            The name of the environment in datasets and logs. ``None``: the class name.

    Raises:
        ValueError: a tool method takes required arguments (the message names it and the fix), a
            name of ``actions`` is not a usable method, there is no usable method, or
            ``fallback_action`` is not an action.
        TypeError: ``env`` has no callable ``reset``.
    """

    def __init__(
        self,
        env: Any,
        mission: str | Callable[[Any], str] | None = None,
        actions: Sequence[str] | None = None,
        ignore_methods_with_arguments: bool = False,
        max_steps: int | None = None,
        reward_fn: Callable[[Any], float] | None = None,
        reset_kwargs: dict[str, Any] | None = None,
        fallback_action: str | None = None,
        raise_tool_errors: bool = False,
        env_id: str | None = None,
    ):
        name = type(env).__name__
        if not callable(getattr(env, "reset", None)):
            raise TypeError(f"{name} has no reset() method: a TRL environment needs reset() (and tool methods)")
        if max_steps is not None and (not isinstance(max_steps, int) or max_steps < 1):
            raise ValueError(f"max_steps must be None or an integer >= 1, got {max_steps!r}")
        self.env = env
        self.env_id = env_id or name
        self.actions = self._tool_names(env, actions, ignore_methods_with_arguments)
        validate_action_set(self.actions)
        self.action_descriptions = [_first_line(inspect.getdoc(getattr(env, a))) for a in self.actions]
        if fallback_action is not None and fallback_action not in self.actions:
            raise ValueError(f"fallback_action {fallback_action!r} is not one of the actions {self.actions}")
        self.fallback_action = fallback_action if fallback_action is not None else self.actions[0]
        self.max_steps = max_steps
        self.reward_fn = reward_fn
        self.reset_kwargs = dict(reset_kwargs or {})
        self.raise_tool_errors = raise_tool_errors
        self._mission = mission
        # the class's own docstring: inspect.getdoc would fall back to a base class's
        self.mission = mission if isinstance(mission, str) else (
            _first_line(type(env).__dict__.get("__doc__")).rstrip(".") if mission is None else "")
        self._steps = 0
        self._phase = "new"   # "new" (never reset), "running", "over": step outside an episode raises
        self._loop: _EventLoop | None = None   # started by the first async call

    def _resolve(self, value: Any) -> Any:
        """``value``, or what it evaluates to when it is awaitable (an ``async`` method's result)."""
        if not inspect.isawaitable(value):
            return value
        if self._loop is None:
            self._loop = _EventLoop()
        return self._loop.run(value)

    @staticmethod
    def _tool_names(env: Any, names: Sequence[str] | None, ignore_with_arguments: bool) -> list[str]:
        """The action set: ``names`` checked, or every tool method TRL would expose that takes no arguments."""
        cls = type(env).__name__
        fix = ("ricol-trl plays a finite set of actions, one per method called without arguments, and does "
               "not generate tool arguments. Give the arguments defaults, wrap the call in a method without "
               "arguments, pass ignore_methods_with_arguments=True to leave such methods out, or list the "
               "methods to play with actions=[...]")
        if names is not None:
            chosen = list(names)
            for method_name in chosen:
                method = getattr(env, method_name, None) if isinstance(method_name, str) else None
                if not callable(method) or method_name in NON_TOOL_METHODS or method_name.startswith("_"):
                    raise ValueError(f"actions: {method_name!r} is not a public tool method of {cls}")
                required = _required_parameters(method)
                if required:
                    raise ValueError(f"{cls}.{method_name}() takes the argument(s) {', '.join(required)}: tool "
                                     f"arguments are not supported. {fix}")
            return chosen
        chosen, skipped = [], []
        # listed on the class, as TRL does: getmembers on the instance would evaluate properties
        for method_name, _ in inspect.getmembers(type(env), predicate=inspect.isfunction):
            if method_name.startswith("_") or method_name in NON_TOOL_METHODS:
                continue
            required = _required_parameters(getattr(env, method_name))
            if not required:
                chosen.append(method_name)
            elif ignore_with_arguments:
                skipped.append(method_name)
            else:
                raise ValueError(f"{cls}.{method_name}() takes the argument(s) {', '.join(required)}: tool "
                                 f"methods with arguments are not supported. {fix}")
        if not chosen:
            left_out = f" ({', '.join(skipped)} take arguments)" if skipped else ""
            raise ValueError(f"{cls} has no public method without required arguments to play as an action"
                             f"{left_out}: define one per action, e.g. `def move_left(self) -> str`")
        return chosen

    def reset(self, seed: int | None = None) -> tuple[str, dict[str, Any]]:
        kwargs = dict(self.reset_kwargs)
        if _accepts_keyword(self.env.reset, "seed"):
            kwargs["seed"] = seed
        observation = _as_text(self._resolve(self.env.reset(**kwargs)))
        if callable(self._mission):
            self.mission = self._mission(self.env)
        self._steps, self._phase = 0, "running"
        return observation, {}

    def play(self, index: int) -> tuple[str, float, bool, bool, dict[str, Any]]:
        if self._phase != "running":
            raise RuntimeError("call reset() before step()" if self._phase == "new" else "the episode is over; call reset()")
        info: dict[str, Any] = {}
        try:
            text = _as_text(self._resolve(getattr(self.env, self.actions[index])()))
        except Exception as error:
            if self.raise_tool_errors:
                raise
            # what TRL's tool loop shows the model for a failing tool
            text = str({"error": str(error)})
            info["tool_error"] = f"{type(error).__name__}: {error}"
        self._steps += 1
        done = getattr(self.env, "done", False)
        terminated = bool(done) and not callable(done)   # a method called `done` is a tool, not the flag
        truncated = not terminated and self.max_steps is not None and self._steps >= self.max_steps
        reward = 0.0
        if terminated or truncated:
            reward, end = self._settle()
            info.update(end)
        return text, reward, terminated, truncated, info

    def on_truncation(self) -> tuple[float, dict[str, Any]]:
        """End the running episode because a step cap outside the adapter cut it: return the
        episode's reward (read now, as at any end of the episode) and the ``info`` entries of its
        last step. :class:`~ricol_trl.envs.wrappers.TimeLimit` calls it on the step it truncates;
        ``(0.0, {})`` when no episode is running (it has already been scored)."""
        if self._phase != "running":
            return 0.0, {}
        return self._settle()

    def _settle(self) -> tuple[float, dict[str, Any]]:
        """The episode's reward, read once at its end, and whether it succeeded; the episode is over."""
        self._phase = "over"
        if self.reward_fn is not None:
            value = self._resolve(self.reward_fn(self.env))
        elif callable(getattr(self.env, "get_reward", None)):
            value = self._resolve(self.env.get_reward())
        else:
            value = 0.0
        value = 0.0 if value is None else value   # TRL reads None as "no reward for this rollout"
        try:
            reward = float(value)
        except (TypeError, ValueError):
            reward = math.nan
        if not math.isfinite(reward):
            raise ValueError(f"{self.env_id}: the episode's reward must be a finite number, got {value!r} "
                             f"from {'reward_fn' if self.reward_fn is not None else 'get_reward()'}")
        success = getattr(self.env, "success", None)
        success = bool(success) if success is not None and not callable(success) else reward > 0
        return reward, {"success": success}

    def close(self) -> None:
        """Close the wrapped environment (its ``close()``, when it has one) and the adapter's event loop."""
        close = getattr(self.env, "close", None)
        try:
            if callable(close):
                self._resolve(close())
        finally:
            if self._loop is not None:
                self._loop.close()
                self._loop = None

    def __repr__(self) -> str:
        return f"{type(self).__name__}({type(self.env).__name__}, actions={self.actions})"


def as_text_env(env: Any, **adapter_kwargs: Any) -> Any:
    """``env`` as a text environment: itself when it already is one (:func:`~ricol_trl.envs.is_text_env`),
    else, when it has a ``reset`` method, a :class:`TRLEnvironmentAdapter` around it (a TRL
    ``environment_factory`` environment).

    Args:
        env (`object`):
            A text environment, or an instance of a TRL environment class.
        **adapter_kwargs:
            Keyword arguments of :class:`TRLEnvironmentAdapter`, used only when ``env`` is wrapped.

    Raises:
        TypeError: ``env`` is neither (a class is refused too: pass an instance, or give the class
            as ``envs`` to the rollout or ``env=`` to the trainer, which call it as a factory).
    """
    if is_text_env(env) and not isinstance(env, type):
        return env
    if isinstance(env, type):
        raise TypeError(f"as_text_env got the class {env.__name__}, not an instance: call it ({env.__name__}())")
    if callable(getattr(env, "reset", None)):
        return TRLEnvironmentAdapter(env, **adapter_kwargs)
    raise TypeError(f"{type(env).__name__} is not an environment: a text environment has reset, step, mission, "
                    "actions and instruction (ricol_trl.envs.base), a TRL environment has reset() and tool methods")
