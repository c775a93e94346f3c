"""The ground-truth probe: latent -> the 32 numeric state entries (thesis 5.2, Figure 5.2).

Trained alongside each encoder on *detached* latents, so it reads the representation
without shaping it; one probe per task, task 1's frozen once task 1 ends. Its absolute
error per entry on each task's validation data, over the whole task sequence, is the
forgetting figure.

The probe standardises each latent (a layer norm without parameters) before its MLP. SRL
latents are large and their scale is arbitrary (the variability prior pushes states apart),
and a probe fed them raw needs far more steps than it gets beside a short SRL run: at the
demo's scale its errors were 2-13 on entries in [-1, 1], worse than predicting the mean
state. Standardised, it reads what the latent encodes, not its scale.
"""

from __future__ import annotations

import torch
from torch import nn

from vcrl.models.srl import LATENT, LEAKY_SLOPE
from vcrl.state_layout import STATE_DIM


class Probe(nn.Module):
    """(batch, 128) latents -> (batch, 32) predicted normalised numeric states."""

    def __init__(self, hidden: int = 256):
        super().__init__()
        self.norm = nn.LayerNorm(LATENT, elementwise_affine=False)  # no parameters: the state dict is the MLP's
        self.net = nn.Sequential(nn.Linear(LATENT, hidden), nn.LeakyReLU(LEAKY_SLOPE), nn.Linear(hidden, STATE_DIM))

    def forward(self, latent: torch.Tensor) -> torch.Tensor:
        return self.net(self.norm(latent))


def per_entry_error(probe: Probe, latent: torch.Tensor, state: torch.Tensor) -> torch.Tensor:
    """(32,) mean absolute error of each numeric entry."""
    with torch.no_grad():
        return torch.mean(torch.abs(probe(latent) - state), dim=0)
