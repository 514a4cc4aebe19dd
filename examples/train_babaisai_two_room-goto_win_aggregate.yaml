# ricol-trl train --config examples/train_babaisai_two_room-goto_win_aggregate.yaml
# BabaIsAI two_room-goto_win by plain distillation of the planner's moves, with DAgger's
# aggregation: the two_room-goto_win distillation recipe
# (examples/train_babaisai_two_room-goto_win_distill.yaml, read first through `inherit`: the
# planner reads the true level and names the first move of a shortest plan, `advantage_estimator:
# labels`, 6 iterations of 8 episodes capped at 20 steps) with every update drawing from all
# earlier iterations' labelled rows as well (`aggregate_iterations: -1`; the step count stays that
# of the iteration's own rows), so the update fits where the target lies rather than the last
# iteration's marginal. Evaluation plays to BabaIsAI's own 100-step cap. Figures:
# docs/trainer.md, "two_room-goto_win with aggregation".
inherit: train_babaisai_two_room-goto_win_distill.yaml
aggregate_iterations: -1
output_dir: outputs/train_babaisai_two_room-goto_win_aggregate
