# ricol-trl train --config examples/train_babaisai_two_room-break_stop-goto_win.yaml
# BabaIsAI two_room-break_stop-goto_win (WALL IS STOP intact between two rooms: break the rule, then
# reach the winning object; the planner's plans are 10-11 moves) with the goto_win recipe.
inherit: train_babaisai_goto_win.yaml
env: babaisai/two_room-break_stop-goto_win
output_dir: outputs/train_babaisai_two_room-break_stop-goto_win
