# ricol-trl train --config examples/train_babyai_pick_up_seq_go_to.yaml
# BabyAI pick_up_seq_go_to with the README main job's recipe (examples/train_babyai_goto.yaml, read first through
# `inherit`): the privileged expert reflector, 3 iterations of 8 training episodes capped at 20
# steps; evaluation plays to pick_up_seq_go_to's own 128-step cap. With this budget the greedy policy stays at
# 0 % (one seed; docs/trainer.md, "What learns"): the row this file reproduces.
inherit: train_babyai_goto.yaml
env: babyai/pick_up_seq_go_to
output_dir: outputs/train_babyai_pick_up_seq_go_to
