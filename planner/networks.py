"""The agents' networks (a multilayer perceptron with an optional Fourier layer), their optimiser, the
greedy action among the allowed moves, and seeding.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from .fourier import FourierFeatures


def masked(values, mask):
    """``values`` (logits or Q-values, a tensor) where ``mask`` (numpy bool, :func:`planner.env.valid_moves`)
    allows, -1e9 elsewhere
    (a finite number, so that softmax, log-softmax and entropies stay free of NaN)."""
    if mask is None:
        return values
    return torch.where(torch.from_numpy(np.asarray(mask)), values, torch.tensor(-1e9, dtype=values.dtype))


class MLP(nn.Sequential):
    """An ``nn.Sequential`` of [FourierFeatures], (Linear, ReLU) x n, Linear (the state-dict keys
    of the policy files), run as ``head(encode(x))`` with the layers' functions called directly:
    no module call per layer, and an agent whose networks share one encoding computes it once per
    batch (together these were a third of a training step on these tiny networks)."""

    def encode(self, x: torch.Tensor) -> torch.Tensor:
        """The network's input features of ``x`` (its Fourier features, or ``x`` itself)."""
        return self[0](x) if isinstance(self[0], FourierFeatures) else x

    def head(self, features: torch.Tensor) -> torch.Tensor:
        """The network's output from ``encode(x)``."""
        for weight_bias in self._layers():
            features = torch.relu(features) if weight_bias is None else F.linear(features, *weight_bias)
        return features

    def _layers(self) -> tuple:
        """(weight, bias) of each Linear and None for each ReLU, in order: looked up once (the
        parameters stay the same tensors: ``load_state_dict`` copies into them), as a module
        attribute lookup per layer and call was a tenth of a training step."""
        layers = self.__dict__.get("_layer_weights")
        if layers is None:
            layers = tuple((layer.weight, layer.bias) if isinstance(layer, nn.Linear) else None
                           for layer in self if isinstance(layer, (nn.Linear, nn.ReLU)))
            self.__dict__["_layer_weights"] = layers
        return layers

    def _apply(self, fn, *args, **kwargs):  # .to(), .double(), ...: the parameters may be replaced
        self.__dict__.pop("_layer_weights", None)
        return super()._apply(fn, *args, **kwargs)

    def _load_from_state_dict(self, *args, **kwargs):  # every load, also from a parent: assign=True replaces
        self.__dict__.pop("_layer_weights", None)  # the parameters (assigning one directly is not followed)
        return super()._load_from_state_dict(*args, **kwargs)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.head(self.encode(x))


def mlp(in_dim: int, out_dim: int, hidden: tuple[int, ...] = (64, 64, 64), fourier: int = 0) -> MLP:
    """Fully connected network with ReLU between layers (the paper's 3 x 64), optionally on
    :class:`FourierFeatures` of its inputs (``fourier`` frequencies; 0 = the raw inputs)."""
    layers, width = [], in_dim
    if fourier:
        layers.append(FourierFeatures(fourier))
        width = in_dim * (1 + 2 * fourier)
    for size in hidden:
        layers += [nn.Linear(width, size), nn.ReLU()]
        width = size
    layers.append(nn.Linear(width, out_dim))
    return MLP(*layers)


class FusedAdam:
    """``torch.optim.Adam(params, lr, fused=True)`` with a lean ``step`` and ``zero_grad``.

    Once the state exists (after the first step, done by torch's own ``step``), a step calls
    the same fused kernel on the same tensors as torch's Adam does (``torch._foreach_add_`` on
    the step counts, then ``torch._fused_adam_``): the same bits (tests/test_learning.py), without
    the Python around it (parameter grouping, profiler records, hooks), about 0.3 ms per step, a
    tenth to a fifth of a training step on these tiny networks. ``state_dict`` and
    ``load_state_dict`` are torch's, so checkpoints are unchanged; the state is looked up at every
    step, so a loaded state is used at once.
    """

    def __init__(self, params, lr: float):
        self.adam = torch.optim.Adam(params, lr=lr, fused=True)

    def zero_grad(self) -> None:
        for p in self.adam.param_groups[0]["params"]:
            p.grad = None

    def step(self) -> None:
        # the group is read at every step: load_state_dict replaces torch's group dictionaries
        (group,), state = self.adam.param_groups, self.adam.state
        params = group["params"]
        states = [state.get(p) for p in params]
        if not all(states) or any(p.grad is None for p in params):
            self.adam.step()  # the first step creates the state
            return
        beta1, beta2 = group["betas"]
        steps = [s["step"] for s in states]
        with torch.no_grad():
            torch._foreach_add_(steps, 1)
            torch._fused_adam_(params, [p.grad for p in params], [s["exp_avg"] for s in states],
                               [s["exp_avg_sq"] for s in states], [], steps, amsgrad=False, lr=group["lr"],
                               beta1=beta1, beta2=beta2, weight_decay=group["weight_decay"], eps=group["eps"],
                               maximize=False, grad_scale=None, found_inf=None)

    def state_dict(self) -> dict:
        return self.adam.state_dict()

    def load_state_dict(self, state: dict) -> None:
        self.adam.load_state_dict(state)


def seed_everything(seed: int) -> np.random.Generator:
    """Seed torch and return the numpy generator of a run; single-threaded for determinism
    (and speed: the networks are tiny)."""
    torch.manual_seed(seed)
    torch.set_num_threads(1)
    return np.random.default_rng(seed)


def greedy_act(network: nn.Module):
    """``act(obs, mask=None) -> action``: the argmax of ``network`` (actor logits or Q-values)
    among the moves ``mask`` allows (all when None)."""

    def act(obs, mask=None) -> int:
        with torch.no_grad():
            return int(torch.argmax(masked(network(torch.as_tensor(obs, dtype=torch.float32)), mask)).item())

    return act
