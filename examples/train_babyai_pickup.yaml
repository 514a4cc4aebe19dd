# ricol-trl train --config examples/train_babyai_pickup.yaml
# BabyAI pickup with the trajectory-only reflector (examples/train_babyai_goto_trajectory.yaml, read
# first through `inherit`, and through it the README main job's recipe) and "turn left" wherever a
# step's own view shows no object of the mission; 6 iterations of 8 training episodes capped at 20
# steps (at most 960 environment steps); evaluation plays to pickup's own 64-step cap.
# Figures per training seed: docs/trainer.md, "What learns".
inherit: train_babyai_goto_trajectory.yaml
env: babyai/pickup
reflector_unseen: search
num_iterations: 6
output_dir: outputs/train_babyai_pickup
