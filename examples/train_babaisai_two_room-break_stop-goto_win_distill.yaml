# ricol-trl train --config examples/train_babaisai_two_room-break_stop-goto_win_distill.yaml
# BabaIsAI two_room-break_stop-goto_win (WALL IS STOP intact between two rooms: break the rule, then
# reach the winning object; the planner's plans are 10-11 moves) by plain distillation of the
# planner's moves: goto_win's distillation recipe (examples/train_babaisai_goto_win_distill.yaml,
# read first through `inherit`). Figures: docs/trainer.md, "BabaIsAI".
inherit: train_babaisai_goto_win_distill.yaml
env: babaisai/two_room-break_stop-goto_win
output_dir: outputs/train_babaisai_two_room-break_stop-goto_win_distill
