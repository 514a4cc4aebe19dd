# ricol-trl train --config examples/train_babaisai_goto_win.yaml
# BabaIsAI goto_win with the README main job's recipe (examples/train_babyai_goto.yaml, read first
# through `inherit`): the planning expert's hindsight feedback (it reads the true level and names
# the first move of a shortest plan; one phrasing), 3 iterations of 8 training episodes capped at 20
# steps, the observation alone; evaluation plays to BabaIsAI's own step cap.
inherit: train_babyai_goto.yaml
env: babaisai/goto_win
reflector_style: null       # the BabaIsAI reflector has one phrasing
reflector_unseen: null      # BabyAI only: the whole level is always in view here
output_dir: outputs/train_babaisai_goto_win
