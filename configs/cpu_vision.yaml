# Image-based agents as far as a 2-core CPU machine goes in about an hour
# (README "Results so far: image-based agents at CPU scale"): one seed of every input type on
# both tasks, 32,000 steps per image-based agent (16 PPO updates of 8 instances; 24,000 before
# the OpenVINO backbone, in the same time), a 10,000-point dataset per task.
#
#     vcrl sweep --config configs/cpu_vision.yaml
directory: runs/cpu_vision
scale: demo
overrides:
  numeric_steps: 350000   # the demo scale's when docs/cpu-vision.md's run was made (it has 450,000 now)
  numeric_snapshot_every: 50000
  record_points: 10000
  record_envs: 16
  encode_epochs: 3
  vision_steps: 32000
  vision_envs: 8
  vision_snapshot_every: 8000
  vision_eval_episodes: 4
  vision_eval_final_only: true
  hyperfit_epochs: 8      # the demo's 4 leave the regenerated agents at the edge of 5 % of their sources
  hyperfit_seeds: 1       # one hypernetwork seed per input (the demo's 2: a few minutes more)
tasks: [reaching, pushing]
inputs: [numeric, features, srl, csrl]
seeds: 1
hyperfit: [numeric, features, csrl]
resources:
  ppo: {cpus: 1}
  record: {cpus: 1}
  encode: {cpus: 2}
  eval: {cpus: 2}
  hyperfit: {cpus: 2}
