# Image-based agents as far as a 2-core CPU machine goes in about an hour and a half
# (README "Image-based agents on the CPU"): one seed of every input type on both tasks,
# 24,000 steps per image-based agent (24x the demo scale), a 10,000-point dataset per task.
#
#     vcrl sweep --config configs/cpu_vision.yaml
directory: runs/cpu_vision
scale: demo
overrides:
  record_points: 10000
  record_envs: 16
  encode_epochs: 3
  vision_steps: 24000
  vision_envs: 8
  vision_snapshot_every: 6000
  vision_eval_episodes: 4
  vision_eval_final_only: true
  hyperfit_seeds: 1       # one hypernetwork seed per input, as in the README results (the demo's 2: ~5 min more, estimated)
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
