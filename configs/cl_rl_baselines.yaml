# Continual RL against the field's baselines, in Continual World's setting: one numeric PPO agent learns
# reaching -> pressing -> pushing out -> pulling in in turn, the task's position as a one-hot input, by each
# method (finetune, l2, ewc, packnet, bc) and by multitask training on all four at once (the reference), 3 seeds
# each; beside them each task's single-task agent (the forward-transfer reference), the study's agent
# hypernetwork over those agents and, in that setting, a student distilled from them task after task plainly,
# with EWC, with replay and on every task at once. Every number is the study's: 1,000,000 steps per task, 100 instances, a
# snapshot every 100,000 steps, 100 evaluation episodes. vcrl eval writes each method's matrices and
# Continual World's metrics (eval/cl_sequence.md, cl_sequence_*.csv, cl_sequence_curves.png). Numeric agents
# on both cores take hours; the sweep checkpoints and resumes (run the same command again).
#
#     vcrl sweep --config configs/cl_rl_baselines.yaml
directory: runs/cl_rl_baselines
scale: demo
overrides:
  numeric_steps: 1000000
  numeric_envs: 100
  numeric_snapshot_every: 100000
  eval_episodes: 100
tasks: [reaching, pressing, pushing_out, pulling_in]
obs: [numeric]
seeds: 3
methods: [finetune, l2, ewc, packnet, bc, multitask]
method_options: {bc: {coef: 0.1}}  # the coefficient search's choice (docs/cl-benchmark.md); the others at their defaults
hyperfit: [numeric]
distill: [distill, distill-ewc, distill-replay, distill-joint]
resources:
  ppo: {cpus: 1}
  eval: {cpus: 2}
