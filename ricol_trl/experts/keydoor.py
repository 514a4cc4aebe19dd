"""The key-door corridor solved exactly: values, advantages and optimal policies by backward induction.

The corridor (:mod:`ricol_trl.envs.keydoor`) is small enough that the values of any policy are
known: :func:`exact_values` computes ``V[t, pos, has_key]``, ``Q[t, pos, has_key, a]`` and
``A = Q - V`` for every state by backward induction over the finite horizon, for any (possibly
time-dependent, stochastic) policy; :func:`optimal_policy` is the planner of the corridor (the
``expert`` estimator's targets and the scripted reflector's ground truth); :func:`exact_advantages`
gives the advantages of visited states as a tensor, the reference RICL's and Monte-Carlo's
estimates are compared with.

    from ricol_trl.envs import make_env
    from ricol_trl.experts.keydoor import exact_values, optimal_policy

    env = make_env("keydoor")
    values = exact_values(optimal_policy(**env.dynamics_kwargs()), **env.dynamics_kwargs())
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable, Mapping, Sequence

import numpy as np
import torch

from ..envs.keydoor import KeyDoorDynamics, keydoor_dynamics, resolve_start, success_reward_at, transition

__all__ = [
    "KeyDoorValues",
    "exact_values",
    "optimal_policy",
    "uniform_policy",
    "advantage_of",
    "state_distribution",
    "enumerate_states",
    "exact_advantages",
]


@dataclass
class KeyDoorValues:
    """Exact values of a policy in the key-door corridor.

    Arrays are indexed ``[t, pos, has_key(, action)]`` with ``t`` the number of steps already taken
    (``0 .. max_steps - 1`` for decisions), ``pos`` the 0-based cell and ``has_key`` 0 or 1.

    Attributes:
        V: ``[max_steps + 1, length, 2]`` state values; ``V[max_steps] = 0`` (truncation).
        Q: ``[max_steps, length, 2, n_actions]`` action values ``r + gamma * V[t + 1, s']``.
        A: ``[max_steps, length, 2, n_actions]`` advantages ``Q - V[:max_steps, ..., None]``.
        policy: ``[max_steps, length, 2, n_actions]`` the policy table that was evaluated.
        actions: the action names, in index order.

    The door cell (``pos = length - 1``) is terminal: its values are 0 and its policy rows uniform.
    States the dynamics can never reach (e.g. cell 0 without the key when stepping onto it takes
    the key) still get the values of the dynamics applied to them.
    """

    V: np.ndarray
    Q: np.ndarray
    A: np.ndarray
    policy: np.ndarray
    actions: tuple[str, ...]
    length: int
    max_steps: int
    gamma: float
    success_reward: float
    time_penalty: float
    pickup_action: bool

    def _index(self, state: Mapping[str, Any]) -> tuple[int, int, int]:
        return _state_index(state, self.length, self.max_steps)

    def value(self, state: Mapping[str, Any]) -> float:
        """``V(state)`` for a state dict ``{"pos", "has_key", "t"}`` (as in ``info["state"]``)."""
        t, pos, key = _state_index(state, self.length, self.max_steps, allow_final=True)
        return float(self.V[t, pos, key])

    def q_value(self, state: Mapping[str, Any], action: int | str) -> float:
        """``Q(state, action)``; ``action`` is an index or an action name."""
        t, pos, key = self._index(state)
        return float(self.Q[t, pos, key, _action_index(action, self.actions)])

    def advantage(self, state: Mapping[str, Any], action: int | str) -> float:
        """``A(state, action) = Q - V``; ``action`` is an index or an action name."""
        t, pos, key = self._index(state)
        return float(self.A[t, pos, key, _action_index(action, self.actions)])

    def initial_value(self, start: int | str = "middle") -> float:
        """Expected return of an episode from ``start`` (``"random"``: averaged over start cells)."""
        start = resolve_start(start, self.length)
        if start == "random":
            return float(self.V[0, 1 : self.length - 1, 0].mean())
        return float(self.V[0, start, 0])


def _state_index(state: Mapping[str, Any], length: int, max_steps: int, allow_final: bool = False) -> tuple[int, int, int]:
    if not isinstance(state, Mapping) or not {"pos", "has_key", "t"} <= set(state):
        raise ValueError(f"state must be a dict with keys 'pos', 'has_key', 't' (info['state']), got {state!r}")
    pos, key, t = state["pos"], state["has_key"], state["t"]
    if not 0 <= int(pos) <= length - 1:
        raise ValueError(f"pos {pos} outside 0..{length - 1}")
    last = max_steps if allow_final else max_steps - 1
    if not 0 <= int(t) <= last:
        raise ValueError(f"t {t} outside 0..{last} (no decision is taken at t = max_steps = {max_steps})")
    return int(t), int(pos), int(bool(key))


def _action_index(action: int | str, actions: Sequence[str]) -> int:
    if isinstance(action, str):
        if action not in actions:
            raise ValueError(f"{action!r} is not one of the actions {list(actions)}")
        return list(actions).index(action)
    if isinstance(action, bool) or not isinstance(action, (int, np.integer)) or not 0 <= action < len(actions):
        raise ValueError(f"action index {action!r} outside 0..{len(actions) - 1}")
    return int(action)


def _state_dict(t: int, pos: int, key: int) -> dict[str, Any]:
    return {"pos": int(pos), "has_key": bool(key), "t": int(t)}


def _policy_table(policy: Any, spec: KeyDoorDynamics, atol: float = 1e-6) -> np.ndarray:
    """Validate ``policy`` and return it as a ``[T, L, 2, A]`` table (door rows set uniform)."""
    T, L, A = spec.max_steps, spec.length, spec.n_actions
    live = slice(0, L - 1)
    if callable(policy) and not isinstance(policy, np.ndarray):
        table = np.full((T, L, 2, A), 1.0 / A)
        for t in range(T):
            for pos in range(L - 1):
                for key in (0, 1):
                    state = _state_dict(t, pos, key)
                    probs = policy(dict(state))
                    table[t, pos, key] = _probability_row(probs, spec.actions, state)
    else:
        try:
            table = np.array(policy, dtype=float)
        except (TypeError, ValueError) as error:
            raise TypeError(
                "policy must be a probability table (numpy array) or a callable state_dict -> probabilities"
            ) from error
        expected = f"(max_steps, length, 2, n_actions) = {(T, L, 2, A)} or (length, 2, n_actions) = {(L, 2, A)}"
        if table.shape == (L, 2, A):
            table = np.broadcast_to(table, (T, L, 2, A)).copy()
        elif table.shape != (T, L, 2, A):
            raise ValueError(f"policy table has shape {table.shape}; expected {expected}")
        table[:, L - 1] = 1.0 / A
    rows = table[:, live]
    bad = ~np.isfinite(rows).all(axis=-1)
    if bad.any():
        t, pos, key = np.argwhere(bad)[0]
        raise ValueError(f"policy has non-finite probabilities at {_state_dict(t, pos, key)}: {rows[t, pos, key]}")
    bad = (rows < -atol).any(axis=-1)
    if bad.any():
        t, pos, key = np.argwhere(bad)[0]
        raise ValueError(f"policy has negative probabilities at {_state_dict(t, pos, key)}: {rows[t, pos, key]}")
    sums = rows.sum(axis=-1)
    bad = np.abs(sums - 1.0) > atol
    if bad.any():
        t, pos, key = np.argwhere(bad)[0]
        raise ValueError(
            f"policy probabilities sum to {sums[t, pos, key]:.6g}, not 1, at {_state_dict(t, pos, key)}: "
            f"{rows[t, pos, key]}"
        )
    return np.clip(table, 0.0, None)


def _probability_row(probs: Any, actions: Sequence[str], state: Mapping[str, Any]) -> np.ndarray:
    if isinstance(probs, Mapping):
        unknown = [a for a in probs if a not in actions]
        if unknown:
            raise ValueError(f"policy returned probabilities for unknown actions {unknown} at {dict(state)}")
        return np.array([float(probs.get(a, 0.0)) for a in actions])
    try:
        row = np.asarray(probs, dtype=float)
    except (TypeError, ValueError) as error:
        raise ValueError(f"policy returned {probs!r} at {dict(state)}; expected {len(actions)} probabilities") from error
    if row.shape != (len(actions),):
        raise ValueError(
            f"policy returned shape {row.shape} at {dict(state)}; expected {len(actions)} probabilities "
            f"(one per action {list(actions)})"
        )
    return row


def _transition_arrays(spec: KeyDoorDynamics) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Next pos, next key and success flag for every (pos, key, action), door rows included."""
    L, A = spec.length, spec.n_actions
    next_pos = np.full((L, 2, A), L - 1, dtype=int)
    next_key = np.ones((L, 2, A), dtype=int)
    success = np.zeros((L, 2, A), dtype=bool)
    for pos in range(L - 1):
        for key in (0, 1):
            for a in range(A):
                p, k, s, _ = transition(pos, bool(key), a, length=L, pickup_action=spec.pickup_action)
                next_pos[pos, key, a], next_key[pos, key, a], success[pos, key, a] = p, int(k), s
    return next_pos, next_key, success


def _backward(spec: KeyDoorDynamics, gamma: float, table: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
    """Backward induction. ``table=None`` maximises (optimal values) instead of evaluating."""
    T, L, A = spec.max_steps, spec.length, spec.n_actions
    next_pos, next_key, success = _transition_arrays(spec)
    rewards = np.array(
        [success_reward_at(t + 1, max_steps=T, success_reward=spec.success_reward, time_penalty=spec.time_penalty) for t in range(T)]
    )
    V = np.zeros((T + 1, L, 2))
    Q = np.zeros((T, L, 2, A))
    for t in range(T - 1, -1, -1):
        q = np.where(success, rewards[t], gamma * V[t + 1][next_pos, next_key])
        q[L - 1] = 0.0
        Q[t] = q
        if table is None:
            V[t] = q.max(axis=-1)
        else:
            V[t] = (table[t] * q).sum(axis=-1)
        V[t, L - 1] = 0.0
    return V, Q


def _check_gamma(gamma: Any) -> float:
    gamma = float(gamma)
    if not 0.0 <= gamma <= 1.0:
        raise ValueError(f"gamma must be in [0, 1], got {gamma}")
    return gamma


def exact_values(
    policy: np.ndarray | Callable[[dict[str, Any]], Any],
    length: int = 7,
    max_steps: int | None = None,
    gamma: float = 1.0,
    *,
    success_reward: float = 1.0,
    time_penalty: float = 0.9,
    pickup_action: bool = False,
) -> KeyDoorValues:
    """Exact ``V``, ``Q`` and advantages ``A = Q - V`` of ``policy`` by backward induction.

    Args:
        policy: either a table of action probabilities, shape ``[max_steps, length, 2, n_actions]``
            (time-dependent) or ``[length, 2, n_actions]`` (stationary), indexed by ``(t, pos,
            has_key)``; or a callable ``policy(state_dict) -> probabilities`` taking
            ``{"pos": int, "has_key": bool, "t": int}`` (the format of ``info["state"]``) and
            returning one probability per action (a sequence, or a dict ``{action name: p}``).
            Rows for the door cell are ignored (the callable is not asked about it).
        length: the corridor's length, as in :class:`KeyDoorEnv`.
        max_steps: as in :class:`KeyDoorEnv` (defaults to ``3 * length``).
        success_reward: as in :class:`KeyDoorEnv`.
        time_penalty: as in :class:`KeyDoorEnv`.
        pickup_action: as in :class:`KeyDoorEnv`.
        gamma: discount factor in ``[0, 1]`` (the environment's returns are undiscounted: 1).

    Returns:
        :class:`KeyDoorValues` with ``V [max_steps + 1, length, 2]`` (``V[max_steps] = 0``),
        ``Q`` and ``A`` ``[max_steps, length, 2, n_actions]``.

    Raises:
        ValueError: for a wrongly shaped table, negative or non-finite probabilities, rows that
            do not sum to 1 (within 1e-6), or invalid corridor parameters.
    """
    spec = keydoor_dynamics(length, max_steps, success_reward, time_penalty, pickup_action)
    gamma = _check_gamma(gamma)
    table = _policy_table(policy, spec)
    V, Q = _backward(spec, gamma, table)
    A = Q - V[: spec.max_steps, :, :, None]
    return KeyDoorValues(
        V=V,
        Q=Q,
        A=A,
        policy=table,
        actions=spec.actions,
        length=spec.length,
        max_steps=spec.max_steps,
        gamma=gamma,
        success_reward=spec.success_reward,
        time_penalty=spec.time_penalty,
        pickup_action=spec.pickup_action,
    )


def optimal_policy(
    length: int = 7,
    max_steps: int | None = None,
    gamma: float = 1.0,
    *,
    success_reward: float = 1.0,
    time_penalty: float = 0.9,
    pickup_action: bool = False,
    tie_break: str = "first",
    atol: float = 1e-12,
) -> np.ndarray:
    """An optimal policy table ``[max_steps, length, 2, n_actions]`` by backward induction on ``V*``.

    ``tie_break="first"`` puts probability 1 on the lowest-index optimal action (a deterministic
    policy); ``"uniform"`` spreads it evenly over all actions within ``atol`` of the best. With a
    positive ``time_penalty`` the optimal action is unique wherever success is still possible in
    the remaining steps; ties occur only where it is not (every action is worth 0) or with
    ``time_penalty=0``. Evaluate it with :func:`exact_values`.
    """
    if tie_break not in ("first", "uniform"):
        raise ValueError(f"tie_break must be 'first' or 'uniform', got {tie_break!r}")
    spec = keydoor_dynamics(length, max_steps, success_reward, time_penalty, pickup_action)
    _, Q = _backward(spec, _check_gamma(gamma), None)
    best = Q >= Q.max(axis=-1, keepdims=True) - atol
    if tie_break == "first":
        table = np.zeros_like(Q)
        first = best.argmax(axis=-1)
        np.put_along_axis(table, first[..., None], 1.0, axis=-1)
    else:
        table = best / best.sum(axis=-1, keepdims=True)
    table[:, spec.length - 1] = 1.0 / spec.n_actions
    return table


def uniform_policy(length: int = 7, max_steps: int | None = None, *, pickup_action: bool = False) -> np.ndarray:
    """The uniformly random policy as a table ``[max_steps, length, 2, n_actions]``."""
    spec = keydoor_dynamics(length, max_steps, 1.0, 0.0, pickup_action)
    return np.full((spec.max_steps, spec.length, 2, spec.n_actions), 1.0 / spec.n_actions)


def advantage_of(values: KeyDoorValues, state: Mapping[str, Any], action: int | str) -> float:
    """The exact advantage ``A(state, action)`` from :func:`exact_values`' result.

    ``state`` is the state the action was taken in, i.e. the ``info["state"]`` returned together
    with the observation that preceded the action (``{"pos", "has_key", "t"}``); ``action`` is an
    index into ``values.actions`` or the action's name (``info["action_played"]``).
    """
    return values.advantage(state, action)


def state_distribution(
    policy: np.ndarray | Callable[[dict[str, Any]], Any],
    length: int = 7,
    max_steps: int | None = None,
    start: int | str = "middle",
    *,
    pickup_action: bool = False,
) -> np.ndarray:
    """Probability ``d[t, pos, has_key]`` that an episode is still running in that state at step ``t``.

    Shape ``[max_steps, length, 2]``. ``start`` as in :class:`KeyDoorEnv` (``"random"``: uniform
    start cell). ``d[t].sum()`` is the probability the episode lasts more than ``t`` steps, so
    ``d.sum()`` is the expected episode length; use ``d`` to weight per-state advantage errors by
    how often the policy visits each state. The reward parameters do not affect it.
    """
    spec = keydoor_dynamics(length, max_steps, 1.0, 0.0, pickup_action)
    table = _policy_table(policy, spec)
    start = resolve_start(start, spec.length)
    T, L = spec.max_steps, spec.length
    next_pos, next_key, success = _transition_arrays(spec)
    d = np.zeros((T, L, 2))
    if start == "random":
        d[0, 1 : L - 1, 0] = 1.0 / (L - 2)
    else:
        d[0, start, 0] = 1.0
    for t in range(T - 1):
        flow = d[t][..., None] * table[t] * ~success  # probability mass that moves on, per action
        flow[L - 1] = 0.0
        np.add.at(d[t + 1], (next_pos, next_key), flow)
    return d


def enumerate_states(
    length: int = 7,
    max_steps: int | None = None,
    start: int | str | None = None,
    *,
    pickup_action: bool = False,
) -> list[dict[str, Any]]:
    """Every decision state ``{"pos", "has_key", "t"}`` (door cell excluded).

    With ``start`` given, only the states some episode from ``start`` can reach (under a policy
    that tries every action) are listed. Order: by ``t``, then ``pos``, then ``has_key``.
    """
    spec = keydoor_dynamics(length, max_steps, 1.0, 0.0, pickup_action)
    reachable = None
    if start is not None:
        uniform = uniform_policy(spec.length, spec.max_steps, pickup_action=spec.pickup_action)
        reachable = state_distribution(uniform, spec.length, spec.max_steps, start, pickup_action=spec.pickup_action) > 0
    return [
        _state_dict(t, pos, key)
        for t in range(spec.max_steps)
        for pos in range(spec.length - 1)
        for key in (0, 1)
        if reachable is None or reachable[t, pos, key]
    ]


def exact_advantages(values: KeyDoorValues, states: Sequence[Mapping[str, Any]], actions: Sequence[int | str] | None = None) -> torch.Tensor:
    """Exact advantages ``A^pi(s, a) = Q^pi(s, a) - V^pi(s)`` on the key-door task, from the DP.

    Args:
        values: :class:`KeyDoorValues` (from ``exact_values(policy, ...)``).
        states: the visited states, ``{"pos", "has_key", "t"}`` dicts (``info["state"]`` of the
            observation the action answered).
        actions: the actions taken (indices or names, e.g. ``info["action_played"]``), one per state;
            ``None`` returns the whole advantage vector of each state.

    Returns:
        ``[N]`` float64 ``A(s_n, a_n)`` when ``actions`` is given, else ``[N, n_actions]`` with
        ``A(s_n, a)`` for every action ``a`` (zero mean under ``values.policy``).
    """
    states = list(states)
    n_actions = len(values.actions)
    if actions is None:
        rows = [[values.advantage(s, a) for a in range(n_actions)] for s in states]
        return torch.tensor(rows, dtype=torch.float64).reshape(len(states), n_actions)
    actions = list(actions)
    if len(actions) != len(states):
        raise ValueError(f"shape mismatch: {len(states)} states but {len(actions)} actions")
    return torch.tensor([values.advantage(s, a) for s, a in zip(states, actions)], dtype=torch.float64)
