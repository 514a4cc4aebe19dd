# ricol-trl train --config examples/train_babaisai_goto_win_distill.yaml
# BabaIsAI goto_win by plain distillation of the planning expert's moves: the goto_win recipe
# (examples/train_babaisai_goto_win.yaml, read first through `inherit`: the planner reads the true
# level and names the first move of a shortest plan; 8 training episodes an iteration capped at 20
# steps, the observation alone) with `advantage_estimator: labels` (the named move is the target,
# no in-context step) and 6 iterations (at most 960 environment steps). Evaluation plays to
# BabaIsAI's own 100-step cap. Figures: docs/trainer.md, "BabaIsAI".
inherit: train_babaisai_goto_win.yaml
advantage_estimator: labels
num_iterations: 6
output_dir: outputs/train_babaisai_goto_win_distill
