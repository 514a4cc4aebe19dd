"""Planners: the optimal actions of a state, from the environment's true state.

They are the ground truth of the scripted reflectors' feedback (:mod:`ricol_trl.reflectors`) and
of the ``expert`` estimator's targets, and the reference the advantage estimators are checked
against:

* :mod:`.babyai` -- :func:`~.babyai.plan_babyai`, a shortest-path search with minigrid's rules
  (every optimal action and the distance);
* :mod:`.babaisai` -- :func:`~.babaisai.search`, shortest winning plans of a BabaIsAI level, and
  :class:`~.babaisai.BabaIsAIExpert`, which remembers them per state;
* :mod:`.keydoor` -- the key-door corridor solved exactly: values, advantages and optimal
  policies by backward induction.

:func:`expert_start` turns a planner into the :class:`~ricol_trl.envs.wrappers.ExpertStart`
wrapper of ``RICOLConfig.expert_start`` (training episodes that start part-way along a shortest
solution). They import from :mod:`ricol_trl.envs` (the state formats, the wrapper) and nothing
else of the package.
"""

from typing import Any, Callable

from ..envs.wrappers import ExpertStart

from .babaisai import BabaIsAIExpert, search
from .babyai import BABYAI_ACTIONS, BabyAIPlan, plan_babyai
from .keydoor import KeyDoorValues, exact_advantages, exact_values, optimal_policy

__all__ = [
    "expert_start",
    "start_planner",
    "EXPERT_START_FAMILIES",
    "BabyAIPlan",
    "plan_babyai",
    "BABYAI_ACTIONS",
    "BabaIsAIExpert",
    "search",
    "KeyDoorValues",
    "exact_values",
    "optimal_policy",
    "exact_advantages",
]


def _solve_babyai(state: dict) -> tuple[int | None, list[str]]:
    plan = plan_babyai(state)
    return plan.distance, plan.optimal_actions


#: the environment families whose planner can start episodes (``RICOLConfig.expert_start``)
EXPERT_START_FAMILIES = {"babyai": _solve_babyai}


def start_planner(env_id: str) -> Callable[[dict], tuple[int | None, list[str]]]:
    """The planner that :class:`~ricol_trl.envs.wrappers.ExpertStart` needs for ``env_id``'s
    family; ``ValueError`` for a family that has none."""
    family = str(env_id).split("/", 1)[0]
    if family not in EXPERT_START_FAMILIES:
        raise ValueError(f"expert_start has a planner for {sorted(EXPERT_START_FAMILIES)} environments only, "
                         f"not {env_id!r}: set expert_start=0")
    return EXPERT_START_FAMILIES[family]


def expert_start(fraction: float, seed: int = 0) -> Callable[[Any], ExpertStart]:
    """``wrap(env)``: ``env`` in :class:`~ricol_trl.envs.wrappers.ExpertStart` with its family's
    planner (:func:`start_planner`; BabyAI: :func:`plan_babyai`, its first optimal action in
    ``BABYAI_ACTIONS`` order), ``fraction`` and ``seed``. ``wrap`` raises ``ValueError`` for an
    environment of another family."""
    if not 0.0 <= fraction <= 1.0:
        raise ValueError(f"fraction must lie in [0, 1], got {fraction}")

    def wrap(env: Any) -> ExpertStart:
        return ExpertStart(env, start_planner(getattr(env, "env_id", type(env).__name__)), fraction, seed)

    return wrap
