"""``RICOLConfig``: the training arguments of :class:`~ricol_trl.trainer.RICOLTrainer`."""

from __future__ import annotations

import copy
import json
import os
from dataclasses import dataclass, field
from datetime import timedelta
from typing import Any

from transformers import TrainingArguments

from ..advantages import GIGPO_MODES
from ..losses import DISTILLATION_MODES, LOSS_TYPES
from ..prompts import DEFAULT_HISTORY_WINDOW, FEEDBACK_POSITIONS, check_history_window
from ..ricl import GIGPO_ANCHORS
from ..advantages import ESTIMATORS, POLICY_FREE_ESTIMATORS
from ..reflectors.workers import WORKERS

__all__ = ["RICOLConfig", "ADVANTAGE_ESTIMATORS"]

#: the estimators ``advantage_estimator`` takes (:data:`ricol_trl.advantages.ESTIMATORS`, the one list)
ADVANTAGE_ESTIMATORS = ESTIMATORS


@dataclass
class RICOLConfig(TrainingArguments):
    r"""Configuration of :class:`~ricol_trl.trainer.RICOLTrainer` (RICOL: Retrospective In-Context
    Online Learning, Chen et al., NeurIPS 2025).

    Subclasses :class:`transformers.TrainingArguments`: the optimizer, scheduler, logging,
    checkpointing and precision fields work as usual. One *iteration* = roll out, reflect, score
    with feedback, estimate advantages, then train on that iteration's rows:
    ``epochs_per_iteration`` passes over **all** of them (each row once per pass, in a fresh
    shuffled order), or exactly ``updates_per_iteration`` optimizer steps when that is set.
    ``per_device_train_batch_size`` counts *states* per micro-batch. Since an iteration's row
    count is known only once it is collected, ``max_steps`` is set by the trainer to an upper
    bound (every episode at its step cap) and training stops after the last iteration; the
    scheduler's horizon is that bound, hence the ``constant`` default.

    Parameters that control the iterations:
        num_iterations (`int`, defaults to `4`): outer RICOL iterations (k in pi_k).
        episodes_per_iteration (`int`, defaults to `16`): episodes collected per iteration, over all
            processes (each process plays its share).
        num_envs (`int`, defaults to `8`): environments played side by side per process (one
            batched scoring call per step).
        epochs_per_iteration (`int`, defaults to `1`): passes over all of an iteration's rows (TRL's
            GRPO calls this ``num_iterations``: updates per generation). A micro-batch never spans
            two passes, so the last one of a pass may be smaller.
        updates_per_iteration (`int` or `None`, defaults to `None`): when set, exactly this many
            optimizer steps per iteration instead of ``epochs_per_iteration`` passes
            (micro-batches cycle through shuffled passes over the rows).
        aggregate_iterations (`int`, defaults to `0`): DAgger's aggregation: the update also draws
            from the saved rows of up to this many earlier iterations (``-1``: all of them), with
            the targets they were given then, so a state labelled once (a rare action, a state only
            an early policy reached) keeps being trained on. The optimizer steps stay those of the
            current iteration's rows (``epochs_per_iteration`` passes' worth, or
            ``updates_per_iteration``), their micro-batches drawn from the whole pool: an update costs
            what it does without aggregation. Needs a target that does not depend on the policy that
            played (``advantage_estimator="labels"`` or ``"expert"``) and ``save_trajectories``. 0:
            the current iteration only.
        label_balance (`float`, defaults to `0.0`): weighs each row of the update's pool (the
            current iteration's rows and the aggregated ones) by the rarity of the actions its
            target names: an action's mass is its target probability summed over the pool, a row's
            weight sum_a pi*(a|x) mass(a)^-label_balance, normalised to a mean of 1 over the pool
            (:func:`ricol_trl.trainer.update.balance_labels`). 0: every row weighs 1; 1: each named
            action weighs as much in total as any other (class-balanced distillation). Needs
            ``advantage_estimator="labels"`` or ``"expert"`` (a target that names actions).
        history_window (`int`, defaults to `0`): past (observation, action) pairs in the prompt
            (the package's one default, :data:`ricol_trl.prompts.DEFAULT_HISTORY_WINDOW`).
            0: the observation alone.
        rollout_temperature (`float`, defaults to `1.0`): sampling temperature over the action set
            while collecting; also the temperature of pi in the loss.
        expert_start (`float`, defaults to `0.0`): a reverse curriculum with privileged start
            states: each training episode starts where the environment family's planner, played
            for k steps from the reset state, leaves it, k uniform in 0 ... min(floor(expert_start
            * L), L - 1) for a shortest solution of length L (the same k for the same reset seed;
            :class:`ricol_trl.envs.wrappers.ExpertStart`). The planner's k steps are not rows and
            do not count toward ``max_episode_steps``. States near the goal that the policy seldom
            reaches (an object carried beside its target) are then visited from the first
            iteration. Evaluation episodes start from the reset state. BabyAI only; the planner
            reads the true state (what the update learns from is still the reflector's). 0: off.
        max_episode_steps (`int` or `None`, defaults to `None`): optional cap on the length of the
            training episodes on top of the environment's own limit (evaluation has its own,
            ``eval_max_episode_steps``).
        rollout_seed (`int`, defaults to `0`): episode i of iteration k is reset with seed
            ``rollout_seed + k * episodes_per_iteration + i``.
        env_kwargs (`dict` or `None`): keyword arguments for environments given by id.
        max_env_failures (`int`, defaults to `10`): an environment raising in ``reset``/``step``
            loses that episode (logged as ``env_failures``, replaced by a new one); more failures
            than this in one rollout stop the run with a clear error.

    Parameters of RICL (docs/method.md, sections 4-7):
        advantage_estimator (`str`, defaults to `"ricl"`): ``"ricl"`` (log-ratio of the policy with
            and without feedback), ``"expert"`` (the distillation ceiling: pi* uniform over the
            reflector's ``optimal_actions`` of each visited state, no in-context scoring; needs a
            scripted expert reflector and ``loss_type="target"``), ``"labels"`` (plain
            distillation of the reflector's labels: pi* uniform over the actions it recommended at
            each visited state, as given -- under ``NoisyReflector`` the wrong ones too; needs a
            reflector that names actions and ``loss_type="target"``), or the baselines
            ``"monte_carlo"`` (return-to-go minus a baseline), ``"rwr"`` (reward-weighted
            regression, exp(G / beta)) and ``"gigpo"`` (GiGPO's episode- plus anchor-state-level
            group advantages, Feng et al. 2025; each reset seed is played ``group_size`` times);
            the baselines use no reflector and need ``loss_type="token_awr"``.
        beta (`float`, defaults to `1.0`): the KL temperature beta of A = beta (rho + log Z).
        alpha (`float`, defaults to `1.0`): the step alpha of pi* ∝ pi^(1-alpha) pi'^alpha =
            pi exp(alpha A / beta): 0 keeps pi, 1 copies pi', the paper's trust region is
            [0, 1]; above 1 the target moves further than pi' along the same advantage (a sharper
            target when the in-context shift is small).
        base_anchor (`float`, defaults to `0.0`): the share eta in [0, 1] of the target's trust region
            measured from the base model rather than from pi_k, with the reference critic:
            pi* ∝ pi_k^(1-eta) pi_base^eta exp(alpha A / beta), the maximiser of E[alpha A] -
            beta [(1-eta) KL(pi || pi_k) + eta KL(pi || pi_base)]. 0 is the paper's trust region
            around pi_k: an action earlier updates pushed far below the base (because no state
            named it yet) then stays out of reach of a later critic's lift, however large; 1
            tilts the base alone, so the target no longer compounds across iterations. Needs
            ``icl_scorer="reference"`` (or ``"auto"`` resolving to it) and ``loss_type="target"``.
        icl_scorer (`str`, defaults to `"auto"`): which model measures the in-context shift.
            ``"policy"`` (the paper's RICL): pi and pi' are the current policy pi_k without and
            with feedback, and pi* ∝ pi_k^(1-alpha) pi'_k^alpha. ``"reference"``: the
            adapter-disabled base model is a frozen in-context critic: A = beta (rho + log Z) is
            measured with it, and pi* ∝ pi_k exp(alpha A / beta): for a model whose reaction to
            feedback does not survive fine-tuning. Needs adapters. ``"auto"``: ``"reference"`` for
            ``loss_type="target"`` on adapters, ``"policy"`` otherwise (the trainer's
            :attr:`icl_scorer`).
        num_feedback_samples (`int`, defaults to `1`): reflector samples per state; advantages
            are averaged over them.
        max_feedback_chars (`int`, defaults to `300`): the longest feedback inserted into a prompt,
            whatever the reflector answers (cut at a sentence end or word boundary).
        reflector_timeout (`float` or `None`, defaults to `None`): seconds one reflector call (one
            chunk of about 256 steps) may take before its steps get no feedback; ``None`` waits
            (``OpenAIReflector`` has its own per-request ``timeout`` and retries).
        reflector_worker (`str`, defaults to `"auto"`): where reflector calls with a
            ``reflector_timeout`` run, so a hung one is stopped: ``"process"`` (a forked worker
            process, killed at the timeout), ``"thread"`` (abandoned at the timeout; at most 4
            alive, then calls fail at once), ``"auto"`` (the process on Linux for pure-Python
            reflectors, a thread for ``HFReflector`` and ``OpenAIReflector``).
        feedback_position (`str`, defaults to `"after_observation"`): where feedback goes in the
            prompt (see :mod:`ricol_trl.prompts`).
        monte_carlo_baseline (`str` or `None`, defaults to `"batch"`): baseline of the Monte-Carlo
            estimator: ``"batch"`` mean, ``"state"`` mean over identical observations, or ``None``.

    Parameters of GiGPO (``advantage_estimator="gigpo"``; docs/method.md, section 7):
        group_size (`int`, defaults to `4`): episodes per reset seed: the iteration's rollouts play
            ``episodes_per_iteration / group_size`` seeds (the first seeds of the iteration's
            block, ``rollout_seed + k * episodes_per_iteration + j``), each ``group_size`` times;
            ``episodes_per_iteration`` must be a multiple of it. Used only by ``"gigpo"``.
        gigpo_gamma (`float`, defaults to `0.95`): discount of the step-level returns-to-go
            (verl-agent's ``algorithm.gamma``); the episode-level return is undiscounted.
        gigpo_step_weight (`float`, defaults to `1.0`): weight w of the step-level term in
            A = A_E + w A_S (verl-agent's ``step_advantage_w``).
        gigpo_mode (`str`, defaults to `"mean_std_norm"`): ``"mean_std_norm"`` (centre by the
            group mean, divide by its standard deviation + 1e-6) or ``"mean_norm"`` (centre only,
            the no-std option), at both levels.
        gigpo_anchor (`str`, defaults to `"observation"`): what makes two visited states the same
            anchor state: the ``observation`` text (GiGPO's choice: what the agent sees, so
            partially observed states that look alike share a group), or the true ``state`` the
            environment reports (``env_state`` without its step counter: exact, privileged).

    Parameters of the update:
        loss_type (`str`, defaults to `"target"`): ``"target"`` -- weighted NLL to pi* over the
            action set, each state's prompt packed with its K actions (one forward per state);
            ``"token_awr"`` -- per-token advantage-weighted regression on the taken action;
            ``"self_distill"`` -- SDPO-style self-distillation on the taken action's tokens toward
            the feedback-conditioned teacher pi'_k (``advantage_estimator="ricl"``, no advantage
            involved; the ``distillation_*`` fields below).
        awr_clip (`float`, defaults to `20.0`): upper clip of the per-token AWR weights (after
            their batch normalisation).
        kl_coef (`float`, defaults to `0.0`): coefficient of KL(pi_theta || pi_ref), the reference
            being the model with its adapter disabled; 0 skips the reference forward.
        update_chunk_size (`int`, defaults to `0`): ``loss_type="target"``: states per forward and
            backward inside a micro-batch (:func:`ricol_trl.losses.target_loss_backward`): the
            micro-batch's shared prefix runs once, its states in chunks of this size, and the
            gradient is the one pass's (to float rounding) for less memory (fp32, folded rows:
            chunks of 2 measured at one pass's speed, chunks of 1 at 1.2x; on a CPU with native bf16
            1.19x and 1.48x, so it stays off in the main job; docs/trainer.md, "Memory").
            ``0`` (default) runs
            the micro-batch in one pass. Used in a single process without ``kl_coef``; elsewhere the
            micro-batch runs in one pass.
        update_fold_tokens (`int` or `None`, defaults to `None`): the update packs a micro-batch's
            states (each prompt after the shared prefix, with its actions) into rows of at most
            this many tokens (:func:`ricol_trl.scoring.pack_states`), each state seeing the prefix
            and itself only: the same loss and gradient to float rounding, the prefix's keys and
            values expanded to fewer rows. ``0``: a row per state. ``None`` (default):
            :data:`ricol_trl.scoring.FOLD_TOKENS` (1,024) where the update runs in fp32 and ``0``
            where it runs in bf16 (``bf16=True``): measured on the README main job, folding
            took the fp32 peak resident set from 4.3 to 3.6 GB at the same speed, and in bf16
            raised it (3.6 to 4.0 GB) for 3-5 % more update time (docs/scoring.md, "Folded rows").
        release_memory (`bool`, defaults to `False`): give the C heap's freed pages back to the
            operating system (glibc's ``malloc_trim``, :mod:`ricol_trl.trainer.heap`) after each
            iteration's rollout, reflection and scoring, after every optimizer step and after each
            evaluation: the same results, a smaller resident set outside the update, some page
            faults more. With ``update_chunk_size=2`` it took the README main job's peak from 3.6
            to 2.6 GB (docs/trainer.md, "Memory").

    Parameters of the self-distillation loss (``loss_type="self_distill"``; TRL's ``SDPOConfig``
    names and defaults; the teacher is pi_k with the step's feedback, scored once per iteration):
        distillation_mode (`str`, defaults to `"sampled_token"`): ``"sampled_token"`` (SDPO's
            default: the reverse-KL estimator on the taken tokens, needs only the teacher's
            log-prob of each taken token), ``"full_logits"`` (the divergence over the whole
            vocabulary at each token) or ``"topk_logits"`` (over the student's top
            ``distillation_topk`` tokens).
        distillation_alpha (`float`, defaults to `1.0`): the divergence of TRL's
            ``compute_divergence``: 0 forward KL(teacher || student), 1 reverse KL(student ||
            teacher), in between the interpolation through their mixture; ``"sampled_token"``
            needs 1.
        distillation_topk (`int` or `None`, defaults to `None`): the k of ``"topk_logits"`` (set it
            there, leave it unset otherwise).
        distillation_add_tail (`bool`, defaults to `False`): ``"topk_logits"``: one more bucket for
            the probability outside the top k (instead of renormalising the top k).
        distillation_is_clip (`float` or `None`, defaults to `2.0`): per-token importance ratio
            pi_theta / pi_k (pi_k the policy that acted) clipped at this and multiplied into the
            loss, as SDPO does once the policy has moved away from the rollout's; ``None`` turns
            it off.

    Evaluation and storage:
        eval_episodes (`int`, defaults to `8`): greedy episodes played by ``evaluate()``.
        eval_seed (`int`, defaults to `100000`): evaluation episode i is reset with seed
            ``eval_seed + i`` (apart from the training seeds).
        eval_max_episode_steps (`int` or `None`, defaults to `None`): cap on evaluation episodes;
            ``None`` plays them to the environment's own step cap (64 for BabyAI goto, as in
            BALROG), so figures compare with published ones.
        eval_loop_escape (`bool`, defaults to `False`): play the evaluation episodes greedily with
            loop escape (:class:`~ricol_trl.rollout.RolloutSettings` ``loop_escape``: at an
            observation already seen in the episode, the most likely action taken least often
            there).
        eval_every_iterations (`int`, defaults to `0`): run :meth:`evaluate` after every N-th
            iteration's update and after the last one (a point on the learning curve each time);
            0 never evaluates during training.
        agreement_states (`int`, defaults to `0`): size of a fixed held-out state set (states of
            uniform-random episodes reset from ``eval_seed + 500000``, never a training or
            evaluation seed) on which the expert agreement of the policy is measured before every
            iteration and by :meth:`evaluate`: ``agreement/p_optimal`` (mean probability of the
            reflector's optimal action set) and ``agreement/argmax`` (how often the greedy
            action is optimal). Needs a reflector that reports ``optimal_actions``; 0 skips it.
        scoring_batch_size (`int`, defaults to `16`): states per scoring forward (rollout and
            in-context scoring).
        scoring_precision (`str`, defaults to `"auto"`): ``"fp32"``, ``"bf16"``, or ``"auto"``:
            bf16 where the hardware runs it natively (a CUDA GPU with bf16, a CPU with
            AVX512-BF16 or AMX), fp32 elsewhere (:func:`ricol_trl.scoring.preferred_precision`;
            ``$RICOL_TRL_PRECISION`` forces it). The precision the policy acts in: rollouts,
            evaluation, the held-out agreement.
        bf16 (`bool`, defaults to `False`): the update's forwards and backwards autocast to bf16
            (TrainingArguments' ``bf16``; the LoRA weights and the optimizer stay fp32). Off by
            default, whatever precision the policy acts in: on the README main job, acting in
            bf16, the bf16 update ended 23.5 points below the fp32 update on average over six
            paired training seeds (docs/trainer.md, "Precision"), for a 1.44x faster update. On a CPU,
            ``True`` needs ``use_cpu=True`` (TrainingArguments' rule).
        critic_precision (`str`, defaults to `"auto"`): the precision of the forwards that define
            the training target -- in-context scoring (pi and pi') and pi_k in the target --
            ``"fp32"``, ``"bf16"``, or ``"auto"`` (as above, so by default the same as the
            policy's). Where it differs from the resolved ``scoring_precision``, pi_k is scored
            again in it instead of reusing the rollout's log-probs (one more pass).
        score_memo_size (`int`, defaults to `200000`): states whose action scores are kept, keyed
            by the scoring function's content fingerprint, the prompt's tokens and the action
            set (:class:`ricol_trl.scoring.ScoreMemo`): a state scored again by the same function
            is read back instead of run -- the frozen reference critic (``icl_scorer="reference"``)
            on a view seen in an earlier iteration, the same view at another step, and, at the
            first iteration, the rollout's own scores of the plain prompts (a fresh LoRA adapter
            adds exactly zero, so the policy is still the base model). Saved as
            ``output_dir/score_memo-rank<N>.bin`` with every iteration, read back when the trainer
            starts on that folder (a resume). ``0``
            turns it off (every state is scored).
        synced_forwards (`bool` or `None`, defaults to `None`): make every process run the same
            number of forward passes in each phase -- rollout, scoring, diagnostics, evaluation,
            each micro-batch of the update (:class:`ricol_trl.synced.SyncedForwards`): a process
            whose work ended early runs one-token forwards while another still runs real ones.
            Sharded parameters (FSDP, DeepSpeed ZeRO-3) need it, as each forward gathers them from
            every process; without it such a run hangs at the first phase whose work differs
            between processes. ``None`` (default): on when accelerate's state is FSDP or DeepSpeed
            ZeRO-3 (or the model's parameters are already sharded) and there are several
            processes; ``True``/``False`` force it. While on, the scorer and the update call the
            whole model (no separate decoder and LM head; the update's shared-prefix forward is
            off, so each micro-batch makes exactly one forward with gradients), and the score memo
            is off (a process sees only its shard of the weights it would fingerprint).
        save_trajectories (`bool`, defaults to `True`): save every iteration's scored trajectories
            under ``output_dir/trajectories/iteration-XXXX`` (needed to resume without redoing
            rollouts).
        learning_curve (`bool`, defaults to `True`): write ``output_dir/learning_curve.png`` after
            training.
        min_free_disk_mb (`float`, defaults to `100`): an iteration does not start (clear error, no
            work lost) unless ``output_dir``'s disk has this much free space, and at least twice
            what the last iteration's rows plus the last checkpoint took.
        durable_saves (`bool`, defaults to `True`): fsync every save a resume relies on (an
            iteration's rows and metrics, checkpoints, the reflection cache once per iteration)
            before and after its rename, so a power loss leaves each save whole or absent, never
            a renamed folder of empty files (:mod:`ricol_trl.durability`; cost in
            docs/reliability.md). ``False`` skips the fsyncs (a kill is still survived).
        model_init_kwargs (`dict` or `None`): keyword arguments of ``from_pretrained`` when the model
            is given by id (``trust_remote_code`` stays off unless set here).
        hub_push_trajectories (`bool`, defaults to `False`): ``push_to_hub`` also uploads
            ``output_dir/trajectories`` and the reflection cache (by default only the adapter,
            tokenizer, model card and learning curve go to the model repo).
        sealed_save_total_limit (`int` or `None`, defaults to `None`): the most checkpoints kept,
            as ``save_total_limit`` would: RICOL moves a ``save_total_limit`` given to the config
            here and hands the Trainer ``None``, so that the Trainer deletes nothing itself; the
            trainer deletes the oldest checkpoints (keeping the best one, as the Trainer does) only
            once the new one is sealed (written in full, synced with ``durable_saves``, its
            manifest last), so a kill or a full disk during a save always leaves a complete one.
            Set either field (``save_total_limit``, as usual, or this one); ``None`` keeps them all.

    ``hub_token`` is never pickled (``training_args.bin`` in checkpoints holds ``None``); copies made
    with :mod:`copy` keep it.

    Defaults changed from ``TrainingArguments``: ``learning_rate=1e-3`` (LoRA),
    ``per_device_train_batch_size=8``, ``lr_scheduler_type="constant"``, ``logging_steps=1``,
    ``save_strategy="no"``, ``ddp_find_unused_parameters=False``.

    The learning defaults (``history_window=0``, ``alpha=1``, ``icl_scorer="auto"``,
    ``learning_rate=1e-3``, micro-batches of 8, one epoch per iteration) are those of
    ``examples/train_babyai_goto.yaml``.
    """

    num_iterations: int = field(default=4, metadata={"help": "Outer RICOL iterations."})
    episodes_per_iteration: int = field(default=16, metadata={"help": "Episodes collected per iteration (all processes)."})
    num_envs: int = field(default=8, metadata={"help": "Environments played side by side per process."})
    epochs_per_iteration: int = field(default=1, metadata={"help": "Passes over all of an iteration's rows."})
    updates_per_iteration: int | None = field(default=None, metadata={"help": "Fixed optimizer steps per iteration (None: epochs over all rows)."})
    aggregate_iterations: int = field(default=0, metadata={"help": "Earlier iterations whose saved rows the update also draws from (-1: all; needs advantage_estimator labels or expert)."})
    label_balance: float = field(default=0.0, metadata={"help": "Exponent p of the rare-label weighting: a row weighs sum_a pi*(a) mass(a)^-p over the update's pool (0: off, 1: class-balanced; needs advantage_estimator labels or expert)."})
    history_window: int = field(default=DEFAULT_HISTORY_WINDOW, metadata={"help": "Past (observation, action) pairs in the prompt."})
    rollout_temperature: float = field(default=1.0, metadata={"help": "Sampling temperature over the action set."})
    expert_start: float = field(default=0.0, metadata={"help": "Training episodes start k steps along the planner's shortest solution of length L, k uniform in 0..floor(expert_start*L) (BabyAI; 0: off)."})
    max_episode_steps: int | None = field(default=None, metadata={"help": "Optional cap on episode length."})
    rollout_seed: int = field(default=0, metadata={"help": "Base reset seed of the training episodes."})
    env_kwargs: dict | None = field(default=None, metadata={"help": "Keyword arguments of environments given by id."})
    max_env_failures: int = field(default=10, metadata={"help": "Environment exceptions tolerated per rollout."})
    advantage_estimator: str = field(default="ricl", metadata={"help": f"One of {ADVANTAGE_ESTIMATORS}."})
    beta: float = field(default=1.0, metadata={"help": "KL temperature beta (> 0)."})
    alpha: float = field(default=1.0, metadata={"help": "Step alpha >= 0 of pi* (trust region [0, 1]; > 1 extrapolates)."})
    base_anchor: float = field(default=0.0, metadata={"help": "Share eta in [0, 1] of pi*'s trust region measured from the base model (reference critic): pi* ∝ pi_k^(1-eta) pi_base^eta exp(alpha A / beta)."})
    icl_scorer: str = field(default="auto", metadata={"help": "'policy' (pi_k with feedback, the paper's), 'reference' (the base model as in-context critic) or 'auto' (reference for the target loss on adapters)."})
    num_feedback_samples: int = field(default=1, metadata={"help": "Reflector samples per state."})
    max_feedback_chars: int = field(default=300, metadata={"help": "Longest feedback inserted into a prompt."})
    reflector_timeout: float | None = field(default=None, metadata={"help": "Seconds per reflector call (None: no limit)."})
    reflector_worker: str = field(default="auto", metadata={"help": f"Where timed reflector calls run: one of {WORKERS}."})
    feedback_position: str = field(default="after_observation", metadata={"help": f"One of {FEEDBACK_POSITIONS}."})
    monte_carlo_baseline: str | None = field(default="batch", metadata={"help": "'batch', 'state' or None."})
    group_size: int = field(default=4, metadata={"help": "gigpo: episodes per reset seed (a divisor of episodes_per_iteration)."})
    gigpo_gamma: float = field(default=0.95, metadata={"help": "gigpo: discount of the step-level returns-to-go, in [0, 1]."})
    gigpo_step_weight: float = field(default=1.0, metadata={"help": "gigpo: weight w >= 0 of the step-level advantage."})
    gigpo_mode: str = field(default="mean_std_norm", metadata={"help": f"gigpo: one of {GIGPO_MODES}."})
    gigpo_anchor: str = field(default="observation", metadata={"help": f"gigpo: anchor states keyed by one of {GIGPO_ANCHORS}."})
    loss_type: str = field(default="target", metadata={"help": f"One of {LOSS_TYPES}."})
    awr_clip: float = field(default=20.0, metadata={"help": "Upper clip of per-token AWR weights."})
    kl_coef: float = field(default=0.0, metadata={"help": "Coefficient of KL to the adapter-disabled reference."})
    update_chunk_size: int = field(default=0, metadata={"help": "States per forward/backward within a target-loss micro-batch (0: one pass)."})
    update_fold_tokens: int | None = field(default=None, metadata={"help": "Fold a micro-batch's states into rows of at most this many tokens (0: a row per state; None: 1024 for an fp32 update, 0 for bf16)."})
    release_memory: bool = field(default=False, metadata={"help": "Give the heap's freed pages back to the OS after each phase and optimizer step (glibc)."})
    distillation_mode: str = field(default="sampled_token", metadata={"help": f"self_distill: one of {DISTILLATION_MODES}."})
    distillation_alpha: float = field(default=1.0, metadata={"help": "self_distill: 0 forward KL, 1 reverse KL, between: interpolated."})
    distillation_topk: int | None = field(default=None, metadata={"help": "self_distill: k of distillation_mode='topk_logits'."})
    distillation_add_tail: bool = field(default=False, metadata={"help": "self_distill: a tail bucket beside the top k."})
    distillation_is_clip: float | None = field(default=2.0, metadata={"help": "self_distill: clip of the importance ratio to pi_k (None: off)."})
    eval_episodes: int = field(default=8, metadata={"help": "Greedy evaluation episodes."})
    eval_seed: int = field(default=100_000, metadata={"help": "Base reset seed of evaluation episodes."})
    eval_max_episode_steps: int | None = field(default=None, metadata={"help": "Cap on evaluation episodes (None: the environment's own)."})
    eval_loop_escape: bool = field(default=False, metadata={"help": "Greedy evaluation with loop escape: at an observation "
                                                                    "seen before in the episode, the best action least tried there."})
    eval_every_iterations: int = field(default=0, metadata={"help": "Evaluate after every N-th iteration and the last (0: never)."})
    agreement_states: int = field(default=0, metadata={"help": "Held-out states for the expert-agreement metric (0: off)."})
    scoring_batch_size: int = field(default=16, metadata={"help": "States per scoring forward."})
    scoring_precision: str = field(default="auto", metadata={"help": "'auto', 'fp32' or 'bf16': the precision the policy acts in."})
    critic_precision: str = field(default="auto", metadata={"help": "'fp32', 'bf16' or 'auto': the precision of in-context scoring and of pi_k in the target."})
    bf16: bool = field(default=False, metadata={"help": "bf16 autocast of the update (off by default: measured to cost learning; the LoRA weights stay fp32)."})
    score_memo_size: int = field(default=200_000, metadata={"help": "States whose scores are kept and reused by the same scoring function (0: off)."})
    synced_forwards: bool | None = field(default=None, metadata={"help": "Same number of forwards on every process (sharded models); None: on under FSDP/ZeRO-3."})
    save_trajectories: bool = field(default=True, metadata={"help": "Save every iteration's trajectories."})
    learning_curve: bool = field(default=True, metadata={"help": "Write learning_curve.png after training."})
    min_free_disk_mb: float = field(default=100.0, metadata={"help": "Free disk space an iteration needs to start."})
    durable_saves: bool = field(default=True, metadata={"help": "fsync saves so they survive power loss."})
    model_init_kwargs: dict | None = field(default=None, metadata={"help": "from_pretrained keyword arguments."})
    hub_push_trajectories: bool = field(default=False, metadata={"help": "push_to_hub also uploads trajectories."})
    sealed_save_total_limit: int | None = field(default=None, metadata={"help": (
        "The most checkpoints kept (save_total_limit is moved here and the Trainer gets None): older ones are "
        "deleted only after the new one is sealed.")})

    # TrainingArguments defaults that suit RICOL
    learning_rate: float = field(default=1e-3, metadata={"help": "Initial AdamW learning rate (LoRA)."})
    per_device_train_batch_size: int = field(default=8, metadata={"help": "States per micro-batch."})
    lr_scheduler_type: str = field(default="constant", metadata={"help": "Scheduler (the step count is only bounded in advance)."})
    logging_steps: float = field(default=1, metadata={"help": "Log every X optimizer steps."})
    save_strategy: str = field(default="no", metadata={"help": "Checkpoint strategy ('no', 'steps', 'epoch')."})
    ddp_find_unused_parameters: bool | None = field(default=False, metadata={"help": "DDP's find_unused_parameters (every LoRA weight is used)."})

    def __post_init__(self):
        self._parse_json_mappings()
        errors = self._value_errors() + self._combination_errors()
        if errors:
            raise ValueError("invalid RICOLConfig: " + "; ".join(errors))
        if self.save_total_limit is not None:   # rotated by RICOLTrainer after the seal, not by the Trainer
            self.sealed_save_total_limit, self.save_total_limit = self.save_total_limit, None
        if self.update_fold_tokens is None:   # by measurement: folding pays in fp32, not in bf16
            from ..scoring import FOLD_TOKENS

            self.update_fold_tokens = 0 if (self.bf16 or self.fp16) else FOLD_TOKENS
        self._start_cpu_process_group()
        super().__post_init__()   # sets the devices up (TrainingArguments.device): after the group exists

    def _parse_json_mappings(self) -> None:
        """``env_kwargs`` and ``model_init_kwargs`` given as JSON strings (from the command line)
        parsed; either must be a mapping (or ``None``), else ``ValueError``."""
        for name in ("env_kwargs", "model_init_kwargs"):
            value = getattr(self, name)
            if isinstance(value, str):
                try:
                    setattr(self, name, json.loads(value))
                except json.JSONDecodeError as error:
                    raise ValueError(f"{name} must be a mapping (JSON on the command line): {error}") from None
            if getattr(self, name) is not None and not isinstance(getattr(self, name), dict):
                raise ValueError(f"{name} must be a mapping, got {type(getattr(self, name)).__name__}")

    def _value_errors(self) -> list[str]:
        """What is wrong with each setting on its own: counts, ranges and choices."""
        errors = []

        def check(ok: bool, message: str) -> None:
            if not ok:
                errors.append(message)

        for name in ("num_iterations", "episodes_per_iteration", "num_envs", "epochs_per_iteration",
                     "num_feedback_samples", "scoring_batch_size", "max_feedback_chars"):
            value = getattr(self, name)
            check(isinstance(value, int) and value >= 1, f"{name} must be an integer >= 1, got {value!r}")
        check(self.updates_per_iteration is None or (isinstance(self.updates_per_iteration, int) and self.updates_per_iteration >= 1),
              f"updates_per_iteration must be None or an integer >= 1, got {self.updates_per_iteration!r}")
        check(isinstance(self.aggregate_iterations, int) and not isinstance(self.aggregate_iterations, bool)
              and self.aggregate_iterations >= -1,
              f"aggregate_iterations must be an integer >= -1 (-1: every earlier iteration, 0: none), "
              f"got {self.aggregate_iterations!r}")
        check(self.synced_forwards in (None, True, False),
              f"synced_forwards must be True, False or None (on under FSDP or ZeRO-3), got {self.synced_forwards!r}")
        check(isinstance(self.score_memo_size, int) and self.score_memo_size >= 0,
              f"score_memo_size must be an integer >= 0 (0 turns the memo off), got {self.score_memo_size!r}")
        check(isinstance(self.eval_every_iterations, int) and self.eval_every_iterations >= 0,
              f"eval_every_iterations must be an integer >= 0, got {self.eval_every_iterations!r}")
        check(isinstance(self.agreement_states, int) and self.agreement_states >= 0,
              f"agreement_states must be an integer >= 0, got {self.agreement_states!r}")
        errors += _raised(check_history_window, self.history_window)   # the one check of prompts
        check(isinstance(self.max_env_failures, int) and self.max_env_failures >= 0,
              f"max_env_failures must be an integer >= 0, got {self.max_env_failures!r}")
        check(isinstance(self.eval_episodes, int) and self.eval_episodes >= 0,
              f"eval_episodes must be an integer >= 0, got {self.eval_episodes!r}")
        check(self.max_episode_steps is None or (isinstance(self.max_episode_steps, int) and self.max_episode_steps >= 1),
              f"max_episode_steps must be None or an integer >= 1, got {self.max_episode_steps!r}")
        check(self.eval_max_episode_steps is None or (isinstance(self.eval_max_episode_steps, int) and self.eval_max_episode_steps >= 1),
              f"eval_max_episode_steps must be None or an integer >= 1, got {self.eval_max_episode_steps!r}")
        check(self.reflector_worker in WORKERS, f"reflector_worker must be one of {WORKERS}, got {self.reflector_worker!r}")
        check(self.reflector_timeout is None or (_number(self.reflector_timeout) and self.reflector_timeout > 0),
              f"reflector_timeout must be None or > 0 seconds, got {self.reflector_timeout!r}")
        check(_number(self.min_free_disk_mb) and self.min_free_disk_mb >= 0,
              f"min_free_disk_mb must be >= 0, got {self.min_free_disk_mb!r}")
        check(_number(self.expert_start) and 0 <= self.expert_start <= 1,
              f"expert_start must be a number in [0, 1] (a fraction of the planner's solution; 0: off), got {self.expert_start!r}")
        check(_number(self.label_balance) and 0 <= self.label_balance < float("inf"),
              f"label_balance must be a number >= 0 (0: every row weighs 1), got {self.label_balance!r}")
        check(_number(self.beta) and self.beta > 0, f"beta must be > 0, got {self.beta!r}")
        check(_number(self.alpha) and self.alpha >= 0, f"alpha must be >= 0, got {self.alpha!r}")
        check(_number(self.base_anchor) and 0 <= self.base_anchor <= 1,
              f"base_anchor must be a number in [0, 1], got {self.base_anchor!r}")
        check(_number(self.rollout_temperature) and self.rollout_temperature > 0,
              f"rollout_temperature must be > 0, got {self.rollout_temperature!r}")
        check(_number(self.awr_clip) and self.awr_clip > 0, f"awr_clip must be > 0, got {self.awr_clip!r}")
        check(_number(self.kl_coef) and self.kl_coef >= 0, f"kl_coef must be >= 0, got {self.kl_coef!r}")
        check(isinstance(self.update_chunk_size, int) and self.update_chunk_size >= 0,
              f"update_chunk_size must be an integer >= 0 (0: the micro-batch in one pass), got {self.update_chunk_size!r}")
        check(self.update_fold_tokens is None or (isinstance(self.update_fold_tokens, int) and self.update_fold_tokens >= 0),
              f"update_fold_tokens must be None or an integer >= 0 (0: a row per state), got {self.update_fold_tokens!r}")
        check(isinstance(self.release_memory, bool), f"release_memory must be True or False, got {self.release_memory!r}")
        check(self.loss_type in LOSS_TYPES, f"loss_type must be one of {LOSS_TYPES}, got {self.loss_type!r}")
        check(self.advantage_estimator in ADVANTAGE_ESTIMATORS,
              f"advantage_estimator must be one of {ADVANTAGE_ESTIMATORS}, got {self.advantage_estimator!r}")
        check(self.feedback_position in FEEDBACK_POSITIONS,
              f"feedback_position must be one of {FEEDBACK_POSITIONS}, got {self.feedback_position!r}")
        check(self.monte_carlo_baseline in ("batch", "state", None),
              f"monte_carlo_baseline must be 'batch', 'state' or None, got {self.monte_carlo_baseline!r}")
        check(self.icl_scorer in ("auto", "policy", "reference"),
              f"icl_scorer must be 'auto', 'policy' or 'reference', got {self.icl_scorer!r}")
        check(self.scoring_precision in ("auto", "fp32", "bf16"),
              f"scoring_precision must be 'auto', 'fp32' or 'bf16', got {self.scoring_precision!r}")
        check(self.critic_precision in ("auto", "fp32", "bf16"),
              f"critic_precision must be 'auto', 'fp32' or 'bf16', got {self.critic_precision!r}")
        check(isinstance(self.group_size, int) and not isinstance(self.group_size, bool) and self.group_size >= 1,
              f"group_size must be an integer >= 1, got {self.group_size!r}")
        check(_number(self.gigpo_gamma) and 0 <= self.gigpo_gamma <= 1, f"gigpo_gamma must be in [0, 1], got {self.gigpo_gamma!r}")
        check(_number(self.gigpo_step_weight) and 0 <= self.gigpo_step_weight < float("inf"),
              f"gigpo_step_weight must be a finite number >= 0, got {self.gigpo_step_weight!r}")
        check(self.gigpo_mode in GIGPO_MODES, f"gigpo_mode must be one of {GIGPO_MODES}, got {self.gigpo_mode!r}")
        check(self.gigpo_anchor in GIGPO_ANCHORS, f"gigpo_anchor must be one of {GIGPO_ANCHORS}, got {self.gigpo_anchor!r}")
        check(self.distillation_mode in DISTILLATION_MODES,
              f"distillation_mode must be one of {DISTILLATION_MODES}, got {self.distillation_mode!r}")
        check(_number(self.distillation_alpha) and 0 <= self.distillation_alpha <= 1,
              f"distillation_alpha must be in [0, 1], got {self.distillation_alpha!r}")
        check(self.distillation_is_clip is None or (_number(self.distillation_is_clip) and self.distillation_is_clip > 0),
              f"distillation_is_clip must be None or > 0, got {self.distillation_is_clip!r}")
        return errors

    def _combination_errors(self) -> list[str]:
        """What is wrong with settings together: an estimator and a loss that do not fit, a group
        layout, the self-distillation options, the two names of the checkpoint limit."""
        errors = []

        def check(ok: bool, message: str) -> None:
            if not ok:
                errors.append(message)

        if self.advantage_estimator in ("monte_carlo", "rwr", "gigpo") and self.loss_type == "target":
            errors.append(
                f"advantage_estimator={self.advantage_estimator!r} gives only the taken action's advantage; "
                "loss_type='target' needs one per action (advantage_estimator='ricl'): use loss_type='token_awr'"
            )
        if self.advantage_estimator == "gigpo" and isinstance(self.group_size, int) and self.group_size >= 1 and (
                isinstance(self.episodes_per_iteration, int) and self.episodes_per_iteration % self.group_size):
            errors.append(
                f"advantage_estimator='gigpo' plays each reset seed group_size={self.group_size} times: "
                f"episodes_per_iteration={self.episodes_per_iteration} must be a multiple of it")
        if isinstance(self.aggregate_iterations, int) and self.aggregate_iterations != 0:
            if self.advantage_estimator not in POLICY_FREE_ESTIMATORS:
                errors.append(f"aggregate_iterations={self.aggregate_iterations} trains again on earlier iterations' "
                              f"targets, which stay right only when they do not depend on the policy that played; "
                              f"advantage_estimator={self.advantage_estimator!r} does: use advantage_estimator='labels' "
                              "or 'expert', or set aggregate_iterations=0")
            if not self.save_trajectories:
                errors.append(f"aggregate_iterations={self.aggregate_iterations} reads earlier iterations' rows from "
                              "output_dir/trajectories: set save_trajectories=True")
        if _number(self.label_balance) and self.label_balance > 0 and self.advantage_estimator not in POLICY_FREE_ESTIMATORS:
            errors.append(f"label_balance={self.label_balance} weighs rows by the actions their target names; "
                          f"advantage_estimator={self.advantage_estimator!r} names none: use advantage_estimator="
                          "'labels' or 'expert', or set label_balance=0")
        if self.icl_scorer == "reference" and self.loss_type != "target":
            errors.append("icl_scorer='reference' tilts pi_k over the action set: use loss_type='target'")
        if _number(self.base_anchor) and self.base_anchor > 0 and (
                self.loss_type != "target" or self.icl_scorer == "policy" or self.advantage_estimator != "ricl"):
            errors.append(f"base_anchor={self.base_anchor} anchors RICOL's target to the frozen critic's base model: it needs "
                          "advantage_estimator='ricl', loss_type='target' and icl_scorer='reference' (or 'auto'); set base_anchor=0")
        if self.loss_type == "self_distill":
            if self.advantage_estimator != "ricl":
                errors.append(f"loss_type='self_distill' distils the feedback-conditioned teacher pi' that "
                              f"advantage_estimator='ricl' scores, not {self.advantage_estimator!r}: use advantage_estimator='ricl'")
            if self.distillation_mode == "sampled_token" and self.distillation_alpha != 1.0:
                errors.append("distillation_mode='sampled_token' estimates the reverse KL only: set distillation_alpha=1.0, "
                              "or use distillation_mode='full_logits' or 'topk_logits'")
        if self.distillation_mode == "topk_logits":
            check(isinstance(self.distillation_topk, int) and not isinstance(self.distillation_topk, bool)
                  and self.distillation_topk >= 1,
                  f"distillation_mode='topk_logits' needs distillation_topk, an integer >= 1, got {self.distillation_topk!r}")
        elif self.distillation_topk is not None:
            errors.append(f"distillation_topk={self.distillation_topk!r} applies to distillation_mode='topk_logits' only: "
                          "leave it unset (None)")
        if self.advantage_estimator in ("expert", "labels") and self.loss_type != "target":
            errors.append(f"advantage_estimator={self.advantage_estimator!r} gives pi* over the whole action set: "
                          "use loss_type='target'")
        check(self.save_total_limit is None or self.sealed_save_total_limit is None
              or self.save_total_limit == self.sealed_save_total_limit,
              f"save_total_limit={self.save_total_limit!r} and sealed_save_total_limit={self.sealed_save_total_limit!r} "
              "are the same setting: give one of them")
        return errors

    def _start_cpu_process_group(self) -> None:
        """Start the process group of a multi-process ``use_cpu`` run with ``ddp_timeout``, before
        ``TrainingArguments.__post_init__`` sets the devices up (which would start it itself).

        TrainingArguments passes ``ddp_timeout`` to the process group on GPUs but not with
        ``use_cpu=True`` (gloo keeps its 30 minutes): started here first, with it, a process that
        hangs stops the others after ``ddp_timeout`` seconds on every device."""
        import torch.distributed as dist

        if self.use_cpu and int(os.environ.get("WORLD_SIZE", "1")) > 1 and dist.is_available() and not dist.is_initialized():
            dist.init_process_group(backend=self.ddp_backend or "gloo", timeout=timedelta(seconds=self.ddp_timeout))

    # Checkpoints pickle the arguments (training_args.bin): the Hub token must not go with them.
    def __getstate__(self):
        state = dict(self.__dict__)
        state["hub_token"] = None
        return state

    def __setstate__(self, state):
        self.__dict__.update(state)

    def __copy__(self):
        clone = type(self).__new__(type(self))
        clone.__dict__.update(self.__dict__)
        return clone

    def __deepcopy__(self, memo):
        clone = type(self).__new__(type(self))
        memo[id(self)] = clone
        clone.__dict__.update({k: copy.deepcopy(v, memo) for k, v in self.__dict__.items()})
        return clone


def _number(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and value == value


def _raised(check: Any, value: Any) -> list[str]:
    """The message of the ``ValueError`` that ``check(value)`` raises, as a one-item list (empty
    when it passes): a check of another module that raises, joined to the list of value errors."""
    try:
        check(value)
    except ValueError as error:
        return [str(error)]
    return []
