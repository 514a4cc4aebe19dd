# ricol-trl train --config examples/train_babyai_goto_trajectory.yaml
# The README's main job (examples/train_babyai_goto.yaml, read first through `inherit`) with a
# reflector that knows only what an LLM reflector would: BabyAITrajectoryReflector reads the
# mission, each step's observation text, the actions, rewards and the outcome -- never env_state
# (the true grid, pose and targets) nor the planner. It reconstructs the agent's moves by dead
# reckoning, maps what the episode saw, locates the target there (also from later steps: the
# hindsight) and names the action toward it; steps where the target is never seen from then on get
# no feedback. Its phrasing is the expert's "action" style ("'go forward' is the best action
# here."); label accuracy: docs/reflectors.md. Everything not set here is the main job's.
inherit: train_babyai_goto.yaml
reflector: trajectory       # BabyAITrajectoryReflector: the episode's text only
reflector_style: null       # null: the option's default (the trajectory reflector has one phrasing)
reflector_unseen: null      # "hindsight": an out-of-view target's direction from where a later step saw it
                            # ("search": "turn left" wherever the step's own view shows no target)
output_dir: outputs/train_babyai_goto_trajectory
agreement_states: 48        # held-out agreement with this reflector's own labels (states of random episodes on unseen seeds)
