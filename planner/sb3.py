"""Plan with a policy trained by Stable-Baselines3 on ``sinroute/UavGrid-v0``, without unpickling.

An SB3 model file (``model.save("m.zip")``) is a zip archive. Its ``data`` entry is JSON whose
objects (policy class, spaces, schedules) are cloudpickle blobs, and unpickling a file someone
hands in runs their code; so this module never does. It reads only

* ``data`` as plain JSON, for what SB3 writes there readably beside each blob: the policy class's
  module (which algorithm family), the observation space's ``_shape``, the action space's ``n``,
  and ``policy_kwargs`` when they are plain JSON;
* ``policy.pth``, a state dict, with ``torch.load(weights_only=True)``;

and rebuilds the greedy network from the tensors' names and shapes: DQN's ``q_net.q_net.*``
(ReLU between layers, SB3's default for DQN) or the actor of PPO and A2C
(``mlp_extractor.policy_net.*`` then ``action_net``; Tanh, their default). A model trained
with another activation (``policy_kwargs=dict(activation_fn=...)``, stored only as a pickle) or
with a feature extractor other than the flat MLP is refused with a message, not guessed.

The observation the model saw is inferred from its size: the env's ``observation="xy"``
(2 values, 3 on a layered map) or ``"fourier"`` with k frequencies (2 (1 + 2k) values), as
``UavGridEnv`` builds them; other observation extras are not read from an SB3 file.
"""

from __future__ import annotations

import io
import json
import zipfile
import zlib
from pathlib import Path

import numpy as np
import torch
from torch import nn

from infra.errors import InputError

#: Largest ``data`` and ``policy.pth`` entries read (a 3 x 64 MLP's state dict is about 60 kB).
MAX_DATA_BYTES = 20_000_000
MAX_POLICY_BYTES = 200_000_000
#: Largest weight matrix of one layer read.
MAX_LAYER_WEIGHTS = 10_000_000
FAMILIES = {"stable_baselines3.dqn.policies": "dqn", "stable_baselines3.common.policies": "actor-critic"}


def is_sb3_zip(path: str | Path) -> bool:
    """Whether ``path`` is a file that looks like an SB3 model (a zip with ``data`` and ``policy.pth``)."""
    path = Path(path)
    if not path.is_file() or not zipfile.is_zipfile(path):
        return False
    try:
        with zipfile.ZipFile(path) as archive:
            names = set(archive.namelist())
    except (OSError, ValueError, EOFError, zipfile.BadZipFile, NotImplementedError):
        return True  # a zip archive it is, and a broken one: load_sb3_policy says why
    return {"data", "policy.pth"} <= names


def _entry(archive: zipfile.ZipFile, name: str, limit: int, source: str) -> bytes:
    try:
        info = archive.getinfo(name)
    except KeyError:
        raise InputError(f"no {name!r} entry: not a Stable-Baselines3 model", source=source) from None
    if info.file_size > limit:
        raise InputError(f"the {name!r} entry holds {info.file_size} bytes, more than the {limit} read",
                         source=source)
    try:
        with archive.open(info) as handle:
            data = handle.read(limit + 1)
    except (OSError, ValueError, EOFError, zipfile.BadZipFile, zlib.error, NotImplementedError) as exc:
        raise InputError(f"the {name!r} entry is damaged ({type(exc).__name__}: {str(exc)[:120]})",
                         source=source) from None
    if len(data) > limit:
        raise InputError(f"the {name!r} entry is larger than the {limit} bytes read", source=source)
    return data


def _dense(value) -> bool:
    """Whether ``value`` is a tensor of real numbers with storage: not sparse, not on the meta
    device (shapes without data), not complex or integer."""
    return (isinstance(value, torch.Tensor) and value.layout == torch.strided and not value.is_meta
            and value.device.type == "cpu" and value.dtype.is_floating_point)


def _shape_of(space: dict, key: str, source: str) -> list[int]:
    """The space's shape from its readable ``_shape`` field (a list, or its JSON text)."""
    try:
        shape = space["_shape"]
        shape = json.loads(shape) if isinstance(shape, str) else shape
    except (KeyError, TypeError, ValueError, RecursionError):
        shape = None
    if not (isinstance(shape, list) and all(isinstance(v, int) and not isinstance(v, bool) and 0 < v <= 10 ** 6
                                            for v in shape)):
        raise InputError(f"data: {key} has no readable _shape (a list of positive integers)", source=source)
    return shape


def _linear_stack(state: dict, prefix: str, source: str) -> list[nn.Linear]:
    """The nn.Linear layers ``prefix{i}.weight`` / ``.bias`` in order of i, filled from ``state``."""
    if not all(isinstance(k, str) and len(k) <= 200 for k in state):
        raise InputError("policy.pth: the state dict's keys must be parameter names", source=source)
    digits = {k[len(prefix):].split(".")[0] for k in state if k.startswith(prefix)}
    indices = sorted(int(d) for d in digits if d.isdigit() and len(d) <= 4)  # layer numbers, not 5,000 digits
    layers = []
    for i in indices:
        weight, bias = state.get(f"{prefix}{i}.weight"), state.get(f"{prefix}{i}.bias")
        if not (_dense(weight) and _dense(bias) and weight.ndim == 2 and bias.shape == (weight.shape[0],)
                and weight.numel() <= MAX_LAYER_WEIGHTS):
            raise InputError(f"policy.pth: layer {prefix}{i} is not a linear layer of dense real weights (at most "
                             f"{MAX_LAYER_WEIGHTS:,})", source=source)
        if not (torch.isfinite(weight).all() and torch.isfinite(bias).all()):
            raise InputError(f"policy.pth: layer {prefix}{i} holds NaN or infinite weights", source=source)
        layer = nn.Linear(weight.shape[1], weight.shape[0])
        with torch.no_grad():
            layer.weight.copy_(weight.float())
            layer.bias.copy_(bias.float())
        layers.append(layer)
    return layers


def _chain(layers: list[nn.Linear], activation, head: nn.Linear | None, source: str) -> nn.Sequential:
    modules = []
    for i, layer in enumerate(layers):
        if modules and layer.in_features != layers[i - 1].out_features:
            raise InputError("policy.pth: the layers' sizes do not chain", source=source)
        modules.append(layer)
        if head is not None or i < len(layers) - 1:
            modules.append(activation())
    if head is not None:
        if layers and head.in_features != layers[-1].out_features:
            raise InputError("policy.pth: the action head does not fit the last layer", source=source)
        modules.append(head)
    return nn.Sequential(*modules)


def load_sb3_policy(path: str | Path):
    """(family, observation size, number of actions, greedy ``act(obs, mask=None)``) of an SB3
    model file; anything unreadable is an InputError naming the file."""
    from .networks import masked

    source = str(path)
    from infra.fileio import require_file

    require_file(path)
    try:
        archive = zipfile.ZipFile(path)
    except (OSError, ValueError, EOFError, zipfile.BadZipFile, NotImplementedError) as exc:
        raise InputError(f"not a readable zip archive ({exc})", source=source) from None
    with archive:
        try:
            data = json.loads(_entry(archive, "data", MAX_DATA_BYTES, source).decode("utf-8"))
        except (UnicodeDecodeError, ValueError, RecursionError) as exc:
            raise InputError(f"data: not JSON ({type(exc).__name__})", source=source) from None
        policy_bytes = _entry(archive, "policy.pth", MAX_POLICY_BYTES, source)
    if not isinstance(data, dict):
        raise InputError("data: not a JSON object", source=source)
    policy_class = data.get("policy_class")
    module = policy_class.get("__module__") if isinstance(policy_class, dict) else None
    family = FAMILIES.get(module)
    if family is None:
        raise InputError(f"policy class from {module!r}: only SB3's DQN (stable_baselines3.dqn.policies) and "
                         "PPO/A2C (stable_baselines3.common.policies) MLP policies are read", source=source)
    kwargs = data.get("policy_kwargs", {})
    if not isinstance(kwargs, dict) or ":serialized:" in kwargs or set(kwargs) - {"net_arch"}:
        raise InputError("policy_kwargs beyond net_arch (e.g. activation_fn) are stored only as a pickle, which "
                         "sinroute does not run: train with SB3's default activation", source=source)
    arch = kwargs.get("net_arch")
    if arch is not None and not (isinstance(arch, list) and all(
            isinstance(v, int) and not isinstance(v, bool) and 0 < v <= 100_000 for v in arch) or isinstance(arch, dict)
            and all(isinstance(v, list) and all(isinstance(u, int) and not isinstance(u, bool) and 0 < u <= 100_000
                                                for u in v) for v in arch.values())):
        raise InputError(f"data: policy_kwargs.net_arch must be a list of layer sizes (or pi/vf lists), got "
                         f"{str(arch)[:60]!r}", source=source)
    observation_space, action_space = data.get("observation_space"), data.get("action_space")
    if not (isinstance(observation_space, dict) and isinstance(action_space, dict)):
        raise InputError("data: no observation_space or action_space", source=source)
    obs_shape = _shape_of(observation_space, "observation_space", source)
    num_actions = action_space.get("n")
    if isinstance(num_actions, str) and num_actions.isdigit() and len(num_actions) <= 6:
        num_actions = int(num_actions)  # SB3 writes n as JSON text in some versions
    if isinstance(num_actions, bool) or not isinstance(num_actions, int):
        raise InputError("data: the action space is not Discrete(n) with an integer n", source=source)
    if len(obs_shape) != 1 or not (1 <= obs_shape[0] <= 100_000) or num_actions not in (4, 6):
        raise InputError(f"an observation of shape {obs_shape} and {num_actions} actions: not a UavGrid-v0 policy "
                         "(a flat observation and 4 or 6 moves)", source=source)
    try:
        import warnings

        with warnings.catch_warnings():  # torch warns of sparse layouts it reads: refused below, in one line
            warnings.simplefilter("ignore")
            state = torch.load(io.BytesIO(policy_bytes), weights_only=True, map_location="cpu")
    except Exception as exc:  # noqa: BLE001 - any failure to read the weights is a bad file
        raise InputError(f"policy.pth: not a state dict torch reads with weights_only=True "
                         f"({type(exc).__name__}: {str(exc)[:120]})", source=source) from None
    if not isinstance(state, dict):
        raise InputError("policy.pth: not a state dict", source=source)
    if family == "dqn":
        network = _chain(_linear_stack(state, "q_net.q_net.", source), nn.ReLU, None, source)
    else:
        head = _linear_stack({k.replace("action_net.", "action_net.0."): v for k, v in state.items()
                              if k.startswith("action_net.")}, "action_net.", source)
        if len(head) != 1:
            raise InputError("policy.pth: no action_net (the actor's head)", source=source)
        network = _chain(_linear_stack(state, "mlp_extractor.policy_net.", source), nn.Tanh, head[0], source)
    linear = [m for m in network if isinstance(m, nn.Linear)]
    if not linear or linear[0].in_features != obs_shape[0] or linear[-1].out_features != num_actions:
        raise InputError("policy.pth: the network's sizes do not match the observation and action spaces "
                         "(a custom feature extractor is not read)", source=source)
    network.eval()

    def act(obs, mask=None) -> int:
        with torch.no_grad():
            values = network(torch.as_tensor(np.asarray(obs), dtype=torch.float32))
            return int(torch.argmax(masked(values, mask)).item())

    return family, obs_shape[0], num_actions, act


def observation_options(obs_dim: int, layered: bool) -> dict:
    """The UavGridEnv options whose observation has ``obs_dim`` values: ``xy`` or ``fourier`` with
    the one number of frequencies that fits."""
    base = 3 if layered else 2
    if obs_dim == base:
        return {"observation": "xy"}
    k, rest = divmod(obs_dim // base - 1, 2) if obs_dim % base == 0 else (0, 1)
    if rest == 0 and 1 <= k <= 64:
        return {"observation": "fourier", "fourier_frequencies": int(k)}
    raise InputError(f"an observation of {obs_dim} values fits neither observation='xy' ({base}) nor 'fourier' "
                     f"({base} x (1 + 2k)) on this {'layered ' if layered else ''}map; other observation options "
                     "are not read from an SB3 file", key="--policy")
