"""Multi-turn rollouts: N text environments side by side, one batched policy call per step.

:func:`run_rollouts` (and :func:`collect_rollouts`, its rows only) plays ``num_episodes`` episodes
with ``num_envs`` environments live at once. At every step all live environments are prompted together (one batched scoring or
generation call), each acts, and finished environments start the next episode until the quota is
met. The rows are a ``datasets.Dataset`` in the schema of :mod:`ricol_trl.trajectories`;
:class:`Rollout` carries them with the episodes dropped and the decisions that fell back.

Policies (anything with ``act(prompts, action_sets, greedy) -> list[Decision]``):

* :class:`ScoringPolicy` -- the default: scores the finite action set with
  :class:`~ricol_trl.scoring.ActionScorer` and samples (temperature) or takes the argmax;
* :class:`GenerationPolicy` -- free-text mode: generates an answer and parses an action from it
  (BALROG's rule: the answer is valid when it names one of the actions), for environments without
  a finite action set or to study free generation.
"""

from __future__ import annotations

import random
import warnings
from copy import deepcopy
from dataclasses import dataclass, field
from typing import Any, Callable, Sequence

import datasets
import torch

from .envs import TimeLimit, as_text_env, make_env, parse_action, validate_action_set
from .prompts import Prompter, WindowedPrompter
from .scoring import ActionScorer, encode_left_padded, uniform_logprobs, unusable_scores
from .trajectories import FEATURES, SCHEMA_VERSION, state_json

__all__ = ["Decision", "ScoringPolicy", "GenerationPolicy", "run_rollouts", "collect_rollouts", "Rollout",
           "RolloutSettings", "DroppedEpisode", "RandomPolicy"]


@dataclass
class Decision:
    """One policy decision: the output text, the index of the action it names (-1: none), the
    log-probabilities over the action set (empty in free-text mode), and whether it fell back to
    a uniform draw."""

    text: str
    index: int
    logprobs: list[float] = field(default_factory=list)
    #: taken uniformly because the policy's scores held NaN (the logprobs are then the uniform ones)
    fallback: bool = False
    #: the chosen action's token ids and their log-probabilities under the policy (ScoringPolicy;
    #: what a token-level update such as GRPO trains on); ``None`` where unknown or fallen back
    token_ids: list[int] | None = None
    token_logprobs: list[float] | None = None


class ScoringPolicy:
    """Act by scoring every action of the finite action set (see :mod:`ricol_trl.scoring`).

    Scores holding NaN (a broken forward, e.g. an overflow in low precision) never crash a
    rollout: that decision is drawn uniformly, its recorded ``logprobs`` are the uniform ones, and
    :attr:`nonfinite_fallbacks` counts it.

    Args:
        model: causal LM, or an :class:`~ricol_trl.scoring.ActionScorer` (then ``tokenizer`` and
            the scorer keywords are ignored).
        tokenizer: its tokenizer.
        temperature: sampling temperature over the action set (applied to the logits of every
            token, as in generation); ``greedy=True`` in :meth:`act` takes the argmax instead.
        seed: seed of the sampling generator (``None``: nondeterministic).
        generator: a ``torch.Generator`` to sample with instead (``seed`` is then ignored), e.g.
            one that carries on across rollouts.
        **scorer_kwargs: passed to :class:`~ricol_trl.scoring.ActionScorer` (``method``,
            ``batch_size``, ``precision``, ...).
    """

    def __init__(self, model, tokenizer=None, temperature: float = 1.0, seed: int | None = 0,
                 generator: torch.Generator | None = None, **scorer_kwargs):
        self.scorer = model if isinstance(model, ActionScorer) else ActionScorer(
            model, tokenizer, temperature=temperature, **scorer_kwargs
        )
        #: decisions taken uniformly because the scores held NaN (or no finite value)
        self.nonfinite_fallbacks = 0
        if generator is not None:
            self.generator = generator
        else:
            self.generator = torch.Generator()
            if seed is not None:
                self.generator.manual_seed(seed)
            else:
                self.generator.seed()

    def act(self, prompts: Sequence[list[dict]], action_sets: Sequence[list[str]], greedy: bool = False) -> list[Decision]:
        """Choose one action per prompt; ``action_sets[i]`` must be non-empty."""
        if any(not a for a in action_sets):
            raise ValueError("ScoringPolicy needs a finite action set; use GenerationPolicy for free-text games")
        scores = self.scorer.score(prompts, action_sets)
        decisions = []
        for b, action_set in enumerate(action_sets):
            logprobs = scores.logprobs[b, : len(action_set)]
            fallback = unusable_scores(logprobs)
            if fallback:
                # a broken forward (NaN/inf logits): act uniformly and record that distribution,
                # so nothing downstream sees NaN; counted in nonfinite_fallbacks
                self.nonfinite_fallbacks += 1
                logprobs = uniform_logprobs(len(action_set))
            if greedy:
                index = int(torch.argmax(logprobs))
            else:
                index = int(torch.multinomial(logprobs.exp(), 1, generator=self.generator))
            tokens = None if fallback else scores.token_logprobs[b][index].tolist()
            decisions.append(Decision(action_set[index], index, logprobs.tolist(), fallback=bool(fallback),
                                      token_ids=list(scores.completion_ids[b][index]), token_logprobs=tokens))
        return decisions


class RandomPolicy:
    """Uniformly random actions (a baseline and a cheap policy for tests)."""

    def __init__(self, seed: int | None = 0):
        self.rng = random.Random(seed)

    def act(self, prompts, action_sets, greedy: bool = False) -> list[Decision]:
        decisions = []
        for action_set in action_sets:
            index = self.rng.randrange(len(action_set))
            decisions.append(Decision(action_set[index], index, uniform_logprobs(len(action_set)).tolist()))
        return decisions


class GenerationPolicy:
    """Free-text mode: generate an answer, then parse the action it names.

    Args:
        model: a causal LM.
        tokenizer: its tokenizer, with a chat template.
        max_new_tokens: generation budget per answer (default 24).
        temperature: sampling temperature (``greedy=True`` in :meth:`act` decodes greedily).
        seed: torch seed set before sampling (``None``: leave the global RNG alone).
    """

    def __init__(self, model, tokenizer, max_new_tokens: int = 24, temperature: float = 1.0, seed: int | None = 0):
        self.model = model
        self.tokenizer = tokenizer
        self.max_new_tokens = max_new_tokens
        self.temperature = temperature
        self.seed = seed

    @torch.no_grad()
    def act(self, prompts, action_sets, greedy: bool = False) -> list[Decision]:
        texts = [self.tokenizer.apply_chat_template(p, tokenize=False, add_generation_prompt=True) for p in prompts]
        batch = encode_left_padded(self.tokenizer, texts)
        device = next(self.model.parameters()).device
        if self.seed is not None and not greedy:
            torch.manual_seed(self.seed)
            self.seed += 1
        pad_id = self.tokenizer.pad_token_id if self.tokenizer.pad_token_id is not None else self.tokenizer.eos_token_id
        output = self.model.generate(
            **{k: v.to(device) for k, v in batch.items()},
            max_new_tokens=self.max_new_tokens,
            do_sample=not greedy,
            temperature=self.temperature if not greedy else None,
            top_p=None,
            top_k=None,
            pad_token_id=pad_id,
        )
        answers = self.tokenizer.batch_decode(output[:, batch["input_ids"].shape[1] :], skip_special_tokens=True)
        decisions = []
        for answer, action_set in zip(answers, action_sets):
            answer = answer.strip()
            index = parse_action(answer, action_set) if action_set else None
            decisions.append(Decision(answer, -1 if index is None else index, []))
        return decisions


EnvSpec = Any  # an env id string, a zero-argument factory (a class too), or an instance; TRL environments too


def _is_factory(spec: EnvSpec) -> bool:
    """Whether ``spec`` builds environments: a class (even one with a ``step`` method), or a
    callable that is not itself an environment."""
    return isinstance(spec, type) or (callable(spec) and not hasattr(spec, "step") and not hasattr(spec, "reset"))


def _make(spec: EnvSpec, env_kwargs: dict[str, Any], copy: bool = False):
    """The environment ``spec`` names, as a text environment (:func:`~ricol_trl.envs.as_text_env`:
    a TRL ``environment_factory`` environment is wrapped). An instance is played as it is, or with
    ``copy=True`` as a deep copy (a slot besides the first: one object cannot play two episodes at
    once)."""
    if isinstance(spec, str):
        return make_env(spec, **env_kwargs)
    if _is_factory(spec):
        return as_text_env(spec())
    if copy:
        try:
            spec = deepcopy(spec)
        except Exception as error:
            raise TypeError(f"the environment instance {type(spec).__name__} plays in several slots side by side "
                            f"(num_envs > 1), each needing its own copy, and cannot be copied ({type(error).__name__}: "
                            f"{error}): give its class or a factory instead (env=MyEnv or env=lambda: MyEnv(...)), "
                            "or num_envs=1") from error
    return as_text_env(spec)


@dataclass(frozen=True)
class RolloutSettings:
    """How :func:`run_rollouts` plays its episodes: everything besides the policy, the environments,
    the episode count, the seeds and the prompt (the ``prompter``). Checked when made.

    Args:
        greedy (`bool`, defaults to `False`):
            act greedily instead of sampling.
        stop_on_repeat (`bool`, defaults to `False`):
            greedy only: end an episode (truncated, unsuccessful) as soon as the environment's state
            (``info["state"]`` without its step counter) and the prompt are both the same as at an
            earlier step of it -- with ``loop_escape``, and what the agent remembers too. A greedy
            policy then repeats the same cycle up to the step limit, so the episode's success and
            return are what playing it out would give (up to exact ties in the scores), at a
            fraction of the cost; its length counts the steps played. Environments that report no
            state are played out.
        loop_escape (`bool`, defaults to `False`):
            greedy only: the agent remembers, for each observation text of the episode, how often
            it took each action there, and takes the most likely action among those taken least
            often at the current observation. At a first sight that is the argmax; at an
            observation seen before it is the best action not yet tried there, and once all were
            tried the round starts again, so a policy of the observation alone cannot repeat one
            short cycle forever. Still deterministic, and what it remembers is what the agent saw
            and did (no hidden state). Decisions without log-probabilities
            (:class:`GenerationPolicy`) are kept as they are. Since the choice at a view depends
            only on where its round stands (each action's tries less the fewest), ``stop_on_repeat``
            compares that too: an episode ends when a state recurs with every round where it was.
        max_episode_steps (`int`, *optional*):
            hard cap (truncates) on top of the environment's own limit.
        gamma (`float`, defaults to `1.0`):
            discount of the ``return_to_go`` column, in [0, 1].
        max_env_failures (`int`, defaults to `10`):
            an environment that raises in ``reset`` or ``step`` loses that episode (its rows are
            dropped, a warning says why, the next episode takes its slot; it is in
            :attr:`Rollout.dropped`); more than this many failures stop the rollout with a
            ``RuntimeError`` naming the last one.
        keep_decisions (`bool`, defaults to `False`):
            return every finished episode's :class:`Decision` objects in :attr:`Rollout.decisions`
            (their tokens and token log-probabilities, for a token-level update).
        episode_id_prefix (`str`, defaults to `""`):
            prepended to the zero-padded episode index to form ``episode_id``.
        progress (`bool`, defaults to `True`):
            show a tqdm progress bar over episodes.
        wrap_env (`Callable`, *optional*):
            applied to every environment the rollout makes, inside the ``max_episode_steps`` cap
            (e.g. :func:`ricol_trl.experts.expert_start`'s wrapper: episodes that start part-way
            along a planner's solution, the cap counting only the policy's steps).
    """

    greedy: bool = False
    stop_on_repeat: bool = False
    loop_escape: bool = False
    max_episode_steps: int | None = None
    gamma: float = 1.0
    max_env_failures: int = 10
    keep_decisions: bool = False
    episode_id_prefix: str = ""
    progress: bool = True
    wrap_env: Callable[[Any], Any] | None = None

    def __post_init__(self):
        if self.stop_on_repeat and not self.greedy:
            raise ValueError("stop_on_repeat needs greedy=True: a sampling policy can leave a repeated state")
        if self.loop_escape and not self.greedy:
            raise ValueError("loop_escape needs greedy=True: it changes which action a greedy policy takes")
        if self.max_episode_steps is not None and not self.max_episode_steps >= 1:
            raise ValueError(f"max_episode_steps must be None (the environment's own limit) or >= 1, "
                             f"got {self.max_episode_steps!r}")
        if not 0.0 <= self.gamma <= 1.0:
            raise ValueError(f"gamma must be in [0, 1] (1: undiscounted returns), got {self.gamma!r}")
        if not self.max_env_failures >= 0:
            raise ValueError(f"max_env_failures must be >= 0 (0: the first failure stops the rollout), "
                             f"got {self.max_env_failures!r}")


@dataclass
class _Slot:
    env: Any
    episode: int = -1
    seed: int | None = None
    observation: str = ""
    state: Any = None
    history: list = field(default_factory=list)
    rows: list = field(default_factory=list)
    decisions: list = field(default_factory=list)
    seen: set = field(default_factory=set)     # (state, prompt) keys already acted on, for stop_on_repeat
    tries: dict = field(default_factory=dict)  # observation -> times each action was taken there, for loop_escape
    usable: dict = field(default_factory=dict)  # observation -> the actions loop_escape chooses among there


@dataclass
class DroppedEpisode:
    """An episode lost to its environment raising in ``reset`` or ``step``."""

    episode: int
    seed: int | None
    error: str


@dataclass
class Rollout:
    """What :func:`run_rollouts` produced: the rows (one per step, :mod:`ricol_trl.trajectories`'s
    schema), the episodes dropped because their environment raised (each replaced by one on a
    spare seed), how many decisions were taken uniformly because the policy's scores held NaN
    (:attr:`Decision.fallback`), and with ``RolloutSettings(keep_decisions=True)`` every finished
    episode's decisions in step order, by ``episode_id``."""

    rows: datasets.Dataset
    dropped: list[DroppedEpisode]
    fallbacks: int
    decisions: dict[str, list[Decision]] = field(default_factory=dict)


def _rounds(slot: _Slot) -> tuple:
    """Where loop escape's round of the actions stands at each view of the slot's episode: each
    usable action's tries less the fewest. With the policy's ranking at a view fixed, this is all
    of the agent's memory that its next choices depend on (``stop_on_repeat`` compares it)."""
    rounds = []
    for view, counts in slot.tries.items():
        usable = slot.usable[view]
        fewest = min(counts[a] for a in usable)
        rounds.append((view, tuple(counts[a] - fewest for a in usable)))
    return tuple(sorted(rounds))


class _Episodes:
    """The bookkeeping of one :func:`run_rollouts` call: which episode each environment slot
    plays, its rows so far, and the episodes finished, dropped and still to start."""

    def __init__(self, specs, env_kwargs, num_episodes, seed, seeds, settings: RolloutSettings, on_episode_end, bar):
        self.specs, self.env_kwargs, self.settings = specs, env_kwargs, settings
        self.num_episodes, self.seed, self.seeds = num_episodes, seed, seeds
        self.on_episode_end, self.bar = on_episode_end, bar
        # one environment object per (slot, spec kind); reusing them across episodes avoids rebuilding
        self.pool: dict[tuple[int, int], Any] = {}
        # pool entries that are an instance the caller gave (not built, not copied): the caller's to close
        self.borrowed: set[tuple[int, int]] = set()
        self.slots: list[_Slot | None] = []
        self.next_episode = 0
        self.quota = num_episodes
        self.rows: list[dict] = []
        self.decisions: dict[str, list[Decision]] = {}
        self.dropped: list[DroppedEpisode] = []
        # a dropped episode is replaced by one more, on a seed no other episode of the call uses
        self.spare_seed = (max(seeds) + 1) if seeds is not None and len(seeds) else seed + num_episodes
        self.extra_seeds: list[int] = []

    def fail(self, slot_index: int, episode: int, episode_seed, error: Exception) -> None:
        """Drop ``episode`` (its environment raised): warn, rebuild that environment, and add a
        replacement episode -- or stop the rollout past ``max_env_failures``."""
        self.dropped.append(DroppedEpisode(episode, episode_seed, f"{type(error).__name__}: {error}"))
        warnings.warn(f"episode {episode} (seed {episode_seed}) dropped: the environment raised "
                      f"{type(error).__name__}: {error}")
        key = (slot_index, episode % len(self.specs))
        broken = self.pool.pop(key, None)
        if key in self.borrowed:
            self.borrowed.discard(key)
        elif broken is not None and hasattr(broken, "close"):
            try:
                broken.close()
            except Exception:
                pass
        if len(self.dropped) > self.settings.max_env_failures:
            raise RuntimeError(f"{len(self.dropped)} environment failures (more than max_env_failures="
                               f"{self.settings.max_env_failures}); last: {self.dropped[-1].error}") from error
        self.extra_seeds.append(self.spare_seed)       # a replacement episode keeps the quota
        self.spare_seed += 1
        self.quota += 1

    def start(self, slot_index: int) -> _Slot | None:
        """Reset the slot's environment for the next episode (``None`` when all have started)."""
        max_episode_steps = self.settings.max_episode_steps
        while self.next_episode < self.quota:
            episode = self.next_episode
            self.next_episode += 1
            kind = episode % len(self.specs)
            key = (slot_index, kind)
            if episode < self.num_episodes:
                episode_seed = int(self.seeds[episode]) if self.seeds is not None else self.seed + episode
            else:
                episode_seed = self.extra_seeds[episode - self.num_episodes]
            if key not in self.pool:   # a bad id or factory is a configuration error: it raises
                # an instance given as a spec plays in its first slot; the other slots play copies
                spec = self.specs[kind]
                shared = any(k == kind and s != slot_index for s, k in self.pool)
                env = _make(spec, self.env_kwargs, copy=shared)
                if not shared and not isinstance(spec, str) and not _is_factory(spec):
                    self.borrowed.add(key)
                env = self.settings.wrap_env(env) if self.settings.wrap_env is not None else env
                self.pool[key] = TimeLimit(env, max_episode_steps) if max_episode_steps is not None else env
            env = self.pool[key]
            try:
                observation, info = env.reset(seed=episode_seed)
            except Exception as error:
                self.fail(slot_index, episode, episode_seed, error)
                continue
            if env.actions:   # a malformed action set is the environment's bug, not a fault: raise
                try:
                    validate_action_set(list(env.actions))
                except ValueError as error:
                    raise ValueError(f"environment {getattr(env, 'env_id', type(env).__name__)}: {error}") from None
            return _Slot(env=env, episode=episode, seed=episode_seed, observation=observation, state=info.get("state"))
        return None

    def prompt_live(self, prompter: Prompter) -> tuple[list[int], list[list[dict]], list[list[str]]]:
        """The live slots' indices, prompts and action sets for this step. Under ``stop_on_repeat``
        a slot whose state and prompt repeat an earlier step of its episode ends it instead (a
        greedy cycle: the rest of the episode would repeat it)."""
        live, prompts, action_sets = [], [], []
        for i, slot in enumerate(self.slots):
            if slot is None:
                continue
            prompt = prompter.prompt(slot.env, slot.observation, slot.history, len(slot.rows))
            if self.settings.stop_on_repeat and isinstance(slot.state, dict):
                key = (state_json({k: v for k, v in slot.state.items() if k != "step"}), repr(prompt),
                       _rounds(slot) if self.settings.loop_escape else None)
                if key in slot.seen:
                    slot.rows[-1]["truncated"] = True
                    self.end(i, success=False)
                    continue
                slot.seen.add(key)
            live.append(i)
            prompts.append(prompt)
            action_sets.append(list(slot.env.actions or []))
        return live, prompts, action_sets

    def escape_loop(self, slot_index: int, decision: Decision) -> Decision:
        """``RolloutSettings.loop_escape``: the decision's most likely action among those taken
        least often at the slot's current observation in this episode (the argmax at a first
        sight), recorded as taken."""
        if not decision.logprobs or decision.fallback:
            return decision
        slot = self.slots[slot_index]
        counts = slot.tries.setdefault(slot.observation, [0] * len(decision.logprobs))
        usable = [a for a, lp in enumerate(decision.logprobs) if lp > float("-inf")] or list(range(len(counts)))
        slot.usable[slot.observation] = usable
        # fewest tries first, then the policy's preference, then the lower index (torch.argmax's tie rule)
        index = min(usable, key=lambda a: (counts[a], -decision.logprobs[a], a))
        counts[index] += 1
        if index == decision.index:
            return decision
        action_set = list(slot.env.actions)
        return Decision(action_set[index], index, decision.logprobs)

    def play(self, slot_index: int, prompt: list[dict], action_set: list[str], decision: Decision) -> None:
        """Step the slot's environment with ``decision`` and record the row; an environment that
        raises loses its episode (:meth:`fail`), a finished episode ends (:meth:`end`)."""
        slot = self.slots[slot_index]
        text = decision.text
        try:
            next_observation, reward, terminated, truncated, info = slot.env.step(text)
        except Exception as error:
            self.fail(slot_index, slot.episode, slot.seed, error)
            self.slots[slot_index] = self.start(slot_index)
            return
        played = info.get("action_played", text)
        slot.rows.append(
            {
                "schema_version": SCHEMA_VERSION,
                "episode_id": f"{self.settings.episode_id_prefix}{slot.episode:06d}",
                "env_id": str(getattr(slot.env, "env_id", type(slot.env).__name__)),
                "seed": -1 if slot.seed is None else slot.seed,
                "step": len(slot.rows),
                "mission": slot.env.mission,
                "observation": slot.observation,
                "next_observation": next_observation,
                "prompt": prompt,
                "actions": action_set,
                "action": text,
                "action_index": decision.index,
                "action_played": played,
                "valid_action": bool(info.get("valid_action", decision.index >= 0)),
                "action_logprobs": decision.logprobs,
                "reward": float(reward),
                "return_to_go": 0.0,
                "terminated": bool(terminated),
                "truncated": bool(truncated and not terminated),
                "episode_success": False,
                "env_state": state_json(slot.state),
            }
        )
        if self.settings.keep_decisions:
            slot.decisions.append(decision)
        slot.history.append((slot.observation, played))
        slot.observation = next_observation
        slot.state = info.get("state")
        if terminated or truncated:
            self.end(slot_index, success=bool(info.get("success", reward > 0 and terminated)))

    def end(self, slot_index: int, success: bool) -> None:
        """Fill in the returns of a finished episode, hand its rows over, start the next one."""
        slot = self.slots[slot_index]
        ret = 0.0
        for row in reversed(slot.rows):
            ret = row["reward"] + self.settings.gamma * ret
            row["return_to_go"] = ret
            row["episode_success"] = success
        if self.on_episode_end is not None:
            self.on_episode_end(slot.rows)
        self.rows.extend(slot.rows)
        if slot.rows:
            self.decisions[slot.rows[0]["episode_id"]] = slot.decisions
        if self.bar is not None:
            self.bar.update(1)
        self.slots[slot_index] = self.start(slot_index)

    def close(self) -> None:
        """Close the environments the rollout built or copied (an instance the caller gave is its own
        to close: the next rollout plays it again)."""
        for key, env in self.pool.items():
            if key in self.borrowed:
                continue
            close = getattr(env, "close", None)
            if close is not None:
                close()


def _checked_specs(envs, num_episodes: int, num_envs: int, seeds, prompter, settings) -> list:
    """The environment specs of a :func:`run_rollouts` call, its arguments checked first."""
    if num_episodes < 1:
        raise ValueError(f"num_episodes must be >= 1, got {num_episodes}")
    if num_envs < 1:
        raise ValueError(f"num_envs must be >= 1, got {num_envs}")
    if seeds is not None and len(seeds) != num_episodes:
        raise ValueError(f"{len(seeds)} seeds given for {num_episodes} episodes")
    if not callable(getattr(prompter, "prompt", None)):
        raise TypeError(f"prompter must have a prompt(env, observation, history, step) method, such as "
                        f"WindowedPrompter(history_window=2) or ConversationPrompter(); got {type(prompter).__name__}")
    if not isinstance(settings, RolloutSettings):
        raise TypeError(f"settings must be a RolloutSettings (e.g. RolloutSettings(greedy=True)), "
                        f"got {type(settings).__name__}")
    specs = list(envs) if isinstance(envs, (list, tuple)) else [envs]
    if not specs:
        raise ValueError("no environments given")
    return specs


def run_rollouts(policy, envs: EnvSpec | Sequence[EnvSpec], num_episodes: int, *, num_envs: int = 8, seed: int = 0,
                 seeds: Sequence[int] | None = None, env_kwargs: dict[str, Any] | None = None,
                 prompter: Prompter | None = None, settings: RolloutSettings | None = None,
                 on_episode_end: Callable[[list[dict]], None] | None = None) -> Rollout:
    """Play ``num_episodes`` episodes; return their rows and what was lost on the way.

    Args:
        policy: a :class:`ScoringPolicy`, :class:`GenerationPolicy`, :class:`RandomPolicy` or
            anything with the same ``act`` method.
        envs: an environment id (``"babyai/goto"``), a factory (a class too), an instance, or a list
            of these; episode i runs on ``envs[i % len(envs)]``'s kind of environment. Each of the
            ``num_envs`` slots builds its own environment; an instance plays in the first slot that
            uses it and deep copies of it in the others, and is not closed (the rollout closes only
            the environments it built or copied). An environment written for TRL's
            ``GRPOTrainer(environment_factory=...)`` is wrapped in
            :class:`~ricol_trl.envs.TRLEnvironmentAdapter` (:func:`~ricol_trl.envs.as_text_env`).
        num_episodes: how many episodes to complete (> 0).
        num_envs: environments live at once (each step acts for all of them in one batched call).
        seed: episode i is reset with seed ``seed + i`` (unless ``seeds`` is given).
        seeds: explicit reset seed per episode (length ``num_episodes``).
        env_kwargs: keyword arguments for environments given by id.
        prompter: what the policy sees at every step (:class:`~ricol_trl.prompts.Prompter`);
            default ``WindowedPrompter()``: the current observation only
            (:data:`~ricol_trl.prompts.DEFAULT_HISTORY_WINDOW`).
            :class:`~ricol_trl.prompts.ConversationPrompter` prompts with the whole episode.
        settings: how the episodes are played (:class:`RolloutSettings`; default ``RolloutSettings()``:
            sampled, played to the environment's own limit, with a progress bar).
        on_episode_end: called with an episode's rows when it finishes (e.g. to stream to disk).
    """
    prompter = WindowedPrompter() if prompter is None else prompter
    settings = RolloutSettings() if settings is None else settings
    specs = _checked_specs(envs, num_episodes, num_envs, seeds, prompter, settings)
    bar = None
    if settings.progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=num_episodes, desc="episodes", unit="ep")
    book = _Episodes(specs, dict(env_kwargs or {}), num_episodes, seed, seeds, settings, on_episode_end, bar)
    total_steps = fallbacks = 0
    try:
        for i in range(min(num_envs, num_episodes)):
            book.slots.append(book.start(i))
        while any(slot is not None for slot in book.slots):
            live, prompts, action_sets = book.prompt_live(prompter)
            if not live:
                continue
            decisions = policy.act(prompts, action_sets, greedy=settings.greedy)
            if settings.loop_escape:
                decisions = [book.escape_loop(i, d) for i, d in zip(live, decisions)]
            total_steps += len(live)
            if bar is not None:
                # episodes finish all at once when they run to the step limit: show steps too
                bar.set_postfix(steps=total_steps, live=len(live), refresh=False)
                bar.refresh()
            for i, prompt, action_set, decision in zip(live, prompts, action_sets, decisions):
                fallbacks += int(getattr(decision, "fallback", False))
                book.play(i, prompt, action_set, decision)
    finally:
        if bar is not None:
            bar.close()
        book.close()
    book.rows.sort(key=lambda row: (row["episode_id"], row["step"]))
    return Rollout(datasets.Dataset.from_list(book.rows, features=FEATURES), book.dropped, fallbacks,
                   book.decisions if settings.keep_decisions else {})


def collect_rollouts(policy, envs: EnvSpec | Sequence[EnvSpec], num_episodes: int, *, num_envs: int = 8,
                     seed: int = 0, seeds: Sequence[int] | None = None, env_kwargs: dict[str, Any] | None = None,
                     prompter: Prompter | None = None, settings: RolloutSettings | None = None,
                     on_episode_end: Callable[[list[dict]], None] | None = None) -> datasets.Dataset:
    """Play ``num_episodes`` episodes and return one dataset row per step: the rows of
    :func:`run_rollouts` (same arguments), for when the dropped episodes and fallbacks are not
    needed."""
    return run_rollouts(policy, envs, num_episodes, num_envs=num_envs, seed=seed, seeds=seeds, env_kwargs=env_kwargs,
                        prompter=prompter, settings=settings, on_episode_end=on_episode_end).rows
