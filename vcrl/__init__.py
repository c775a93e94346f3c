"""vcrl: vision-based continual reinforcement learning on a simulated KUKA LBR iiwa."""

__version__ = "0.2.0"
