# Continual RL's baselines on the two tasks every numeric agent learns at the study's numbers, reaching ->
# pressing (the tool at 0.5 m, then down on the floor: the same joints, conflicting poses), one seed: one
# numeric PPO agent through both by each method (finetune, l2, ewc, packnet) and multitask training (the
# reference), beside each task's single-task agent (the forward-transfer reference), the study's agent
# hypernetwork over those agents and the students distilled from them. 1,000,000 steps per task, 100
# instances, 100 evaluation episodes. About an hour on 2 cores; configs/cl_rl_baselines.yaml is the
# four-task, three-seed sweep.
#
#     vcrl sweep --config configs/cl_rl_two_tasks.yaml
directory: runs/cl_rl_two_tasks
scale: demo
overrides:
  numeric_steps: 1000000
  numeric_envs: 100
  numeric_snapshot_every: 100000
  eval_episodes: 100
tasks: [reaching, pressing]
obs: [numeric]
seeds: 1
methods: [finetune, l2, ewc, packnet, multitask]
hyperfit: [numeric]
distill: [distill, distill-ewc, distill-replay, distill-joint]
resources:
  ppo: {cpus: 1}
  eval: {cpus: 2}
