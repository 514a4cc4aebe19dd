# ricol-trl train --config examples/train_babyai_open_distill.yaml
# BabyAI open by plain distillation of the trajectory-only reflector's labels: pickup's recipe
# (examples/train_babyai_pickup.yaml, read first through `inherit`: BabyAITrajectoryReflector,
# 6 iterations of 8 episodes) with the "advance" rule where a step's own view shows nothing of the
# current subgoal (for a locked door, its key until the key is carried): "go forward" where the
# cell ahead is free, "turn left" where it is blocked; a 40-step training cap (at most 1,920
# environment steps) and `advantage_estimator: labels` (the update trains toward the named action,
# no in-context critic); evaluation plays to open's own 128-step cap. `--reflector_unseen search`
# ("turn left" at every such step, pickup's rule) reproduces the earlier rows.
# Figures per training seed, beside RICOL's: docs/trainer.md, "open with both levers".
inherit: train_babyai_pickup.yaml
env: babyai/open
reflector_unseen: advance
advantage_estimator: labels
max_episode_steps: 40
output_dir: outputs/train_babyai_open_distill
