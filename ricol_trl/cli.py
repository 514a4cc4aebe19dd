"""The ``ricol-trl`` command line.

``ricol-trl train`` runs :class:`~ricol_trl.trainer.RICOLTrainer`: every field of
:class:`~ricol_trl.trainer.RICOLConfig` (and of ``transformers.TrainingArguments``) is a flag, plus
the script options of :class:`TrainScriptArguments` (model, environments, reflector, LoRA). A YAML
file given with ``--config`` holds the same keys; flags on the command line win, as with
``trl grpo --config`` (``inherit: other.yaml`` in the file reads that one first, so a recipe holds
only what it changes). It evaluates (greedy) before and after training, prints both success rates
and saves the adapter, the trajectories and the learning curve under ``output_dir``.

    ricol-trl train --config examples/train_babyai_goto.yaml
    ricol-trl train --model tiny --env babyai/goto --output_dir outputs/smoke --num_iterations 1

``ricol-trl eval`` plays episodes with a model (the offline default SmolLM2-135M-Instruct unless
told otherwise), prints the success rate, mean return and length, and saves the trajectory
dataset and a summary under ``--output-dir``. Every flag can also come from a YAML file given
with ``--config`` (keys are the flag names with underscores); flags on the command line win.

    ricol-trl eval --env babyai/goto --episodes 10
    ricol-trl eval --config examples/eval_babyai_goto.yaml --episodes 4
    ricol-trl eval --adapter outputs/train_babyai_goto --history-window 0 --seed 100000 --episodes 20

``--adapter`` puts a trained adapter (``save_model``'s folder or a Hub id) on the ``--model`` it
was trained from; the success rate is printed with its 95 % Wilson interval.

Both commands check what the flags can get wrong -- the environment ids, the reflector, a
``--model`` / ``--adapter`` written as a local path where no folder is, the output folder --
before any weights load, and stop at the first mistake with one line naming it.

``ricol-trl view`` writes one self-contained HTML page of a run's trajectories (an episode list,
the learning curves, every step's state picture, pi and pi', feedback and advantages) and prints
its size; ``--serve`` then serves it on 127.0.0.1 (docs/viewer.md).

    ricol-trl view outputs/smoke -o smoke.html
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

from .prompts import DEFAULT_HISTORY_WINDOW, check_history_window

__all__ = ["main", "build_parser", "train_parser", "TrainScriptArguments", "TRAIN_REFLECTORS", "expert_reflector",
           "load_adapter", "check_adapter"]


def _add_eval_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", help="YAML file with any of these options (flags override it)")
    parser.add_argument("--env", default="babyai/goto", help="environment id, or several separated by commas")
    parser.add_argument("--model", default="default", help="'default' (SmolLM2-135M-Instruct, offline), 'tiny', a folder or a Hub id")
    parser.add_argument("--adapter", default=None, metavar="PATH_OR_ID",
                        help="a trained PEFT adapter on top of --model: a run's output_dir (adapter_config.json) or a Hub id")
    parser.add_argument("--policy", default="scoring", choices=["scoring", "generation", "random"],
                        help="scoring: action-set scoring (default); generation: free text parsed to an action")
    parser.add_argument("--episodes", type=int, default=10, help="episodes to play (default 10)")
    parser.add_argument("--num-envs", type=int, default=10, help="environments played side by side (default 10)")
    parser.add_argument("--seed", type=int, default=0, help="episode i is reset with seed + i (default 0)")
    parser.add_argument("--history-window", type=int, default=DEFAULT_HISTORY_WINDOW,
                        help=f"past (observation, action) pairs in the prompt (default {DEFAULT_HISTORY_WINDOW}, as "
                             "RICOLConfig; give the training run's)")
    parser.add_argument("--temperature", type=float, default=1.0, help="sampling temperature (default 1.0)")
    parser.add_argument("--sample", action="store_true", help="sample actions instead of acting greedily")
    parser.add_argument("--loop-escape", action="store_true",
                        help="greedy, but at an observation already seen in the episode take the most likely action "
                             "taken least often there (RolloutSettings.loop_escape)")
    parser.add_argument("--precision", default="auto", choices=["auto", "fp32", "bf16"],
                        help="scoring precision (default auto: bf16 where the hardware runs it natively, else fp32; "
                             "$RICOL_TRL_PRECISION forces what auto means)")
    parser.add_argument("--batch-size", type=int, default=16, help="states per forward pass (default 16)")
    parser.add_argument("--max-episode-steps", type=int, default=None, help="optional cap on episode length")
    parser.add_argument("--output-dir", default="outputs/eval", help="where trajectories and summary.json go")
    parser.add_argument("--no-progress", action="store_true", help="hide the progress bar")


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of ``ricol-trl`` (``train`` has its own, see :func:`train_parser`)."""
    parser = argparse.ArgumentParser(prog="ricol-trl", description="RICOL for LLM agents on Hugging Face TRL")
    commands = parser.add_subparsers(dest="command", required=True)
    _add_eval_arguments(commands.add_parser("eval", help="evaluate a policy on text environments"))
    commands.add_parser("train", help="train with RICOL (ricol-trl train --help lists the options)", add_help=False)
    _add_view_arguments(commands.add_parser("view", help="write one self-contained HTML page of a run's trajectories"))
    return parser


def _add_view_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("path", help="a run's output_dir, an iteration's rows folder, a trajectory dataset or a Hub id")
    parser.add_argument("-o", "--output", default="ricol_view.html", help="the HTML file to write (default ricol_view.html)")
    parser.add_argument("--picture-budget", type=float, default=16.0,
                        help="MB of state pictures to embed at most (default 16; 0: none)")
    parser.add_argument("--tokenizer", default=None,
                        help="tokenizer folder or Hub id for the action tokens (default: the run's own; 'default': "
                             "SmolLM2's; 'none': indices)")
    parser.add_argument("--serve", action="store_true", help="then serve the page on 127.0.0.1 until Ctrl-C")
    parser.add_argument("--port", type=int, default=8000, help="port of --serve (default 8000; 0: any free port)")


#: The arguments of each argparse subcommand (``train`` has its own parser, :func:`train_parser`).
_COMMAND_ARGUMENTS = {"eval": _add_eval_arguments, "view": _add_view_arguments}


def run_view(args: argparse.Namespace) -> int:
    """Write the viewer page (:func:`ricol_trl.viewer.build_viewer`), print its size; serve it with
    ``--serve``. A path it cannot show is one line on stderr and exit status 2."""
    from .viewer import ViewerInputError, build_viewer, serve

    try:
        report = build_viewer(args.path, args.output, picture_budget_mb=args.picture_budget, tokenizer=args.tokenizer)
    except ViewerInputError as error:
        print(f"ricol-trl view: {error}", file=sys.stderr)
        return 2
    print(report.describe())
    if args.serve:
        serve(report.path, port=args.port, ready=lambda url: print(f"serving {report.path} at {url} (Ctrl-C stops)", flush=True))
    return 0


@dataclass
class TrainScriptArguments:
    """Options of ``ricol-trl train`` beside :class:`~ricol_trl.trainer.RICOLConfig`'s fields."""

    model: str = field(default="default", metadata={"help": "'default' (SmolLM2-135M-Instruct, offline), 'tiny', a folder or a Hub id."})
    env: str = field(default="babyai/goto", metadata={"help": "Environment id, or several separated by commas."})
    reflector: str = field(default="expert", metadata={"help": "'expert' (the scripted hindsight expert of the environment family, "
                                                                "on the true state), 'trajectory' (BabyAI only: scripted feedback from "
                                                                "the episode's text alone, as an LLM reflector would read it), "
                                                                "'self' (HFReflector with the policy model), 'openai' (OpenAIReflector) or 'none'."})
    reflector_style: str | None = field(default=None, metadata={"help": "Phrasing of reflector='expert' (BabyAI, key-door: "
                                                                        "'brief', 'action' or 'recommend'; default: the reflector's)."})
    reflector_unseen: str | None = field(default=None, metadata={"help": "BabyAI expert and trajectory reflectors: what they recommend "
                                                                         "while the mission's object is out of view (expert: 'plan' or 'search'; "
                                                                         "trajectory: 'hindsight', 'search' or 'advance'; default: the reflector's)."})
    reflector_model: str | None = field(default=None, metadata={"help": "Model name for reflector='openai'."})
    reflector_base_url: str | None = field(default=None, metadata={"help": "Endpoint for reflector='openai' (API key from OPENAI_API_KEY)."})
    reflector_prompt: str = field(default="default", metadata={"help": "LLM reflectors ('openai', 'self'): 'default' (one request per "
                                                                     "step, free-text feedback) or 'hindsight' (one request per episode "
                                                                     "naming each step's best action: HINDSIGHT_TEMPLATE, docs/reflectors.md)."})
    feedback_accuracy: float | None = field(default=None, metadata={"help": "Wrap the reflector in NoisyReflector(accuracy) (section 6.6)."})
    train_dataset: str | None = field(default=None, metadata={"help": "Offline mode: a trajectory dataset folder or Hub id."})
    lora_r: int = field(default=16, metadata={"help": "LoRA rank (0: train the whole model)."})
    lora_alpha: int = field(default=32, metadata={"help": "LoRA alpha."})
    lora_target_modules: str = field(default="all-linear", metadata={"help": "LoRA target modules ('all-linear' or comma-separated names)."})
    evaluate_before: bool = field(default=True, metadata={"help": "Evaluate (greedy) before training."})
    evaluate_after: bool = field(default=True, metadata={"help": "Evaluate (greedy) after training."})


def expert_reflector(env_id: str, style: str | None = None, unseen: str | None = None):
    """The scripted hindsight expert of an environment family (``babyai/*``, ``keydoor*``,
    ``babaisai/*``), in the phrasing ``style`` and (BabyAI) with the out-of-view rule ``unseen``
    when given: :func:`ricol_trl.reflectors.make_reflector` ``("expert", ...)``."""
    from .reflectors import make_reflector

    return make_reflector("expert", env_id, style=style, unseen=unseen)


def _prompt_options(prompt: str) -> dict:
    """The LLM reflector keywords of ``--reflector_prompt``."""
    if prompt == "default":
        return {}
    if prompt == "hindsight":
        from .reflectors import HINDSIGHT_TEMPLATE

        return {"prompt_template": HINDSIGHT_TEMPLATE, "mode": "per_episode"}
    raise SystemExit(f"ricol-trl train: --reflector_prompt must be 'default' or 'hindsight', got {prompt!r}")


def train_parser():
    """The ``ricol-trl train`` parser: :class:`TrainScriptArguments` plus every
    :class:`~ricol_trl.trainer.RICOLConfig` field, as ``transformers.HfArgumentParser`` flags."""
    from transformers import HfArgumentParser

    from .trainer import RICOLConfig

    return HfArgumentParser((TrainScriptArguments, RICOLConfig), prog="ricol-trl train")


def _read_config(path: str, known: set[str], command: str, _chain: tuple[Path, ...] = ()) -> dict:
    """The options of a ``--config`` YAML file (a mapping of option names to values); exits with a
    one-line message for a file that is not a mapping or names an option ``known`` lacks.

    ``inherit: other.yaml`` (a path relative to the file's folder) reads that file first and lets this
    one override its options, so a recipe that differs from another in a few keys holds only those."""
    import yaml

    path = Path(path)
    chain = (*_chain, path.resolve())
    if not path.is_file():
        named_by = f" (inherited by {_chain[-1]})" if _chain else ""
        raise SystemExit(f"ricol-trl {command}: no config file {path}{named_by}")
    with open(path) as handle:
        values = yaml.safe_load(handle) or {}
    if not isinstance(values, dict):
        raise SystemExit(f"ricol-trl {command}: {path} must hold a mapping of option names to values")
    inherited = {}
    if "inherit" in values:
        base = values.pop("inherit")
        if not isinstance(base, str) or not base:
            raise SystemExit(f"ricol-trl {command}: 'inherit' in {path} must name one YAML file, got {base!r}")
        base_path = path.parent / base
        if base_path.resolve() in chain:
            raise SystemExit(f"ricol-trl {command}: {path} inherits from itself through {base_path}")
        inherited = _read_config(str(base_path), known, command, chain)
    unknown = sorted(k for k in values if k.replace("-", "_") not in known)
    if unknown:
        raise SystemExit(f"ricol-trl {command}: unknown option(s) in {path}: {', '.join(unknown)}")
    return {**inherited, **{k.replace("-", "_"): v for k, v in values.items()}}


def _option_names(parser) -> set[str]:
    """Every option name of ``ricol-trl train``: the fields of the parser's dataclasses."""
    return {f.name for dataclass_type in parser.dataclass_types for f in dataclasses.fields(dataclass_type)}


def train_config_values(path: str | os.PathLike) -> dict:
    """The options a ``ricol-trl train --config`` file sets, with ``inherit`` resolved (a value of
    ``null`` leaves the option at its default); exits with one line for an unknown option."""
    return _read_config(str(path), _option_names(train_parser()), "train")


def _yaml_to_argv(path: str, known: set[str]) -> list[str]:
    values = _read_config(path, known, "train")
    argv = []
    for key, value in values.items():
        if value is None:
            continue
        flag = "--" + key.replace("-", "_")
        if isinstance(value, (list, tuple)):
            argv += [flag, *map(str, value)]
        elif isinstance(value, dict):
            argv += [flag, json.dumps(value)]
        else:
            argv += [flag, str(value)]
    return argv


def _rate_with_interval(rate: float, episodes: int) -> str:
    """``"65.0% (95 % interval 43.3%-81.9%)"``: a success rate with its Wilson interval."""
    from .trajectories import success_interval

    low, high = success_interval(rate, episodes)
    return f"{rate:.1%} (95 % interval {low:.1%}-{high:.1%})"


def _evaluation_line(when: str, metrics: dict, prefix: str, config) -> str:
    """One printed line of an evaluation: greedy success with its 95 % interval, and the held-out
    expert agreement when measured."""
    rate, n = metrics[f"{prefix}_success_rate"], int(metrics[f"{prefix}_episodes"])
    cap = (f", at most {config.eval_max_episode_steps} steps" if config.eval_max_episode_steps
           else ", to the environment's own step cap")
    line = f"{when}: greedy success {_rate_with_interval(rate, n)} on {n} held-out episodes{cap}"
    if f"{prefix}_agreement_argmax" in metrics:
        line += (f"; expert agreement on {int(metrics[f'{prefix}_agreement_states'])} held-out states: argmax "
                 f"{metrics[f'{prefix}_agreement_argmax']:.1%}, P(optimal) {metrics[f'{prefix}_agreement_p_optimal']:.2f}")
    return line


def _train_argv(parser, argv: Sequence[str]) -> list[str]:
    """``ricol-trl train``'s flags with a ``--config`` YAML file expanded in front of the others."""
    argv = list(argv)
    if "--config" in argv:
        at = argv.index("--config")
        if at + 1 >= len(argv):
            raise SystemExit("ricol-trl train: --config needs a file")
        argv = _yaml_to_argv(argv[at + 1], _option_names(parser)) + argv[:at] + argv[at + 2 :]
    return argv


def _log_level(argv: Sequence[str]) -> str | None:
    """The last ``--log_level`` of ``argv`` (``--log_level X`` or ``--log_level=X``)."""
    level = None
    for i, arg in enumerate(argv):
        if arg == "--log_level" and i + 1 < len(argv):
            level = argv[i + 1]
        elif arg.startswith("--log_level="):
            level = arg.split("=", 1)[1]
    return level


def train_command(argv: Sequence[str]) -> int:
    """``ricol-trl train``: :func:`run_train`, with a fault it cannot survive reported as one
    line on stderr and exit status 1 (the full traceback only under ``--log_level debug``)."""
    debug = _log_level(_train_argv(train_parser(), argv)) == "debug"
    try:
        run_train(argv)
    except Exception as error:  # noqa: BLE001 -- reported, not hidden: the status is 1
        if debug:
            raise
        message = (str(error).strip().splitlines() or [""])[0][:500]
        print(f"ricol-trl train: {type(error).__name__}: {message}\n"
              "(the full traceback: rerun with --log_level debug)", file=sys.stderr)
        return 1
    finally:
        _end_process_group()
    return 0


def _end_process_group() -> None:
    """Destroy the process group ``accelerate launch`` started, before the interpreter exits: left
    to the interpreter's teardown, its threads can end the process with SIGABRT ("terminate called
    without an active exception") after the run has finished."""
    import torch.distributed as dist

    if dist.is_available() and dist.is_initialized():
        dist.destroy_process_group()


#: the values of ``--reflector``
TRAIN_REFLECTORS = ("expert", "trajectory", "self", "openai", "none")
#: what a ``--model`` / ``--adapter`` written as a missing path should be instead
_MODEL_FIX = "give a model folder that exists, a Hub id ('name' or 'namespace/name'), 'default' or 'tiny'"
_ADAPTER_FIX = "give the output_dir of a ricol-trl train run (or a checkpoint-N folder) or a Hub id of a saved adapter"


def _check_path_flag(command: str, flag: str, value: str | None, fix: str) -> None:
    """Exit with one line naming ``flag`` when its value is written as a local path where no
    folder is (:func:`ricol_trl.models.model_path_problem`): a mistyped folder then fails before
    any weights load, not in the Hub client's "Repo id must be in the form ..."."""
    from .models import model_path_problem

    problem = model_path_problem(value) if value else None
    if problem is not None:
        raise SystemExit(f"ricol-trl {command}: {flag} {value}: {problem}; {fix}")


def _train_reflector(script: TrainScriptArguments, config, envs: list[str]):
    """The reflector the flags name, built before the model loads (an unknown name, an option it
    does not take or an environment it cannot read fails here), or ``None``: the estimator reads
    no reflector, ``--reflector none``, no environment, or ``self`` (:class:`HFReflector` on the
    policy model, which :func:`run_train` builds once the model is loaded)."""
    from .advantages import REFLECTED_ESTIMATORS

    if script.reflector not in TRAIN_REFLECTORS:
        raise SystemExit(f"ricol-trl train: --reflector must be expert, trajectory, self, openai or none, got {script.reflector!r}")
    prompt_options = _prompt_options(script.reflector_prompt)
    if config.advantage_estimator not in REFLECTED_ESTIMATORS or script.reflector in ("none", "self") or not envs:
        return None
    if script.reflector == "openai":
        from .reflectors import OpenAIReflector

        if not script.reflector_model:
            raise SystemExit("ricol-trl train: --reflector openai needs --reflector_model")
        reflector = OpenAIReflector(script.reflector_model, base_url=script.reflector_base_url, **prompt_options)
    else:
        from .reflectors import make_reflector

        reflector = make_reflector(script.reflector, envs[0], style=script.reflector_style, unseen=script.reflector_unseen)
        # the expert serves the first environment's family (as ever); the trajectory reflector
        # must read every environment, or the others' steps would silently get no feedback
        if script.reflector == "trajectory":
            for env_id in envs[1:]:
                make_reflector("trajectory", env_id)   # raises for an environment it cannot read
    if script.feedback_accuracy is not None:
        from .reflectors import NoisyReflector

        reflector = NoisyReflector(reflector, accuracy=script.feedback_accuracy, seed=config.seed)
    return reflector


def _check_train_before_loading(script: TrainScriptArguments, config, envs: list[str], peft_config):
    """``(reflector, train_dataset)``: everything the flags can get wrong, checked before the
    weights load (minutes for a large model), in this order: every environment id (made once,
    with ``env_kwargs``: an unknown id names its close matches), the reflector
    (:func:`_train_reflector`), the offline dataset and the feedback the estimator needs,
    ``--model`` written as a local path where no folder is, the options that need adapters, and
    last ``output_dir`` (writable), the only check that creates something. The trainer checks
    the same again, on what it is given."""
    from .trainer import inputs, storage

    inputs.check_environments(config, envs, None, offline=bool(script.train_dataset))
    reflector = _train_reflector(script, config, envs)
    train_dataset = None
    if script.train_dataset:
        from .trajectories import load_trajectories

        train_dataset = load_trajectories(script.train_dataset)
    # --reflector self is built on the model once it is loaded: here it counts as given
    self_reflects = reflector is None and script.reflector == "self" and config.advantage_estimator == "ricl"
    inputs.check_data(config, envs or None, "self" if self_reflects else reflector, train_dataset)
    _check_path_flag("train", "--model", script.model, _MODEL_FIX)
    inputs.check_adapters(config, adapters=peft_config is not None)
    storage.check_writable(config.output_dir)
    return reflector, train_dataset


def _lora_config(script: TrainScriptArguments):
    """The ``LoraConfig`` of the ``--lora_*`` flags, or ``None`` for ``--lora_r 0`` (the whole model trains)."""
    if script.lora_r <= 0:
        return None
    from peft import LoraConfig

    targets = script.lora_target_modules
    return LoraConfig(r=script.lora_r, lora_alpha=script.lora_alpha, lora_dropout=0.0,
                      target_modules=targets if targets == "all-linear" else targets.split(","), task_type="CAUSAL_LM")


def run_train(argv: Sequence[str]) -> dict:
    """Parse ``ricol-trl train`` options (YAML, then flags), check them all before the model loads
    (:func:`_check_train_before_loading`), train, evaluate; return the figures."""
    parser = train_parser()
    script, config = parser.parse_args_into_dataclasses(args=_train_argv(parser, argv))
    from .models import DEFAULT_MODEL_NAME, load_model
    from .trainer import RICOLTrainer

    envs = [e.strip() for e in script.env.split(",") if e.strip()]
    peft_config = _lora_config(script)
    reflector, train_dataset = _check_train_before_loading(script, config, envs, peft_config)
    model, tokenizer = load_model(None if script.model == "default" else script.model)
    if script.reflector == "self" and reflector is None and config.advantage_estimator == "ricl":
        from .reflectors import HFReflector

        reflector = HFReflector(model, tokenizer, **_prompt_options(script.reflector_prompt))
    trainer = RICOLTrainer(model, args=config, env=envs[0] if len(envs) == 1 else envs or None, reflector=reflector,
                           train_dataset=train_dataset, processing_class=tokenizer, peft_config=peft_config)
    trainer.model_id = DEFAULT_MODEL_NAME if script.model == "default" else script.model
    figures: dict = {"output_dir": config.output_dir,   # "auto" resolved: the precisions this run used
                     "precision": {"acting": trainer.scorer.precision, "critic": trainer.critic_scorer.precision,
                                   "update": "bf16" if config.bf16 else "fp16" if config.fp16 else "fp32"}}
    started = time.perf_counter()
    if script.evaluate_before and config.eval_episodes:
        figures["before"] = trainer.evaluate(metric_key_prefix="eval_before")
        print(_evaluation_line("before training", figures["before"], "eval_before", config))
    trainer.train(resume_from_checkpoint=config.resume_from_checkpoint)
    trainer.save_model(config.output_dir)
    if script.evaluate_after and config.eval_episodes:
        figures["after"] = trainer.evaluate(metric_key_prefix="eval_after")
        print(_evaluation_line("after training ", figures["after"], "eval_after", config))
    figures["iterations"] = trainer.iteration_records()
    if config.learning_curve and trainer.is_world_process_zero():
        trainer.plot_learning_curve()   # again, now with the evaluation after training
    figures["seconds"] = round(time.perf_counter() - started, 1)
    if trainer.is_world_process_zero():
        trainer.create_model_card()
        with open(os.path.join(config.output_dir, "summary.json"), "w") as handle:
            json.dump(figures, handle, indent=2)
        print(f"adapter, trajectories, learning_curve.png and summary.json saved to {config.output_dir}")
    return figures


def _apply_config(parser: argparse.ArgumentParser, argv: Sequence[str]) -> argparse.Namespace:
    """Parse ``argv``; with ``--config``, parse it again with the file's options as the defaults (flags
    given on the command line override them)."""
    args = parser.parse_args(argv)
    if not getattr(args, "config", None):
        return args
    values = _read_config(args.config, set(vars(args)) - {"command"}, args.command)
    command = argparse.ArgumentParser(prog=f"ricol-trl {args.command}")
    _COMMAND_ARGUMENTS[args.command](command)
    command.set_defaults(**values)
    result = command.parse_args(list(argv)[1:])
    result.command = args.command
    return result


def load_adapter(model, tokenizer, adapter: str):
    """``(PeftModel, tokenizer)``: the trained adapter ``adapter`` (a folder written by
    ``save_model``, or a Hub id) on ``model``, for inference. A folder that holds a tokenizer (as
    ``save_model`` writes it) gives that tokenizer, else ``tokenizer`` is kept. A folder without
    ``adapter_config.json``, or a path where no folder is, is refused with a message saying what
    to give (:func:`check_adapter`)."""
    from peft import PeftModel

    check_adapter(adapter)
    model = PeftModel.from_pretrained(model, adapter)
    model.eval()
    if os.path.isfile(os.path.join(adapter, "tokenizer_config.json")):
        from transformers import AutoTokenizer

        tokenizer = AutoTokenizer.from_pretrained(adapter)
    return model, tokenizer


def check_adapter(adapter: str) -> None:
    """Exit with one line when ``--adapter`` cannot be an adapter, seen without loading anything:
    written as a local path where no folder is, or a folder without ``adapter_config.json``."""
    _check_path_flag("eval", "--adapter", adapter, _ADAPTER_FIX)
    if os.path.isdir(adapter) and not os.path.isfile(os.path.join(adapter, "adapter_config.json")):
        raise SystemExit(f"ricol-trl eval: {adapter} holds no adapter_config.json; {_ADAPTER_FIX}")


def _check_eval_before_loading(args: argparse.Namespace, envs: list[str]) -> None:
    """``ricol-trl eval``'s flags checked before any weights load, each failing in one line:
    every environment id (made once: an unknown id names its close matches), ``--history-window``
    (:func:`~ricol_trl.prompts.check_history_window`), ``--model`` written as a local path where no
    folder is, ``--adapter`` (:func:`check_adapter`), and last ``--output-dir`` (writable; created
    when missing)."""
    from .envs import make_env
    from .trainer.storage import check_writable

    if not envs:
        raise SystemExit("ricol-trl eval: --env names no environment; give an id such as babyai/goto")
    for env_id in envs:
        try:
            made = make_env(env_id)
        except ValueError as error:
            raise SystemExit(f"ricol-trl eval: {error}") from None
        if hasattr(made, "close"):
            made.close()
    try:
        check_history_window(args.history_window)
    except ValueError as error:
        raise SystemExit(f"ricol-trl eval: --history-window: {error}") from None
    if args.loop_escape and (args.sample or args.policy != "scoring"):
        raise SystemExit("ricol-trl eval: --loop-escape re-ranks a greedy scoring policy's actions; drop --sample "
                         "and use --policy scoring (the default)")
    if args.policy != "random":
        _check_path_flag("eval", "--model", args.model, _MODEL_FIX)
        if args.adapter:
            check_adapter(args.adapter)
    try:
        check_writable(args.output_dir, "--output-dir", "the trajectories and summary.json could not be saved")
    except PermissionError as error:
        raise SystemExit(f"ricol-trl eval: {error}") from None


def _trained_seeds(run_dir: str) -> set[int]:
    """The reset seeds of the training episodes saved under a run's ``output_dir`` (empty when it
    holds no trajectories)."""
    import glob

    import datasets

    seeds: set[int] = set()
    for rows in glob.glob(os.path.join(run_dir, "trajectories", "iteration-*", "rows")):
        data = datasets.load_from_disk(rows)
        if "seed" in data.column_names:
            seeds.update(int(s) for s in data.unique("seed") if s is not None)
    return seeds


def run_eval(args: argparse.Namespace) -> dict:
    """Play the episodes ``args`` describe (the flags checked first, before the model loads:
    :func:`_check_eval_before_loading`); save and return the summary."""
    import torch

    from .models import load_model
    from .prompts import WindowedPrompter
    from .rollout import GenerationPolicy, RandomPolicy, RolloutSettings, ScoringPolicy, collect_rollouts
    from .trajectories import success_interval, summarize

    envs = [e.strip() for e in str(args.env).split(",") if e.strip()]
    _check_eval_before_loading(args, envs)
    prompter = WindowedPrompter(args.history_window)
    started = time.perf_counter()
    if args.policy == "random":
        policy = RandomPolicy(seed=args.seed)
        model_name = "random"
    else:
        model, tokenizer = load_model(None if args.model == "default" else args.model)
        model_name = getattr(model.config, "name_or_path", args.model) or args.model
        if args.adapter:
            model, tokenizer = load_adapter(model, tokenizer, args.adapter)
        if args.policy == "generation":
            policy = GenerationPolicy(model, tokenizer, temperature=args.temperature, seed=args.seed)
        else:
            policy = ScoringPolicy(   # precision "auto" is resolved by the scorer, on the model's device
                model, tokenizer, temperature=args.temperature, seed=args.seed,
                precision=args.precision, batch_size=args.batch_size,
            )
    loaded = time.perf_counter()
    # stop_on_repeat: a greedy cycle ends as it would at the step cap, only sooner
    settings = RolloutSettings(greedy=not args.sample, stop_on_repeat=not args.sample,
                               loop_escape=args.loop_escape,
                               max_episode_steps=args.max_episode_steps, progress=not args.no_progress)
    dataset = collect_rollouts(policy, envs, num_episodes=args.episodes, num_envs=args.num_envs, seed=args.seed,
                               prompter=prompter, settings=settings)
    finished = time.perf_counter()
    summary = summarize(dataset)
    summary.update(
        model=model_name,
        adapter=args.adapter,
        seeds=[args.seed, args.seed + args.episodes - 1],
        success_interval=list(success_interval(summary["success_rate"], summary["episodes"])),
        envs=envs,
        policy=args.policy,
        precision=policy.scorer.precision if isinstance(policy, ScoringPolicy) else None,   # "auto" resolved
        greedy=not args.sample,
        loop_escape=args.loop_escape,
        steps=len(dataset),
        load_seconds=round(loaded - started, 2),
        rollout_seconds=round(finished - loaded, 2),
        env_steps_per_second=round(len(dataset) / max(finished - loaded, 1e-9), 3),
        torch_threads=torch.get_num_threads(),
    )
    os.makedirs(args.output_dir, exist_ok=True)
    dataset.save_to_disk(os.path.join(args.output_dir, "trajectories"))
    with open(os.path.join(args.output_dir, "summary.json"), "w") as handle:
        json.dump(summary, handle, indent=2)
    return summary


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``ricol-trl`` command."""
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] == ["train"]:
        return train_command(argv[1:])
    parser = build_parser()
    args = _apply_config(parser, argv)
    if args.command == "view":
        return run_view(args)
    if args.command == "eval":
        if args.episodes < 1 or args.num_envs < 1:
            parser.error("--episodes and --num-envs must be >= 1")
        if args.adapter and args.policy == "random":
            parser.error("--adapter needs a model policy (--policy scoring or generation), not --policy random")
        summary = run_eval(args)
        first, last = summary["seeds"]
        print(
            f"{', '.join(summary['envs'])}: {summary['episodes']} episodes (seeds {first}-{last}), "
            f"success rate {_rate_with_interval(summary['success_rate'], summary['episodes'])}, "
            f"mean return {summary['mean_return']:.3f}, "
            f"mean length {summary['mean_length']:.1f}, invalid actions {summary['invalid_action_rate']:.1%} "
            f"({summary['policy']}{', greedy' if summary['greedy'] else ', sampled'}; "
            f"{summary['env_steps_per_second']:.2f} env steps/s)"
        )
        if args.adapter and os.path.isdir(args.adapter):
            trained = _trained_seeds(args.adapter) & set(range(first, last + 1))
            if trained:
                print(f"warning: {len(trained)} of these {last - first + 1} seeds were training episodes of "
                      f"{args.adapter}: give --seed 100000 (the trainer's eval_seed) for held-out episodes")
            elif os.path.isdir(os.path.join(args.adapter, "trajectories")):
                print(f"none of these seeds was a training episode of {args.adapter}")
        print(f"trajectories and summary saved to {args.output_dir}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
