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

They import from :mod:`ricol_trl.envs` (the state formats) and nothing else of the package.
"""

from .babaisai import BabaIsAIExpert, search
from .babyai import BABYAI_ACTIONS, BabyAIPlan, plan_babyai
from .keydoor import KeyDoorValues, exact_advantages, exact_values, optimal_policy

__all__ = [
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
