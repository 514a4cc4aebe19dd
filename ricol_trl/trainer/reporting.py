"""What a RICOL run reports: the learning-curve plot and the model card, and the upload of its
folder to the Hub.

The plot and the card are built from values the trainer hands over (the saved iteration records,
the greedy evaluations, the Trainer's log history), so they can be rebuilt from a finished run's
folder.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

from .storage import HUB_IGNORE_PATTERNS

__all__ = ["PAPER_TITLE", "PAPER_ARXIV_ID", "CITATION", "plot_learning_curve", "model_card", "write_model_card",
           "evaluation_lines", "env_name", "upload_run"]

PAPER_TITLE = "Retrospective In-Context Learning for Temporal Credit Assignment with Large Language Models"
PAPER_ARXIV_ID = "2602.17497"
CITATION = """@inproceedings{chen2025ricol,
  title         = {Retrospective In-Context Learning for Temporal Credit Assignment with Large Language Models},
  author        = {Chen, Wen-Tse and Chen, Jiayu and Tajwar, Fahim and Zhu, Hao and Duan, Xintong and
                   Salakhutdinov, Ruslan and Schneider, Jeff},
  booktitle     = {Advances in Neural Information Processing Systems (NeurIPS)},
  year          = {2025},
  eprint        = {2602.17497},
  archivePrefix = {arXiv}
}"""


def plot_learning_curve(records: list[dict], evaluations: list[tuple[int, float]], iteration_end_steps: list[int],
                        path: str | os.PathLike, title: str) -> Path:
    """Success rate of the training rollouts (one point per iteration record) and of the greedy
    evaluations ``(global_step, success_rate)`` against environment steps, saved as a PNG. An
    evaluation at step s is placed at the environment steps of the iterations whose update had
    ended by then (``iteration_end_steps``: the global step at which each one ended)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    steps, total = [], 0.0
    for record in records:
        total += record.get("env_steps", 0.0)
        steps.append(total)
    path = Path(path)
    fig, ax = plt.subplots(figsize=(5, 3.2), dpi=120)
    ax.plot(steps, [r["success_rate"] for r in records], marker="o", label="training rollouts (sampled)")
    finished = [0.0] + steps
    evals = [(finished[sum(1 for end in iteration_end_steps if end <= step)], v) for step, v in evaluations]
    if evals:
        ax.plot([x for x, _ in evals], [v for _, v in evals], marker="s", linestyle="--", label="evaluation (greedy)")
    ax.set_xlabel("environment steps")
    ax.set_ylabel("success rate")
    ax.set_ylim(-0.02, 1.02)
    ax.set_title(title)
    ax.legend(fontsize=7)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)
    return path


def evaluation_lines(log_history: list[dict]) -> list[str]:
    """One model-card line per evaluation kind logged (``eval``, ``eval_before``,
    ``eval_after``, ...): its latest greedy success with the 95 % Wilson interval."""
    from ..trajectories import success_interval

    latest: dict[str, dict] = {}
    for entry in log_history:
        for key in entry:
            if key.endswith("_success_rate") and key.startswith("eval") and f"{key[:-13]}_episodes" in entry:
                latest[key[: -len("_success_rate")]] = entry
    lines = []
    for prefix in sorted(latest):
        entry = latest[prefix]
        rate, n = float(entry[f"{prefix}_success_rate"]), int(entry[f"{prefix}_episodes"])
        low, high = success_interval(rate, n)
        when = {"eval_before": "before training", "eval_after": "after training"}.get(prefix, f"at step {entry.get('step', '?')}")
        line = f"- {when}: success {rate:.1%} (95 % interval {low:.1%}-{high:.1%}) on {n} episodes"
        if f"{prefix}_agreement_argmax" in entry:
            line += f"; expert agreement (argmax) {float(entry[f'{prefix}_agreement_argmax']):.1%}"
        lines.append(line)
    return lines


def model_card(*, name: str, library: str, base_model: str | None, tags: list[str], env_name: str,
               records: list[dict], num_iterations: int, episodes_per_iteration: int, estimator: str,
               loss_type: str, alpha: float, beta: float, reflector: str, evaluations: list[str],
               eval_seed: int, learning_curve: bool) -> str:
    """The model card (``README.md``) of a trained adapter: front matter with the tags and base
    model, what was trained and how, the last iteration's figures, the held-out ``evaluations``
    (:func:`evaluation_lines`), the learning curve when plotted, and the paper's citation."""
    last = records[-1] if records else {}
    lines = ["---", f"library_name: {library}"]
    if base_model:
        lines.append(f"base_model: {base_model}")
    lines += ["tags:"] + [f"- {t}" for t in tags] + ["---", "",
              f"# {name}", "",
              f"An agent for **{env_name}** trained from `{base_model or 'a custom model'}` with "
              f"RICOL (the `ricol-trl` library, on TRL), the method of "
              f"*{PAPER_TITLE}* (Chen et al., NeurIPS 2025, [arXiv:{PAPER_ARXIV_ID}](https://arxiv.org/abs/{PAPER_ARXIV_ID})): a reflector writes hindsight feedback for every "
              "step, the log-ratio of the policy with and without that feedback in its prompt is the advantage, "
              "and an advantage-weighted update distils the improvement into the weights.", "",
              "## Training", "",
              f"- iterations: {len(records)} of {num_iterations}, {episodes_per_iteration} episodes each",
              f"- advantage estimator: `{estimator}`, loss: `{loss_type}`, alpha = {alpha}, beta = {beta}",
              f"- reflector: `{reflector}`"]
    if last:
        lines.append(f"- last iteration: success rate {last.get('success_rate', 0):.1%}, "
                     f"mean return {last.get('mean_return', 0):.3f}, mean length {last.get('mean_length', 0):.1f}")
    if evaluations:
        lines += ["", "## Evaluation", "", f"Greedy play on held-out episodes (reset seeds from {eval_seed}, "
                  "never a training seed), to the environment's own step cap unless `eval_max_episode_steps` says "
                  "otherwise:", ""] + evaluations
    if learning_curve:
        lines += ["", "## Learning curve", "", "![learning curve](learning_curve.png)"]
    lines += ["", "## Citation", "", "```bibtex", CITATION, "```", ""]
    return "\n".join(lines)


def write_model_card(args, *, name: str | None, tags: str | list[str] | None, own_tags: list[str], peft: bool,
                     base_model: str | None, env, reflector, records: list[dict], log_history: list[dict]) -> Path:
    """Write the :func:`model_card` of a run configured by ``args`` to ``args.output_dir/README.md``
    and return its path: named ``name`` (default: the folder's name), tagged with ``own_tags``,
    ``tags`` and, for adapters (``peft``), ``lora`` and ``peft``; the figures of the saved
    iteration ``records``, the evaluations of the Trainer's ``log_history``
    (:func:`evaluation_lines`), and the learning curve when ``learning_curve.png`` is there."""
    tags = [tags] if isinstance(tags, str) else list(tags or [])
    tags = sorted(set(own_tags + tags + (["lora", "peft"] if peft else [])))
    card = model_card(
        name=name or Path(args.output_dir).name, library="peft" if peft else "transformers",
        base_model=base_model, tags=tags, env_name=env_name(env), records=records,
        num_iterations=args.num_iterations, episodes_per_iteration=args.episodes_per_iteration,
        estimator=args.advantage_estimator, loss_type=args.loss_type, alpha=args.alpha, beta=args.beta,
        reflector=type(reflector).__name__ if reflector is not None else "none",
        evaluations=evaluation_lines(log_history), eval_seed=args.eval_seed,
        learning_curve=(Path(args.output_dir) / "learning_curve.png").exists())
    os.makedirs(args.output_dir, exist_ok=True)
    path = Path(args.output_dir, "README.md")
    path.write_text(card)
    return path


def env_name(env) -> str:
    """A run's environments as text: ids as given, factories by name; "offline trajectories"
    without any."""
    env = env if env is not None else "offline trajectories"
    if isinstance(env, (list, tuple)):
        return ", ".join(e if isinstance(e, str) else getattr(e, "__name__", type(e).__name__) for e in env)
    return env if isinstance(env, str) else getattr(env, "__name__", type(env).__name__)


def upload_run(output_dir: str | os.PathLike, repo_id: str, *, commit_message: str | None, token: str | None,
               blocking: bool, revision: str | None, pending: Any = None) -> Any:
    """Upload ``output_dir`` to the Hub repository ``repo_id`` (``huggingface_hub.upload_folder``)
    without :data:`~ricol_trl.trainer.storage.HUB_IGNORE_PATTERNS`, once the ``pending`` push (a
    checkpoint's, when not done) has finished; in the background unless ``blocking``. Returns what
    ``upload_folder`` returns."""
    from huggingface_hub import upload_folder

    if pending is not None and not pending.is_done():
        pending.wait_until_done()
    return upload_folder(repo_id=repo_id, folder_path=output_dir, commit_message=commit_message, token=token,
                         run_as_future=not blocking, revision=revision, ignore_patterns=HUB_IGNORE_PATTERNS)
