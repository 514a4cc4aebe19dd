"""A planning expert for BabaIsAI: shortest winning plans by search over game states.

:func:`search` is a breadth-first search over game states -- the full grid contents, so the
positions of every pushable block and every YOU object (and anything a NOUN IS NOUN rule stacked)
-- with a node budget, using the game's own step function
(:func:`~ricol_trl.envs.babaisai.engine.advance`), so a plan is exactly what the environment will
do. It returns a shortest action sequence (optimal in steps) when it proves one within the budget.
By default the walks between pushes are compressed (``method="push"``: a breadth-first walk inside
each node, and a best-first search over the states after pushes ordered by cost plus the admissible
:func:`lower_bound`, i.e. A*, which keeps it optimal); ``method="bfs"`` is the plain
one-action-per-edge search, kept as a reference (all of them find plans of the same length).

``idle`` is never part of a plan (it changes nothing); states with no YOU reference are dead ends
(BALROG would reset the level there), except that the step that wins counts even if it breaks the
YOU rule.

:class:`BabaIsAIExpert` remembers its searches per state, for the scripted reflector
(:class:`ricol_trl.reflectors.BabaIsAIReflector`), which puts the plans into words.
"""

from __future__ import annotations

from collections import OrderedDict
from dataclasses import dataclass, field
from typing import Any, Sequence

from ..envs.babaisai.engine import ACTIONS, NOUN_TO_OBJ, OBJ_CODE_TO_NAME, RULE_BLOCKS, SOLID, BabaIsAIGame, RuleSet, advance, parse_rules

_RULE_CODES = RULE_BLOCKS

__all__ = [
    "DEFAULT_MAX_NODES",
    "SearchResult",
    "search",
    "plan",
    "lower_bound",
    "explain_plan",
    "BabaIsAIExpert",
    "as_game",
]

#: Default node budget (states expanded) of :func:`search`.
DEFAULT_MAX_NODES = 200_000

_MOVES = (1, 2, 3, 4)  # up, right, down, left (idle never helps)


@dataclass
class SearchResult:
    """What :func:`search` found.

    Attributes:
        actions: a shortest winning action sequence, or ``None``.
        nodes: states expanded.
        generated: distinct states stored.
        exhausted: ``True`` when every reachable state within the depth limit was searched (so
            ``actions is None`` means there is no win within the remaining steps); ``False`` when
            the node budget stopped the search.
        first_actions: every first action that starts *some* shortest winning sequence (empty
            without a plan).
        first_actions_complete: whether ``first_actions`` is known to be complete (it may not be
            when the budget ran out in the layer where the win was found).
        cost_bound: every winning plan from the state is at least this long (the search has
            proved it); equal to ``len(actions)`` for a plan.
    """

    actions: list[str] | None
    nodes: int
    generated: int
    exhausted: bool
    first_actions: list[str] = field(default_factory=list)
    first_actions_complete: bool = True
    cost_bound: int = 0
    #: A winning sequence found before the budget ran out but not proven shortest (else None).
    unproven_actions: list[str] | None = None

    @property
    def solved(self) -> bool:
        """Whether a plan was found."""
        return self.actions is not None


def as_game(state_or_game: Any) -> BabaIsAIGame:
    """A game from a game, a :class:`~ricol_trl.envs.babaisai.BabaIsAIEnv` or a recorded ``info["state"]``."""
    if isinstance(state_or_game, BabaIsAIGame):
        return state_or_game
    game = getattr(state_or_game, "game", None)  # a BabaIsAIEnv
    if isinstance(game, BabaIsAIGame):
        return game
    return BabaIsAIGame.from_state(state_or_game)


def _key_has_reference(key: str, last_you: str | None) -> bool:
    """Whether some cell's top is ``last_you`` in a ``","``-joined grid key."""
    if last_you is None:
        return False
    return (last_you + ",") in key or key.endswith(last_you)


def _key_you_cells(key: str, you: frozenset) -> list[int]:
    """Ascending indices of the cells whose top is in ``you``, from a ``","``-joined grid key."""
    found = []
    padded = key + ","
    for code in you:
        needle = code + ","
        position = padded.find(needle)
        while position >= 0:
            found.append(padded.count(",", 0, position))
            position = padded.find(needle, position + 2)
    found.sort()
    return found


def search(
    state_or_game: Any,
    max_nodes: int = DEFAULT_MAX_NODES,
    max_depth: int | None = None,
    method: str = "push",
    all_first_actions: bool = False,
    heuristic: bool = True,
) -> SearchResult:
    """Search for a shortest win from a game, env or ``info["state"]`` snapshot.

    Args:
        state_or_game: a :class:`BabaIsAIGame`, a :class:`BabaIsAIEnv` or a state dict / JSON.
        max_nodes: node budget (states expanded).
        max_depth: longest plan considered; default: the steps left (``max_steps - step``), since a
            later win does not count.
        method: ``"bfs"``, plain breadth-first search, one node per game state and one edge per
            action; or ``"push"`` (default), the same search with the walks compressed: from a
            state with a single YOU object and no NOUN IS NOUN rule, a breadth-first walk over the
            free cells finds every cell YOU can reach without changing anything else, and only the
            states after a move that changes more than YOU's position (a push) are nodes, with
            edge cost walk length + 1, searched best-first (every other state is expanded action by
            action as in ``"bfs"``). Both return a shortest plan; the second expands one to three
            orders of magnitude fewer nodes on the two-room levels.
        all_first_actions: also find every optimal first action (``"bfs"`` always does; for
            ``"push"`` this costs up to four more bounded searches).
        heuristic: order the ``"push"`` search by cost + :func:`lower_bound` (A*, default) rather
            than by cost alone (uniform-cost search); both are optimal, the bound prunes the
            hardest two-room levels by one to two orders of magnitude.
    """
    game = as_game(state_or_game)
    if max_depth is None:
        max_depth = game.max_steps - game.step_count
    if method == "bfs":
        return _bfs(game, max_nodes, max_depth)
    if method != "push":
        raise ValueError(f"method must be 'bfs' or 'push', not {method!r}")
    result = _push_search(game, max_nodes, max_depth, heuristic)
    if all_first_actions and result.actions is not None:
        best = len(result.actions)
        first = []
        complete = True
        for action in _MOVES:
            name = ACTIONS[action]
            if name == result.actions[0]:
                first.append(name)
                continue
            child = game.copy()
            _, _, won = child.step(action)
            if won:
                first.append(name)  # (only when best == 1)
                continue
            if best == 1 or child.reference_position() is None or child.key() == game.key():
                continue
            sub = _push_search(child, max_nodes, best - 1, heuristic)
            if sub.actions is not None:
                first.append(name)
            elif not sub.exhausted:
                complete = False
        result.first_actions = first
        result.first_actions_complete = complete
    return result


def _bfs(game: BabaIsAIGame, max_nodes: int, max_depth: int) -> SearchResult:
    width = game.width
    root = ",".join(game.cells)
    parents: dict[str, tuple[str, int] | None] = {root: None}
    frontier: list[tuple[str, RuleSet]] = [(root, parse_rules(game.cells, width))]
    masks: dict[str, int] = {root: 0}
    nodes = 0
    depth = 0
    while frontier and depth < max_depth:
        next_frontier: list[tuple[str, RuleSet]] = []
        next_masks: dict[str, int] = {}
        wins: list[tuple[str, int, int]] = []
        budget_hit = False
        for key, ruleset in frontier:
            if nodes >= max_nodes:
                budget_hit = True
                break
            nodes += 1
            if not ruleset.you:
                continue
            cells = key.split(",")
            you_cells = _key_you_cells(key, ruleset.you)
            mask = masks[key]
            for action in _MOVES:
                child = cells.copy()
                won, after = advance(child, width, action, ruleset, you_cells)
                child_mask = mask or (1 << action)
                if won:
                    wins.append((key, action, child_mask))
                    continue
                child_key = ",".join(child)
                if child_key in parents:
                    if child_key in next_masks:
                        next_masks[child_key] |= child_mask
                    continue
                if not _key_has_reference(child_key, after.last_you):
                    continue
                parents[child_key] = (key, action)
                next_masks[child_key] = child_mask
                next_frontier.append((child_key, after))
        if wins:
            key, action, _ = wins[0]
            path = [action]
            while parents[key] is not None:
                key, previous = parents[key]
                path.append(previous)
            path.reverse()
            union = 0
            for _, _, m in wins:
                union |= m
            first = [ACTIONS[a] for a in _MOVES if union & (1 << a)]
            return SearchResult(
                [ACTIONS[a] for a in path],
                nodes,
                len(parents),
                False,
                first,
                first_actions_complete=not budget_hit,
                cost_bound=len(path),
            )
        if budget_hit:
            return SearchResult(None, nodes, len(parents), False, cost_bound=depth + 1)
        frontier = next_frontier
        masks = next_masks
        depth += 1
    return SearchResult(None, nodes, len(parents), True, cost_bound=depth + 1)


_INF = 10**9
_OBJECT_CODES = frozenset("blkdw")


_FORM_MEMO: dict[tuple, int] = {}


def _form_cost(nouns: tuple, is_cells: tuple, targets: tuple) -> int:
    """Lower bound on the steps to line up ``noun is target`` from the given block positions.

    In one step every block moves at most one cell, all in the same direction, so the offset
    between two blocks changes by at most one (L1) per step. Memoised (searches revisit the same
    block positions many times).
    """
    memo_key = (nouns, is_cells, targets)
    best = _FORM_MEMO.get(memo_key)
    if best is not None:
        return best
    best = _INF
    for nx, ny in nouns:
        for ix, iy in is_cells:
            for ox, oy in ((1, 0), (0, 1)):
                a = abs(ix - nx - ox) + abs(iy - ny - oy)
                if a >= best:
                    continue
                for tx, ty in targets:
                    b = abs(tx - nx - 2 * ox) + abs(ty - ny - 2 * oy)
                    m = a if a > b else b
                    if m < best:
                        best = m
    if len(_FORM_MEMO) > 500_000:
        _FORM_MEMO.clear()
    _FORM_MEMO[memo_key] = best
    return best


_READY_MEMO: dict[tuple, tuple[dict, dict]] = {}


def _readiness(signature: tuple, width: int, win: frozenset, you: frozenset) -> tuple[dict, dict]:
    """For each object code: lower bounds on the steps until it is WIN and until it is YOU, from
    the rule blocks' positions (``signature``: (cell, code) of every rule block)."""
    memo_key = (signature, width)
    found = _READY_MEMO.get(memo_key)
    if found is not None:
        return found
    nouns: dict[str, list] = {}
    is_cells: list = []
    you_blocks: list = []
    win_blocks: list = []
    for k, code in signature:
        position = (k % width, k // width)
        if code in NOUN_TO_OBJ:
            nouns.setdefault(NOUN_TO_OBJ[code], []).append(position)
        elif code == "I":
            is_cells.append(position)
        elif code == "Y":
            you_blocks.append(position)
        elif code == "V":
            win_blocks.append(position)
    is_t = tuple(is_cells)
    noun_t = {code: tuple(positions) for code, positions in nouns.items()}

    def ready(code: str, blocks: tuple, active: frozenset) -> int:
        if code in active:
            return 0
        own = noun_t.get(code)
        if not own or not blocks:
            return _INF
        best = _form_cost(own, is_t, blocks)
        for other, positions in noun_t.items():  # through a transformation code -> other
            if other == code:
                continue
            direct = _form_cost(own, is_t, positions)
            if direct >= best:
                continue
            then = 0 if other in active else _form_cost(positions, is_t, blocks)
            best = min(best, max(direct, then))
        return max(best, 1)

    win_t, you_t = tuple(win_blocks), tuple(you_blocks)
    found = (
        {code: ready(code, win_t, win) for code in _OBJECT_CODES},
        {code: ready(code, you_t, you) for code in _OBJECT_CODES},
    )
    if len(_READY_MEMO) > 200_000:
        _READY_MEMO.clear()
    _READY_MEMO[memo_key] = found
    return found


def lower_bound(cells: list[str], width: int, ruleset: RuleSet) -> int:
    """An admissible lower bound on the steps to a win from a state (``_INF``: no win possible).

    The win is YOU entering (or, being WIN, bumping on) the cell of an object that is WIN then.
    For every object cell ``c`` of type ``A``: ``A`` must be WIN by then -- already, or after
    lining up ``A is win`` (or ``A is X`` with ``X`` WIN) -- and some object must walk there:
    a YOU object, or an object that becomes YOU after lining up ``... is you`` first. The bound is
    the minimum over ``c`` of ``max(steps to make A WIN + 1, steps to bring a YOU there)``, with
    rule line-ups bounded by :func:`_form_cost` and walks by the Manhattan distance. (It assumes a
    block moves at most once per step, which only a YOU object that is also STOP and hidden under
    a rule block could break.)
    """
    signature = []
    objects = []
    for k, stack in enumerate(cells):
        if not stack or stack == "#":
            continue
        for code in stack:
            if code in _OBJECT_CODES:
                objects.append((code, k % width, k // width))
            elif code != "#":
                signature.append((k, code))
    if not objects:
        return _INF
    win_ready, you_ready = _readiness(tuple(signature), width, ruleset.win, ruleset.you)
    sources = sorted((you_ready[code], x, y) for code, x, y in objects if you_ready[code] < _INF)
    best = _INF
    for code, x, y in objects:
        value = win_ready[code] + 1
        if value >= best:
            continue
        walk = _INF
        for start, sx, sy in sources:
            if start >= walk:
                break
            d = abs(sx - x) + abs(sy - y)
            d = start + (d if d > 0 else 1)
            if d < walk:
                walk = d
        if walk > value:
            value = walk
        if value < best:
            best = value
    return best


def _push_search(game: BabaIsAIGame, max_nodes: int, max_depth: int, heuristic: bool = True) -> SearchResult:
    """A* (uniform-cost with ``heuristic=False``) over the states after pushes (see :func:`search`).

    Successors are queued lazily, as moves still to play (delayed duplicate detection): a queued
    move is simulated only when its turn comes. Entries are ordered by ``f = g + h`` with ``h``
    the admissible :func:`lower_bound`; a queued move inherits its parent's ``f`` until it is
    played. ``nodes`` counts expanded states.
    """
    width = game.width
    deltas = (0, -width, 1, width, -1)

    def bound(cells: list[str], ruleset: RuleSet) -> int:
        return lower_bound(cells, width, ruleset) if heuristic else 1  # a win takes a step

    root = ",".join(game.cells)
    root_rules = parse_rules(game.cells, width)
    root_h = bound(game.cells, root_rules)
    # best g and (parent key, action digits) of every state reached
    best_g: dict[str, int] = {root: 0}
    parents: dict[str, tuple[str, str] | None] = {root: None}
    expanded: dict[str, int] = {}  # key -> g it was expanded with
    # buckets[f]: entries (kind, key or parent key, rules, YOU cell, action, path digits, g)
    #   kind 0: expand the state `key` (reached with cost g);
    #   kind 1: play `action` from `parent` with YOU at cell q (after walking `path`), cost g;
    #   kind 2: a win reached by walking `path` then playing `action` (kept in best_win)
    buckets: list[list[tuple]] = []
    best_win: list = [max_depth + 1, None, ""]  # cost, parent key, digits of the cheapest known win
    nodes = 0
    budget_hit = False

    def queue(f: int, entry: tuple) -> None:
        if entry[0] == 2:
            if entry[6] < best_win[0]:
                best_win[:] = [entry[6], entry[1], entry[5] + str(entry[4])]
            return
        if f >= best_win[0]:
            return
        while len(buckets) <= f:
            buckets.append([])
        buckets[f].append(entry)

    def finish(key: str, digits: str, total: int) -> SearchResult:
        pieces = [digits]
        while parents[key] is not None:
            key, path = parents[key]
            pieces.append(path)
        actions = [ACTIONS[int(d)] for piece in reversed(pieces) for d in piece]
        assert len(actions) == total
        return SearchResult(actions, nodes, len(best_g), False, [actions[0]], False, cost_bound=total)

    if root_h < _INF and root_h <= max_depth:
        queue(root_h, (0, root, root_rules, -1, 0, "", 0))
    f = 0
    while f < len(buckets) or best_win[1] is not None:
        if best_win[1] is not None and best_win[0] <= f:
            return finish(best_win[1], best_win[2], best_win[0])
        while len(buckets) <= f:
            buckets.append([])
        bucket = buckets[f]
        index = 0
        while index < len(bucket):  # the bucket can grow while it is processed
            kind, parent, parent_rules, q, action, path, g = bucket[index]
            index += 1
            if kind == 0:
                key, ruleset = parent, parent_rules
                if best_g.get(key) != g or expanded.get(key, _INF) <= g:
                    continue
            else:
                played = _play_queued(parent, parent_rules, q, action, path, g, f, width, best_g, parents, best_win,
                                      bound, queue)
                if played is None:
                    continue
                key, ruleset = played
            if best_win[1] is not None and best_win[0] <= f:
                break
            if nodes >= max_nodes:
                budget_hit = True
                break
            nodes += 1
            expanded[key] = g
            if not ruleset.you or g + 1 >= best_win[0]:
                continue  # (best_win[0] starts at max_depth + 1)
            _expand(key, ruleset, g, f, best_win, width, deltas, queue)
        if budget_hit:
            break
        if best_win[1] is not None and best_win[0] <= f:
            return finish(best_win[1], best_win[2], best_win[0])
        buckets[f] = []  # free memory
        f += 1
    # the budget stopped the search (or nothing is left): a win known by then may not be the
    # shortest when the budget stopped it
    result = SearchResult(None, nodes, len(best_g), not budget_hit, cost_bound=max(f, 1))
    if best_win[1] is not None:
        if not budget_hit:
            return finish(best_win[1], best_win[2], best_win[0])
        result.unproven_actions = finish(best_win[1], best_win[2], best_win[0]).actions
    return result


def _play_queued(parent: str, parent_rules: RuleSet, q: int, action: int, path: str, g: int, f: int, width: int,
                 best_g: dict, parents: dict, best_win: list, bound: Any, queue: Any) -> tuple[str, RuleSet] | None:
    """Play a move queued by :func:`_push_search` (walk YOU from its cell to ``q`` along ``path``,
    then ``action``, from state ``parent``) and record the state it reaches at cost ``g``: the
    ``(key, rules)`` to expand now when its ``f`` is the current one, else ``None`` (a win, kept in
    ``best_win``; a state already reached as cheaply, or dead; or one queued for a later ``f``)."""
    cells = parent.split(",")
    if path:  # walk YOU from its cell to q first
        start = _key_you_cells(parent, parent_rules.you)[0]
        mover = cells[start][-1]
        cells[start] = cells[start][:-1]
        cells[q] = cells[q] + mover
    won, ruleset = advance(cells, width, action, parent_rules, [q] if q >= 0 else None)
    if won:
        if g < best_win[0]:
            best_win[:] = [g, parent, path + str(action)]
        return None
    key = ",".join(cells)
    known = best_g.get(key)
    if (known is not None and known <= g) or not _key_has_reference(key, ruleset.last_you):
        return None
    h = bound(cells, ruleset)
    if h >= _INF:
        return None
    best_g[key] = g
    parents[key] = (parent, path + str(action))
    if g + h > f:
        queue(g + h, (0, key, ruleset, -1, 0, "", g))
        return None
    return key, ruleset


def _expand(
    key: str, ruleset: RuleSet, cost: int, f: int, best_win: list, width: int, deltas: tuple, queue: Any
) -> None:
    """Queue the successors of an expanded state (walk + push moves, or the four plain moves);
    moves that would cost ``best_win[0]`` (the cheapest known win, or the depth limit + 1) or more
    are not queued."""
    you_cells = _key_you_cells(key, ruleset.you)
    if not you_cells:
        return
    cells = key.split(",")
    first = cells[you_cells[0]]
    single = (
        len(you_cells) == 1
        and not ruleset.transforms
        and not any(code in ruleset.you for code in first[:-1])
        and not (len(first) > 1 and first[-2] in _RULE_CODES)
    )
    if not single:
        for action in _MOVES:  # played (and deduplicated) when their turn comes
            queue(max(f, cost + 1), (1, key, ruleset, -1, action, "", cost + 1))
        return
    # one YOU object: walk breadth-first over free cells, and queue a push (or bump) from each
    start = you_cells[0]
    mover = first[-1]
    stop, win = ruleset.stop, ruleset.win
    mover_wins = mover in win
    below = first[:-1]
    returns_to_win = bool(below) and below[-1] in win
    blocked = SOLID | stop
    dist = [-1] * len(cells)
    paths = [""] * len(cells)
    dist[start] = 0
    order = [start]
    for q in order:
        walked = dist[q]
        step_cost = cost + walked + 1
        if step_cost >= best_win[0]:
            continue
        here = paths[q]
        for action, delta in ((1, deltas[1]), (2, deltas[2]), (3, deltas[3]), (4, deltas[4])):
            j = q + delta
            if j == start:
                if returns_to_win:
                    queue(max(f, step_cost), (2, key, ruleset, q, action, here, step_cost))
                continue
            if dist[j] >= 0:
                continue
            stack = cells[j]
            if not stack:
                dist[j] = walked + 1
                paths[j] = here + str(action)
                order.append(j)
                continue
            top = stack[-1]
            if top in blocked:
                if top in _RULE_CODES:
                    # skip pushes whose chain ends against something that cannot be entered
                    end = j + delta
                    while cells[end] and cells[end][-1] in _RULE_CODES:
                        end += delta
                    if end != start and cells[end] and cells[end][-1] in blocked:
                        if mover_wins:
                            queue(max(f, step_cost), (2, key, ruleset, q, action, here, step_cost))  # a blocked mover wins
                        continue
                    if len(stack) > 1 or mover_wins:
                        # the push may win (the mover would enter what the block uncovers, or a
                        # blocked mover is itself WIN): find out now, so that the win bounds the search
                        trial = cells.copy()
                        if q != start:
                            trial[start] = below
                            trial[q] = cells[q] + mover
                        if advance(trial, width, action, ruleset, [q])[0]:
                            queue(max(f, step_cost), (2, key, ruleset, q, action, here, step_cost))
                            continue
                    queue(max(f, step_cost), (1, key, ruleset, q, action, here, step_cost))
                elif mover_wins:
                    queue(max(f, step_cost), (2, key, ruleset, q, action, here, step_cost))  # bumping wins
                continue
            if top in win:
                queue(max(f, step_cost), (2, key, ruleset, q, action, here, step_cost))
                continue
            dist[j] = walked + 1
            paths[j] = here + str(action)
            order.append(j)


def plan(
    state_or_game: Any,
    max_nodes: int = DEFAULT_MAX_NODES,
    max_depth: int | None = None,
    method: str = "push",
    allow_unproven: bool = False,
) -> list[str] | None:
    """A shortest winning action sequence from a game, env or state snapshot, or ``None`` when the
    search finds none within ``max_nodes`` expanded states (see :func:`search`).

    With ``allow_unproven=True``, a winning sequence found before the budget ran out is returned
    even though it is not proven shortest.
    """
    result = search(state_or_game, max_nodes=max_nodes, max_depth=max_depth, method=method)
    if result.actions is None and allow_unproven:
        return result.unproven_actions
    return result.actions


# -- explanations ---------------------------------------------------------------------------------
def _rule_set(game: BabaIsAIGame) -> set[str]:
    return {str(rule) for rule in game.rules}


def _win_target(game: BabaIsAIGame, action: str) -> str:
    """Name of what the winning move reaches (game is the state *before* the winning step)."""
    ruleset = game.ruleset
    win_names = sorted(OBJ_CODE_TO_NAME[c] for c in ruleset.win)
    movers = game.you_objects()
    after = game.copy()
    after.step(action)
    if movers:
        x, y = movers[-1]
        mover = game.top(x, y)
        dx, dy = {"up": (0, -1), "right": (1, 0), "down": (0, 1), "left": (-1, 0)}[action]
        stack = after.stack(x + dx, y + dy)
        if len(stack) >= 2 and stack[-1] == mover and stack[-2] in win_names:
            return f"the {stack[-2]}, which is WIN"
        if mover in win_names:
            return f"a win: {mover} is itself WIN"
    if win_names:
        return f"the {win_names[0]}, which is WIN"
    return "a win"


def explain_plan(state_or_game: Any, actions: Sequence[str]) -> str:
    """Describe what a winning plan does, in words: the rules it makes and breaks, and what it
    reaches, e.g. ``"moving left reaches the door, which is WIN"``."""
    game = as_game(state_or_game).copy()
    if not actions:
        return "no move is needed"
    first = actions[0]
    if len(actions) == 1:
        return f"moving {first} reaches {_win_target(game, first)}"
    events = []
    rules = _rule_set(game)
    for i, action in enumerate(actions[:-1], start=1):
        game.step(action)
        now = _rule_set(game)
        for rule in sorted(rules - now):
            events.append(f"breaks '{rule}' after {i} step{'s' if i > 1 else ''}")
        for rule in sorted(now - rules):
            events.append(f"makes '{rule}' after {i} step{'s' if i > 1 else ''}")
        rules = now
    target = _win_target(game, actions[-1])
    shown = ", ".join(actions)
    text = f"moving {first} starts the shortest win ({len(actions)} steps: {shown})"
    if events:
        text += ", which " + ", then ".join(events) + ","
    return text + f" and finally reaches {target}"


class BabaIsAIExpert:
    """The planner a reflector asks: :func:`search` from recorded states, with every optimal first
    action, remembered per state.

    Args:
        max_nodes: node budget per state (smaller than :data:`DEFAULT_MAX_NODES`: a reflector
            plans from every visited state; past the budget it falls back on the best winning
            route found, which is not proven shortest).
        cache_size: how many planned states to remember (trajectories revisit states).
    """

    def __init__(self, max_nodes: int = 100_000, cache_size: int = 4096):
        self.max_nodes = int(max_nodes)
        self.cache_size = int(cache_size)
        self._cache: OrderedDict[tuple[str, int, int], SearchResult] = OrderedDict()

    def search(self, state: Any) -> SearchResult:
        """The (cached) search result for a state, with every optimal first action."""
        game = as_game(state)
        key = (game.key(), game.step_count, game.max_steps)
        if key in self._cache:
            self._cache.move_to_end(key)
            return self._cache[key]
        result = search(game, max_nodes=self.max_nodes, all_first_actions=True)
        self._cache[key] = result
        if len(self._cache) > self.cache_size:
            self._cache.popitem(last=False)
        return result
