# ricol-trl train --config examples/train_babyai_pick_up_seq_go_to_distill.yaml
# BabyAI pick_up_seq_go_to ("pick up X, then go to Y") by plain distillation of the trajectory-only
# reflector's labels: open's distillation recipe (examples/train_babyai_open_distill.yaml, read
# first through `inherit`: pickup's recipe -- BabyAITrajectoryReflector, 6 iterations of 8 episodes
# -- with a 40-step training cap, at most 1,920 environment steps, and `advantage_estimator:
# labels`), but with pickup's "turn left" wherever a step's own view shows nothing of the current
# subgoal (`reflector_unseen: search`), the rule its figures were measured with (open's "advance"
# measured no better here over two seeds). Evaluation plays to the task's own 128-step cap.
# Figures per training seed: docs/trainer.md, "pick_up_seq_go_to and putnext by distillation".
inherit: train_babyai_open_distill.yaml
env: babyai/pick_up_seq_go_to
reflector_unseen: search
output_dir: outputs/train_babyai_pick_up_seq_go_to_distill
