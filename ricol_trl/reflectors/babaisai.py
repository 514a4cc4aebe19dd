"""Scripted hindsight feedback for BabaIsAI: the planning expert's plans (:mod:`ricol_trl.experts.babaisai`) in words."""

from __future__ import annotations

import json
from typing import Any

from ..envs.babaisai import ACTIONS
from ..experts.babaisai import BabaIsAIExpert, as_game, explain_plan, search
from .base import Reflection, ScriptedReflector, action_of

__all__ = ["BabaIsAIReflector"]


class BabaIsAIReflector(ScriptedReflector):
    """Scripted hindsight feedback for BabaIsAI from the planning expert's searches.

    Args:
        expert: the :class:`~ricol_trl.experts.babaisai.BabaIsAIExpert` to plan with (default: a
            new one built with ``expert_kwargs``).
        **expert_kwargs: passed to the expert's constructor (e.g. ``max_nodes``).

    The feedback is :meth:`feedback_for_state` on the row's ``env_state``: whether the action was on a shortest winning path and, if not, which action
    leads toward a win and why (the rules the plan makes or breaks and the WIN object it reaches).
    ``recommended_action`` is the action taken when it starts a shortest win, else the first action
    of the expert's plan; ``optimal_actions`` are the plan's optimal first actions. No feedback when
    the expert finds no win within its budget.
    """

    name = "babaisai-hindsight"

    def __init__(self, expert: Any = None, **expert_kwargs: Any):
        self._expert = expert
        self._expert_kwargs = expert_kwargs

    @property
    def expert(self):
        """The planning expert (built on first use)."""
        if self._expert is None:
            self._expert = BabaIsAIExpert(**self._expert_kwargs)
        return self._expert

    def settings(self) -> dict[str, Any]:
        """The expert's plain settings (its search budget)."""
        return {"expert": {k: v for k, v in vars(self.expert).items()
                           if isinstance(v, (int, float, str, bool)) and not k.startswith("_")}}

    def _plan(self, state: dict[str, Any]) -> tuple[list[str] | None, list[str] | None]:
        """(a winning plan or None, the optimal first actions or None)."""
        result = self.expert.search(state)
        actions = getattr(result, "actions", None)
        if actions:
            first = list(getattr(result, "first_actions", None) or [actions[0]])
            return list(actions), first
        route = getattr(result, "unproven_actions", None)
        return (list(route) if route else None), None

    @staticmethod
    def _recommend(taken: str, plan: list[str], optimal: list[str] | None) -> str:
        return taken if optimal and taken in optimal else plan[0]

    def feedback_for(self, row: dict[str, Any], recommended_action: str) -> str:
        """Feedback for the row's state recommending ``recommended_action``: the expert's own text
        when it is the expert's recommendation, else the same phrasing built around a winning plan
        that starts with ``recommended_action`` (for :class:`~ricol_trl.reflectors.NoisyReflector`)."""
        state = self.state_of(row)
        taken = action_of(row).strip().lower()
        plan, optimal = self._plan(state)
        if plan and recommended_action == self._recommend(taken, plan, optimal):
            text = self.feedback_for_state(state, taken)
            if text:
                return text
        why = ""
        try:
            game = as_game(state)
            child = game.copy()
            child.step(recommended_action)
            rest = search(child, max_nodes=self.expert.max_nodes).actions
            if rest is not None and recommended_action != "idle":
                why = ": " + explain_plan(game, [recommended_action] + list(rest))
        except Exception:  # noqa: BLE001 - the explanation is optional
            why = ""
        if recommended_action == taken:
            return f"Good move: '{taken}' is on a shortest path to a win{why}."
        return f"'{taken}' is not on a shortest path to a win. Instead, '{recommended_action}' leads toward a win{why}."

    def feedback_for_state(self, state: Any, action_taken: str) -> str | None:
        """Feedback on playing ``action_taken`` at ``state`` (the ``info["state"]`` the action was
        chosen from), or ``None`` when the planner finds no win from there within its budget.

        Says whether the action was on a shortest winning path and, if not, which action leads
        toward a win and why (the rules the plan makes or breaks and the WIN object it reaches).
        When the budget only yielded a winning route not proven shortest, the feedback is based
        on that route and says so.
        """
        game = as_game(state)
        result = self.expert.search(game)
        taken = str(action_taken).strip().lower()
        if result.actions is None:
            route = result.unproven_actions
            if route is None:
                return None
            why = explain_plan(game, route).replace("the shortest win", "a winning route")
            if taken == route[0]:
                return f"Good move: '{taken}' starts a winning route ({len(route)} steps from here): {why}."
            return f"'{route[0]}' leads toward a win: {why}."
        best = result.actions[0]
        steps = len(result.actions)
        why = explain_plan(game, result.actions)
        if taken in result.first_actions:
            own = result.actions if taken == best else None
            if own is None:
                child = game.copy()
                child.step(taken)
                rest = search(child, max_nodes=self.expert.max_nodes, max_depth=steps - 1).actions
                own = [taken] + rest if rest is not None else None
            detail = explain_plan(game, own) if own is not None else why
            return f"Good move: '{taken}' is on a shortest path to a win ({steps} steps from here): {detail}."
        if taken not in ACTIONS:
            reason = f"'{taken}' is not a valid action, so nothing moved"
        elif taken == "idle":
            reason = "'idle' wastes a step: nothing moves"
        else:
            child = game.copy()
            child.step(taken)
            if child.reference_position() is None:
                reason = f"'{taken}' breaks the rule that makes you YOU, which restarts the level"
            elif child.key() == game.key():
                reason = f"'{taken}' is blocked here: nothing moves"
            else:
                reason = f"'{taken}' is not on a shortest path to a win"
        others = [a for a in result.first_actions if a != best]
        also = " (so would " + " or ".join(f"'{a}'" for a in others) + ")" if others else ""
        return f"{reason}. Instead, '{best}' leads toward a win{also}: {why}."

    def reflect_row(self, row: dict[str, Any]) -> Reflection:
        """The reflection for one row."""
        state = self.state_of(row)
        if state is None:
            return Reflection(feedback=None, raw=json.dumps({"error": "no env_state"}))
        taken = action_of(row).strip().lower()
        try:
            plan, optimal = self._plan(state)
            feedback = self.feedback_for_state(state, taken)
        except (KeyError, TypeError, ValueError) as error:
            return Reflection(feedback=None, error=f"unreadable env_state: {error}")
        raw = json.dumps({"plan": plan, "optimal_actions": optimal})
        if plan is None or feedback is None:
            return Reflection(feedback=None, raw=raw)
        recommended = self._recommend(taken, plan, optimal)
        return Reflection(feedback=feedback, raw=raw, recommended_action=recommended, optimal_actions=optimal)

    def __repr__(self) -> str:
        return "BabaIsAIReflector()"
