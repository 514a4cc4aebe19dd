# ricol-trl train --config examples/train_babyai_putnext_balance.yaml
# BabyAI putnext ("put X next to Y") by plain distillation of the trajectory-only reflector's
# labels, with DAgger's aggregation and class-balanced rows: the putnext distillation recipe
# (examples/train_babyai_putnext_distill.yaml, read first through `inherit`: 6 iterations of 8
# episodes capped at 40 steps, at most 1,920 environment steps, `advantage_estimator: labels`) with
# open's "go forward where the way ahead is free" rule (`reflector_unseen: advance`), every update
# drawing from all earlier iterations' labelled rows as well (`aggregate_iterations: -1`), and each
# row weighed by the rarity of its label (`label_balance: 1`: every action named in the pool weighs
# the same in total), so the mission's last action, "drop", named at about 2 % of the steps, is not
# drowned by "go forward". Evaluation plays to the task's own 128-step cap. Figures:
# docs/trainer.md, "putnext with class-balanced labels".
inherit: train_babyai_putnext_distill.yaml
reflector_unseen: advance
aggregate_iterations: -1
label_balance: 1.0
output_dir: outputs/train_babyai_putnext_balance
