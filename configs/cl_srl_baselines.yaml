# The SRL learners against the field's continual-learning baselines at CPU scale: the study's oracle,
# forgetting model and CSRL beside EWC, SI, replay and multitask training, over one sequence of four
# tasks whose skills conflict two by two (reaching / pressing: the tool at 0.5 m or on the floor;
# pushing out / pulling in: the box along the same ray, in opposite directions), 3 encoder seeds each.
# A numeric PPO agent per task (500,000 steps x 100 instances) records a 4,000-point dataset; every
# learner trains 3 epochs per task on it. vcrl eval writes each learner's probe-error matrix and
# Continual World's metrics (eval/cl_metrics.json, cl_srl_*.csv, cl_srl.png). Its results and timing:
# docs/cl-benchmark.md.
#
#     vcrl sweep --config configs/cl_srl_baselines.yaml
directory: runs/cl_srl_baselines
scale: demo
overrides:
  numeric_steps: 500000
  numeric_envs: 100
  numeric_snapshot_every: 100000
  record_points: 4000
  record_envs: 16
  encode_epochs: 3
  eval_episodes: 100
tasks: [reaching, pressing, pushing_out, pulling_in]
obs: [numeric]
seeds: 1
learners: [oracle, forgetting, csrl, ewc, si, replay, multitask]
encode_seeds: 3
resources:
  ppo: {cpus: 1}
  record: {cpus: 1}
  encode: {cpus: 1}
  eval: {cpus: 2}
