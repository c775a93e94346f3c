# A continual-learning benchmark at CPU scale: one sequence of four tasks whose skills
# conflict two by two (reaching / pressing: the tool at 0.5 m or on the floor; pushing out /
# pulling in: the box along the same ray, in opposite directions), every stage over it.
# Numeric PPO at the study's setting (1M steps x 100 instances), the three SRL learners on an
# 8,000-point dataset per task, a hypernetwork over the four numeric agents; vcrl eval writes the
# continual-learning matrices and metrics (eval/cl_metrics.json, cl_*.csv, cl_*.png). Its results and
# timing: docs/cl-benchmark.md.
#
#     vcrl sweep --config configs/cl_four_tasks.yaml
directory: runs/cl_four_tasks
scale: demo
overrides:
  numeric_steps: 1000000
  numeric_envs: 100
  numeric_snapshot_every: 100000
  record_points: 8000
  record_envs: 16
  encode_epochs: 3
  hyperfit_epochs: 8
  hyperfit_seeds: 1
  eval_episodes: 100
tasks: [reaching, pressing, pushing_out, pulling_in]
obs: [numeric]
seeds: 1
learners: [oracle, forgetting, csrl]
hyperfit: [numeric]
resources:
  ppo: {cpus: 1}
  record: {cpus: 1}
  encode: {cpus: 2}
  eval: {cpus: 2}
  hyperfit: {cpus: 2}
