# ricol-trl train --config examples/train_babyai_pick_up_seq_go_to_aggregate.yaml
# BabyAI pick_up_seq_go_to by plain distillation of the trajectory-only reflector's labels, with
# DAgger's aggregation: the distillation recipe (examples/train_babyai_pick_up_seq_go_to_distill.yaml,
# read first through `inherit`: 6 iterations of 8 episodes capped at 40 steps, at most 1,920
# environment steps, `advantage_estimator: labels`) with open's "go forward where the way ahead is
# free" rule (`reflector_unseen: advance`), and every update drawing from all earlier iterations'
# labelled rows as well (`aggregate_iterations: -1`; the step count stays that of the iteration's
# own rows), so the first part's rare "pick up" labels keep being trained on. Evaluation plays to
# the task's own 128-step cap. Figures per training seed: docs/trainer.md, "pick_up_seq_go_to with
# aggregation".
inherit: train_babyai_pick_up_seq_go_to_distill.yaml
reflector_unseen: advance
aggregate_iterations: -1
output_dir: outputs/train_babyai_pick_up_seq_go_to_aggregate
