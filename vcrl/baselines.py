"""The continual-learning baselines' hyperparameters, each with the paper its default comes from.

Torch-free, so that the command line reads its defaults without importing torch. The mechanisms are in
``vcrl.models.regularisers`` (EWC, SI) and ``vcrl.encode`` (replay's coresets, multitask's batches) for the SRL
learners, and in ``vcrl.models.continual_rl`` for one PPO agent through a task sequence.
"""

# online EWC (Kirkpatrick et al. 2017; online form Schwarz et al. 2018, "Progress & Compress"): gamma = 1 keeps
# every task's Fisher at full weight (Kirkpatrick et al.'s sum of one penalty per task); lambda = 10^4 is
# Continual World's EWC coefficient (Wolczyk et al. 2021; the papers search it per benchmark, as the Fisher's
# scale is the loss's)
EWC_LAMBDA, EWC_GAMMA = 1e4, 1.0
FISHER_BATCHES = 64  # mini-batches of the task's training data the Fisher is averaged over (at most one epoch)
# SI (Zenke et al. 2017, "Continual learning through synaptic intelligence"): c = 1 and xi = 1e-3, their values
# on split MNIST, whose per-task heads are like the per-task inverse and reward models here
SI_C, SI_DAMPING = 1.0, 1e-3
# replay: each earlier task's stored training points. Chaudhry et al. 2019 ("On tiny episodic memories in
# continual learning") keep a few per class; here 1 % of the study's 200,000 training points per task (about
# 8 batches of 256, with their same-action partners); a scale with smaller datasets sets its own
# (vcrl.scales.Scale.replay_points)
REPLAY_POINTS = 2000

# --- one PPO agent through a task sequence (vcrl ppo --sequence; mechanisms in vcrl.models.continual_rl) ---------
# Continual World's coefficients (Wolczyk et al. 2021, their paper's experiment scripts): L2 10^5, EWC 10^4, on the
# actor only; its penalty is coef * sum_i w_i (theta_i - theta*_i)^2 (no 1/2)
L2_COEF, EWC_RL_COEF = 1e5, 1e4
FISHER_STATES = 2560  # states the policy's Fisher is averaged over: Continual World's 10 batches of 256
# PackNet (Mallya & Lazebnik 2018) retrains after pruning; Continual World retrains 100k of its 1M steps a task.
# Here the retraining is the last tenth of the task's own steps, so that every method takes the same steps
PACKNET_RETRAIN_FRACTION = 0.1
# behaviour cloning of the earlier tasks' policies (the cloning term of CLEAR, Rolnick et al. 2019, and of ClonEx,
# Wolczyk et al. 2022): coef * the mean KL(old policy || new) over a batch of the kept states, each step. 1 is the
# initial weight of the KL penalty in PPO's own adaptive-KL variant (Schulman et al. 2017), the loss's scale here;
# the batch is PPO's minibatch (thesis Table 4.5: 250)
BC_COEF, BC_BATCH = 1.0, 250
