"""What a :class:`~ricol_trl.trainer.RICOLTrainer` is given, checked and made ready before
anything runs: every mistake that can be seen from the arguments fails here, with the fix named,
not mid-run -- and, through :func:`check_before_loading`, before the model's weights load."""

from __future__ import annotations

import warnings
from typing import Any

import datasets
import torch
from accelerate.utils import DistributedType
from transformers import set_seed
from transformers.integrations import is_deepspeed_zero3_enabled

from ..envs import step_cap
from ..iteration import FEEDBACK_COLUMN, Scorers
from ..models import CHATML_TEMPLATE, check_model_path, load_model
from ..scoring import ActionScorer, ScoreMemo, preferred_precision
from ..synced import SyncedPhases, is_sharded
from ..trajectories import validate_trajectories
from . import schedule, storage
from .ricol_config import RICOLConfig

__all__ = ["check_config", "check_data", "check_before_loading", "prepare_model", "resolve_icl_scorer", "make_scorers", "check_evaluation",
           "check_environments", "synced_phases"]

#: the model_init_kwargs a model given by id takes (the others are refused before it loads)
_MODEL_INIT_KEYS = ("dtype", "trust_remote_code")

#: what each reflected estimator asks of a reflector when the rows lack it
_REFLECTOR_NEEDED = {
    "ricl": "advantage_estimator='ricl' needs a reflector (e.g. BabyAIHindsightReflector(), HFReflector(...), "
            "OpenAIReflector(...)), or a train_dataset with a 'feedback' column",
    "expert": "advantage_estimator='expert' needs a scripted expert reflector that reports optimal_actions (e.g. "
              "BabyAIHindsightReflector()), or a train_dataset with an 'optimal_actions' column",
    "labels": "advantage_estimator='labels' needs a reflector that names actions (e.g. make_reflector('trajectory', "
              "env_id)), or a train_dataset with a 'feedback_action' column",
}


def check_config(args: Any) -> RICOLConfig:
    """The run's configuration: ``args``, or ``RICOLConfig("ricol-output")`` for ``None``; anything
    but a :class:`RICOLConfig` is refused."""
    args = args if args is not None else RICOLConfig("ricol-output")
    if not isinstance(args, RICOLConfig):
        raise TypeError(f"args must be a RICOLConfig, got {type(args).__name__}")
    return args


def check_data(args, env: Any, reflector: Any, train_dataset: datasets.Dataset | None) -> None:
    """Refuse a run with nothing to play or train on, an offline dataset that is not one of
    trajectories, or an estimator that needs a reflector none is given for."""
    if env is None and train_dataset is None:
        raise ValueError("give env= (online training) or train_dataset= (offline training)")
    if train_dataset is not None:
        if not isinstance(train_dataset, datasets.Dataset):
            raise TypeError(f"train_dataset must be a datasets.Dataset of trajectories, got {type(train_dataset).__name__}")
        validate_trajectories(train_dataset)
    given = set(train_dataset.column_names) if train_dataset is not None else set()
    needed = FEEDBACK_COLUMN.get(args.advantage_estimator)
    if needed is not None and needed not in given and reflector is None:
        raise ValueError(_REFLECTOR_NEEDED[args.advantage_estimator])


def check_before_loading(args, model: Any, env: Any, eval_env: Any, reflector: Any,
                         train_dataset: datasets.Dataset | None, peft_config: Any) -> dict[str, int | None]:
    """Everything the arguments can get wrong, checked before the model's weights load (minutes
    for a large model); returns the environments' own step caps (:func:`check_environments`).

    In this order: the data and the reflector the estimator needs (:func:`check_data`); every
    environment id, made once (an unknown id fails with its close matches); for a model given by
    id, a name written as a local path where no folder is (:func:`ricol_trl.models.check_model_path`),
    its ``model_init_kwargs`` and the options that need adapters; the ``peft_config``'s type; and
    last ``output_dir`` (:func:`storage.check_writable`), the only check that creates something."""
    check_data(args, env, reflector, train_dataset)
    step_caps = check_environments(args, env, eval_env, offline=train_dataset is not None)
    if isinstance(model, str):
        check_model_path(model)
        _model_init_kwargs(args)
        check_adapters(args, adapters=peft_config is not None)
    if peft_config is not None:
        from peft import PeftConfig

        if not isinstance(peft_config, PeftConfig):
            raise TypeError(f"peft_config must be a peft.PeftConfig (e.g. LoraConfig), got {type(peft_config).__name__}")
    storage.check_writable(args.output_dir)
    return step_caps


def _model_init_kwargs(args) -> dict[str, Any]:
    """``load_model``'s keywords from ``model_init_kwargs`` (dtype fp32 and no remote code unless
    given); any other key is refused."""
    init = dict(args.model_init_kwargs or {})
    unsupported = sorted(set(init) - set(_MODEL_INIT_KEYS))
    if unsupported:
        raise ValueError(f"unsupported model_init_kwargs: {unsupported} (supported: {', '.join(_MODEL_INIT_KEYS)})")
    return {"dtype": init.get("dtype", torch.float32), "trust_remote_code": bool(init.get("trust_remote_code", False))}


def prepare_model(model: Any, args, processing_class: Any, peft_config: Any, tags: list[str]) -> tuple[Any, Any, str | None]:
    """``(model, tokenizer, model id)``: the model loaded from an id (:func:`load_model`, with
    ``model_init_kwargs``) or taken as given; the tokenizer with a chat template (ChatML when it
    has none, with a warning) and a pad token; adapters added from ``peft_config`` (initialised
    from the config's seed); the model tagged with ``tags``. The arguments are checked before,
    by :func:`check_before_loading`."""
    model_id = model if isinstance(model, str) else getattr(getattr(model, "config", None), "name_or_path", None)
    if isinstance(model, str):
        model, tokenizer = load_model(model, **_model_init_kwargs(args))
        processing_class = processing_class or tokenizer
    elif args.model_init_kwargs:
        warnings.warn("model_init_kwargs are ignored: the model is already instantiated")
    if processing_class is None:
        raise ValueError("pass processing_class= (the tokenizer) with a model object")
    if getattr(processing_class, "chat_template", None) is None:
        warnings.warn("the tokenizer has no chat template; using ChatML (ricol_trl.models.CHATML_TEMPLATE)")
        processing_class.chat_template = CHATML_TEMPLATE
    if processing_class.pad_token is None:
        processing_class.pad_token = processing_class.eos_token
    if peft_config is not None:
        from peft import PeftModel, get_peft_model

        if isinstance(model, PeftModel):
            raise ValueError("the model already has adapters: pass peft_config=None to train them, or merge them first")
        set_seed(args.seed)  # the adapter's initialisation follows the config's seed
        model = get_peft_model(model, peft_config)
    if hasattr(model, "add_model_tags"):
        model.add_model_tags(tags)
    return model, processing_class, model_id


def resolve_icl_scorer(args, model: Any) -> str:
    """The run's in-context critic, ``"policy"`` or ``"reference"`` (``icl_scorer="auto"``: the
    reference for the target loss on adapters); refuses the options that need adapters (the
    reference critic, the KL term) on a model without them."""
    adapters = hasattr(model, "disable_adapter")
    check_adapters(args, adapters)
    if args.icl_scorer != "auto":
        return args.icl_scorer
    return "reference" if args.loss_type == "target" and adapters else "policy"


def check_adapters(args, adapters: bool) -> None:
    """Refuse the options whose second model is the policy with its adapter disabled (the
    reference critic, the KL term, the base-anchored target) when there are no adapters."""
    if args.icl_scorer == "reference" and not adapters:
        raise ValueError("icl_scorer='reference' needs adapters (peft_config): the critic is the model with its adapter disabled")
    if args.kl_coef > 0 and not adapters:
        raise ValueError("kl_coef > 0 needs adapters (peft_config): the reference is the model with its adapter disabled")
    if args.base_anchor > 0 and not adapters:
        raise ValueError(f"base_anchor={args.base_anchor} needs the reference critic, the model with its adapter disabled: "
                         "train adapters (peft_config) or set base_anchor=0")


def make_scorers(model: Any, tokenizer: Any, args, memo: ScoreMemo | None, icl_scorer: str) -> Scorers:
    """The run's scorers on ``model``, sharing ``memo``: the acting one in ``scoring_precision``
    ("auto" resolved by the scorer, on the model's device), and the critic (the target's forwards:
    in-context scoring, pi_k) in ``critic_precision`` -- the acting scorer itself when the two
    precisions agree, else a second one on the same model."""
    policy = ActionScorer(model, tokenizer, temperature=args.rollout_temperature, batch_size=args.scoring_batch_size,
                          precision=args.scoring_precision, memo=memo)
    critic_precision = (args.critic_precision if args.critic_precision != "auto"
                        else preferred_precision(policy.device))
    critic = policy if critic_precision == policy.precision else ActionScorer(
        model, tokenizer, temperature=args.rollout_temperature, batch_size=args.scoring_batch_size,
        precision=critic_precision, memo=memo)
    return Scorers(policy=policy, critic=critic, icl_scorer=icl_scorer)


def check_evaluation(eval_env: Any, eval_episodes: int) -> None:
    """Refuse an evaluation with no environment to play (offline training without ``eval_env``)
    or no episodes."""
    if eval_env is None:
        raise ValueError("evaluate() needs eval_env= or env= (offline training has no environment to play)")
    if eval_episodes < 1:
        raise ValueError("eval_episodes is 0: nothing to evaluate")


def check_environments(args, env: Any, eval_env: Any, offline: bool) -> dict[str, int | None]:
    """Make every environment given by id once (an unknown id fails here, with close matches)
    and return their own step caps; refuse a GiGPO layout that splits a group across processes
    or environment kinds, and ``expert_start`` offline or on an environment no planner serves."""
    step_caps = {}
    for spec in schedule.env_specs(env) + schedule.env_specs(eval_env):
        if isinstance(spec, str):
            step_caps[spec] = step_cap(spec, **(args.env_kwargs or {}))
    if args.expert_start:
        from ..experts import start_planner

        if offline:
            raise ValueError(f"expert_start={args.expert_start} sets where rollouts start; an offline run plays none: "
                             "set expert_start=0")
        for spec in schedule.env_specs(env):
            start_planner(spec if isinstance(spec, str) else getattr(spec, "env_id", repr(spec)))
    if args.advantage_estimator == "gigpo" and not offline:
        groups, kinds = args.episodes_per_iteration // args.group_size, max(len(schedule.env_specs(env)), 1)
        if groups < args.world_size or groups % (kinds * args.world_size if kinds > 1 else 1):
            raise ValueError(
                f"advantage_estimator='gigpo' plays {groups} groups of group_size={args.group_size} episodes per "
                f"iteration on {args.world_size} process(es) and {kinds} environment kind(s): every process needs "
                f"whole groups{' of every kind' if kinds > 1 else ''}; set episodes_per_iteration to a multiple of "
                f"{args.group_size * args.world_size * kinds}")
    return step_caps


def synced_phases(args, model: Any, tokenizer: Any, reflector: Any, accelerator: Any) -> SyncedPhases:
    """How the run synchronises its phases' forwards (:class:`ricol_trl.synced.SyncedPhases`):
    ``RICOLConfig.synced_forwards``, or with ``None`` on when ``accelerator`` shards the parameters
    (FSDP or DeepSpeed ZeRO-3) or the model's are sharded already
    (:func:`ricol_trl.synced.is_sharded`); never with one process. Synchronised, a reflector that
    generates with the trained model itself (``HFReflector`` on the policy) is refused:
    ``generate`` calls the inner model, around the synchronising hook."""
    kind = accelerator.distributed_type
    sharded_engine = kind == DistributedType.FSDP or (kind == DistributedType.DEEPSPEED and is_deepspeed_zero3_enabled())
    on = args.synced_forwards if args.synced_forwards is not None else sharded_engine or is_sharded(model)
    on = bool(on) and args.world_size > 1
    own = getattr(reflector, "model", None)
    if on and own is not None and (own is model or getattr(model, "get_base_model", lambda: None)() is own):
        raise ValueError("synced_forwards (FSDP/ZeRO-3) cannot cover a reflector that generates with the trained model "
                         "itself (reflector='self' / HFReflector on it): serve the reflector apart (OpenAIReflector) "
                         "or load a second model for it")
    return SyncedPhases(model, getattr(tokenizer, "eos_token_id", None), on)
