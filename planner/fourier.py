"""The Fourier encoding of observations: the values, then for each value v sin(k pi v) and cos(k pi v), k = 1..n.

One implementation for everything that encodes: the env's ``observation="fourier"``
(:meth:`planner.env.UavGridEnv.encode`), hence the agents' training inputs, and the networks
that keep it as their first layer (the goal-conditioned policy, policies of run format 3). It
runs in torch's float32, so that every one of them gets the same bits: a network trained on
the env's encoding sees exactly what a network with this layer in front computed before.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn


class FourierFeatures(nn.Module):
    """[sin(k pi x), cos(k pi x)] for k = 1..num_frequencies of every input, plus the inputs.

    A fixed encoding of the normalised coordinates: plain MLPs on (x, y) fit smooth functions
    first (spectral bias) and blur the sharp value changes a grid has near the goal. The agents'
    runs get it from the env (``observation="fourier"``, :meth:`planner.env.UavGridEnv.encode`,
    tested equal); as a network layer it remains for the goal-conditioned policy, whose goal
    features are composed per copy, and for the policies of format 3.
    """

    def __init__(self, num_frequencies: int):
        super().__init__()
        self.register_buffer("k_pi", torch.pi * torch.arange(1, num_frequencies + 1, dtype=torch.float32))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        angles = x[..., :, None] * self.k_pi  # [..., in_dim, num_frequencies]
        features = torch.cat([torch.sin(angles), torch.cos(angles)], dim=-1).flatten(-2)
        return torch.cat([x, features], dim=-1)


def fourier_encode(values: np.ndarray, layer: FourierFeatures) -> np.ndarray:
    """``layer``'s encoding of ``values`` (..., d) float32, as a float32 array (..., d (1 + 2 n));
    row by row or all at once, the same bits."""
    with torch.no_grad():
        return layer(torch.from_numpy(np.ascontiguousarray(values, dtype=np.float32))).numpy()
