"""The continual-learning baselines' hyperparameters, each with the paper its default comes from.

Torch-free, so that the command line reads its defaults without importing torch. The mechanisms are in
``vcrl.models.regularisers`` (EWC, SI) and ``vcrl.encode`` (replay's coresets, multitask's batches).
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
