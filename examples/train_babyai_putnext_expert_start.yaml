# ricol-trl train --config examples/train_babyai_putnext_expert_start.yaml
# BabyAI putnext with a reverse curriculum of start states: the class-balanced putnext recipe
# (examples/train_babyai_putnext_balance.yaml, read first through `inherit`: plain distillation of
# the trajectory-only reflector's labels, aggregation, `label_balance: 1`, 6 iterations of 8
# episodes capped at 40 policy steps) with every training episode starting part-way along the
# planner's shortest solution (`expert_start: 1.0`: k steps of it, k uniform over the whole
# solution), so the states that teach where to drop -- the object carried beside its target, which
# the policy seldom reaches by itself -- are visited from the first iteration. The start states
# are privileged (the planner reads the true state); the labels stay the trajectory reflector's,
# from the episode's text. Evaluation starts from the reset state and plays to the task's own
# 128-step cap. Figures: docs/trainer.md, "putnext from the planner's start states".
inherit: train_babyai_putnext_balance.yaml
expert_start: 1.0
output_dir: outputs/train_babyai_putnext_expert_start
