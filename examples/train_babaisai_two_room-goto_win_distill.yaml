# ricol-trl train --config examples/train_babaisai_two_room-goto_win_distill.yaml
# BabaIsAI two_room-goto_win (a wall splits the level in two rooms, WALL IS STOP starts broken and
# the winning object lies in the agent's room, so the planner's plans are about 3 moves, as in
# goto_win, but the observation lists the wall and the rules of both rooms) by plain distillation of the
# planner's moves: goto_win's distillation recipe (examples/train_babaisai_goto_win_distill.yaml,
# read first through `inherit`: the planner reads the true level and names the first move of a
# shortest plan, `advantage_estimator: labels`, 6 iterations of 8 episodes capped at 20 steps).
# Evaluation plays to BabaIsAI's own 100-step cap. Figures: docs/trainer.md, "BabaIsAI".
inherit: train_babaisai_goto_win_distill.yaml
env: babaisai/two_room-goto_win
output_dir: outputs/train_babaisai_two_room-goto_win_distill
