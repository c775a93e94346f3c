# Image-based agents as far as a 2-core CPU machine goes in under an hour (docs/cpu-vision.md:
# its results, 39 min on the 2 cores of the Intel Xeon development machine, 2026-12): one seed of
# every observation type on both tasks, 32,000 steps per image-based agent (16 PPO updates of 8 instances),
# a dataset of 10,000 points asked for per task (11,952 recorded: whole batch-episodes of 16 x 249).
# The numbers are pinned to that run's where the demo scale differs.
#
#     vcrl sweep --config configs/cpu_vision.yaml
directory: runs/cpu_vision
scale: demo
overrides:
  numeric_steps: 350000   # the documented run's (the demo scale has 450,000)
  numeric_snapshot_every: 50000
  record_points: 10000
  record_envs: 16
  encode_epochs: 3
  vision_steps: 32000
  vision_envs: 8
  vision_snapshot_every: 8000
  vision_eval_episodes: 4
  vision_eval_final_only: true
  hyperfit_epochs: 8      # 4 left regenerated agents at the edge of 5 % of their sources
  hyperfit_seeds: 1       # one hypernetwork seed per observation type (each more: a few minutes)
tasks: [reaching, pushing]
obs: [numeric, features, srl, csrl]
seeds: 1
hyperfit: [numeric, features, csrl]
resources:
  ppo: {cpus: 1}
  record: {cpus: 1}
  encode: {cpus: 2}
  eval: {cpus: 2}
  hyperfit: {cpus: 2}
