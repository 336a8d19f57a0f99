"""The files of a training run folder: ``config.json``, ``metrics.csv``, ``checkpoint.pt`` and
``policy.pt`` (read with ``torch.load(weights_only=True)``, never unpickling), their format version,
and making, locking and replacing the folder.
"""

from __future__ import annotations

import csv
import json
import math
import os
import warnings
from dataclasses import asdict, fields
from pathlib import Path

import numpy as np
import torch
from torch import nn

from infra.errors import InputError, short_repr
from infra.fileio import FOLDER_MARKER, LOCK_NAME, atomic_path, json_text, write_text_atomic

from .configs import check_hidden
from .env_config import EnvConfig
from .fourier import FourierFeatures
from .networks import greedy_act, mlp

METRICS_COLUMNS = ("episode", "return", "length", "reached", "handovers", "avg_sinr_db", "from_start", "env_steps")

#: Version of the files of a training run (config.json, checkpoint.pt, policy.pt); runs of
#: other versions are refused with the reason instead of being misread. It grows whenever what
#: those files hold changes; format 8 records the map a run and its policy are tied to
#: (``EnvConfig.trained_map``).
RUN_FORMAT = 8

#: Formats of ``policy.pt`` that :func:`load_policy` reads: only those that record the map they
#: were trained on, so that no policy plans on a map it was not made for.
POLICY_FORMATS = (8,)

#: The algorithms whose policies ``policy.pt`` holds (the goal-conditioned planner's is its DDQN).
POLICY_ALGOS = ("ac", "ddqn", "ddqn-goal")
#: Most bytes a ``policy.pt`` and a ``checkpoint.pt`` hold once unpacked (read before ``torch.load``
#: from the zip's own records: a zip bomb is refused unread).
MAX_POLICY_BYTES = 256 * 2 ** 20
MAX_CHECKPOINT_BYTES = 4 * 2 ** 30
#: Files a training run consists of; ``--force`` removes exactly these before starting again.
RUN_FILES = ("config.json", "checkpoint.pt", "metrics.csv", "policy.pt", "evaluation.json", "learning_curve.png")


def config_to_json(config) -> dict:
    return asdict(config)


def config_from_json(cls, data: dict, *, source: str | None = None):
    """Rebuild a (nested) config dataclass from its ``asdict`` form; unknown keys and values of
    the wrong type or range are InputErrors naming ``source`` and the key."""
    if not isinstance(data, dict):
        raise InputError("must be a JSON object", source=source)
    names = {f.name: f for f in fields(cls)}
    unknown = sorted(set(data) - set(names))
    if unknown:
        raise InputError(f"unknown key {unknown[0]!r}", source=source)
    values = dict(data)
    try:
        if "env" in values:
            env = values["env"]
            if not isinstance(env, dict):
                raise InputError("must be an object", key="env")
            env = dict(env)
            env_unknown = sorted(set(env) - {f.name for f in fields(EnvConfig)})
            if env_unknown:
                raise InputError(f"unknown key {env_unknown[0]!r}", key="env")
            for key in ("start", "goal"):
                if env.get(key) is not None:
                    cell = env[key]
                    if not (isinstance(cell, (list, tuple)) and len(cell) in (2, 3)
                            and all(isinstance(v, int) and not isinstance(v, bool) for v in cell)):
                        raise InputError(f"must be two or three integers [ix, iy(, iz)], got {cell!r}",
                                         key=f"env.{key}")
                    env[key] = tuple(cell)
            values["env"] = EnvConfig(**env)
        if "hidden" in values:
            values["hidden"] = check_hidden(values["hidden"])
        return cls(**values)
    except InputError as exc:
        raise InputError(str(exc), source=source) from None
    except TypeError as exc:  # a field of the wrong kind that a constructor could not take
        raise InputError(f"malformed ({exc})", source=source) from None


def run_config_json(algo: str, config) -> dict:
    """What ``config.json`` holds: the algorithm, the run format and every hyperparameter."""
    return {"algo": algo, "run_format": RUN_FORMAT, **config_to_json(config)}


def read_run_config(run: Path, config_classes: dict):
    """(algo, config) of the run folder ``run`` from its ``config.json``."""
    path = Path(run) / "config.json"
    if not path.is_file():
        raise InputError("is not a training run (no config.json)", source=str(run))
    data = _read_json(path)
    if not isinstance(data, dict) or "algo" not in data:
        raise InputError("not a sinroute run config (no 'algo')", source=str(path))
    if type(data.get("run_format")) is not int or data.get("run_format") != RUN_FORMAT:
        raise InputError(f"run format {data.get('run_format')!r}; this sinroute reads runs of format {RUN_FORMAT} "
                         f"(train again into a new folder)", source=str(path))
    algo = data.pop("algo")
    data.pop("run_format")
    if not isinstance(algo, str) or algo not in config_classes:
        raise InputError(f"unknown algo {algo!r}; known: {', '.join(config_classes)}", source=str(path))
    return algo, config_from_json(config_classes[algo], data, source=str(path))


def _read_json(path: Path):
    from infra.fileio import read_bytes

    try:
        return json.loads(read_bytes(path).decode("utf-8"))
    except (UnicodeDecodeError, ValueError) as exc:
        raise InputError(f"not valid JSON ({exc})", source=str(path)) from None
    except RecursionError:
        raise InputError("JSON nested too deeply to be a sinroute run", source=str(path)) from None


def begin_run(run: Path, *, replace: bool = False) -> Path:
    """Make ``run`` ready for a new training: a new or empty folder, or one holding an earlier
    run that ``replace`` allows to remove (its :data:`RUN_FILES` only)."""
    from infra.fileio import prepare_output_dir

    run = prepare_output_dir(run, what="run folder", keep=True)
    existing = [name for name in RUN_FILES if (run / name).exists()]
    if existing and not replace:
        raise InputError(f"holds a training run ({', '.join(existing)}); continue it with --resume {run}, "
                         f"or pass --force to replace it", source=str(run))
    for name in existing:
        (run / name).unlink()
    if existing:
        _remove_learners(run)
    return run


def _remove_learners(run: Path) -> None:
    """Remove the run files of the learners of the run being replaced (``<run>/learners/<k>``),
    and their folders once empty; nothing through a link, nothing sinroute did not write."""
    learners = run / LEARNERS_DIR
    if not learners.is_dir() or learners.is_symlink():
        return
    folders = [f for f in sorted(learners.iterdir()) if f.is_dir() and not f.is_symlink() and f.name.isdigit()]
    for folder in folders:
        for name in (*RUN_FILES, LOCK_NAME, FOLDER_MARKER):
            if (folder / name).is_file():
                (folder / name).unlink()
        if not any(folder.iterdir()):
            folder.rmdir()
    if not any(learners.iterdir()):
        learners.rmdir()


def load_checkpoint(path: Path) -> dict:
    """A run's ``checkpoint.pt``, read with ``weights_only=True``."""
    return safe_torch_load(path, "checkpoint")


def check_like(reference, value, where: str = "") -> None:
    """Refuse (ValueError naming the place) a ``value`` read from a checkpoint that does not have
    the form of ``reference``, the same state of a freshly built agent: the same keys, tensors of
    the same dtype and shape (dense, with data, finite where floating), numbers of the same kind.
    An optimizer's per-parameter state is empty before the first step, so there only its tensors
    are checked (dense, finite)."""
    if isinstance(reference, dict):
        if not isinstance(value, dict):
            raise ValueError(f"{where or 'the checkpoint'} must be an object")
        if set(reference) == {"state", "param_groups"} and isinstance(value.get("state"), dict):
            for key, entry in value["state"].items():
                if not isinstance(entry, dict) or not all(_dense_finite(t) for t in entry.values()):
                    raise ValueError(f"{where}.state[{key!r}] holds something other than dense finite tensors")
            check_like(reference["param_groups"], value.get("param_groups"), f"{where}.param_groups")
            return
        if set(reference) != set(value):
            extra = sorted(map(str, set(value) ^ set(reference)))
            raise ValueError(f"{where or 'the checkpoint'} has other keys than this run's ({extra[0]!r})")
        for key in reference:
            check_like(reference[key], value[key], f"{where}.{key}" if where else str(key))
    elif isinstance(reference, (list, tuple)):
        if not isinstance(value, (list, tuple)) or len(value) != len(reference):
            raise ValueError(f"{where} must be a list of {len(reference)}")
        for k, (a, b) in enumerate(zip(reference, value)):
            check_like(a, b, f"{where}[{k}]")
    elif isinstance(reference, torch.Tensor):
        if not (isinstance(value, torch.Tensor) and value.dtype == reference.dtype and value.shape == reference.shape
                and _dense_finite(value)):
            raise ValueError(f"{where} must be a dense finite {reference.dtype} tensor of shape {tuple(reference.shape)}")
    elif isinstance(reference, bool):
        if not isinstance(value, bool):
            raise ValueError(f"{where} must be true or false")
    elif isinstance(reference, (int, float)):
        if isinstance(value, bool) or not isinstance(value, (int, float)) or (
                isinstance(reference, int) and not isinstance(value, int)) or not math.isfinite(float(value)):
            raise ValueError(f"{where} must be a finite {type(reference).__name__}")
    elif reference is None or isinstance(reference, str):
        if type(value) is not type(reference) and not (reference is None and value is None):
            raise ValueError(f"{where} must be {type(reference).__name__}")


def _dense_finite(value) -> bool:
    return (isinstance(value, torch.Tensor) and value.layout == torch.strided and not value.is_meta
            and (not (value.dtype.is_floating_point or value.dtype.is_complex) or bool(torch.isfinite(value).all()))
            and not value.dtype.is_complex)


def check_counts(value, where: str, high: int) -> None:
    """Refuse an index or count (a number or a tensor) outside 0 .. ``high`` - 1."""
    values = value if isinstance(value, torch.Tensor) else torch.as_tensor(value)
    if values.numel() and (int(values.min()) < 0 or int(values.max()) >= high):
        raise ValueError(f"{where} must lie from 0 to {high - 1}")


def _either(values) -> str:
    """'3', '3 or 4', '3, 4 or 5'."""
    text = [str(v) for v in values]
    return text[0] if len(text) == 1 else f"{', '.join(text[:-1])} or {text[-1]}"


def _check_unpacked_size(path: Path, what: str, limit: int) -> None:
    """Refuse a torch file (a zip archive) whose members would unpack to more than ``limit``
    bytes, from the archive's records, before torch reads it."""
    import zipfile

    if path.stat().st_size > limit:
        raise InputError(f"is {path.stat().st_size / 2 ** 20:.0f} MiB; a sinroute {what} holds at most "
                         f"{limit / 2 ** 20:.0f} MiB", source=str(path))
    try:
        with zipfile.ZipFile(path) as archive:
            total = sum(info.file_size for info in archive.infolist())
    except (zipfile.BadZipFile, OSError, ValueError, EOFError, NotImplementedError, OverflowError):
        return  # not a zip (a legacy torch file, or garbage): torch.load says so below
    if total > limit:
        raise InputError(f"the {what} would unpack to {total / 2 ** 20:.0f} MiB; a sinroute {what} holds at most "
                         f"{limit / 2 ** 20:.0f} MiB", source=str(path))


def safe_torch_load(path: Path, what: str, formats: tuple[int, ...] = (RUN_FORMAT,)) -> dict:
    """``torch.load(path, weights_only=True)``: tensors and plain data only, never code; every
    failure is an InputError naming the file."""
    import pickle

    from infra.fileio import require_file

    require_file(path)
    _check_unpacked_size(path, what, MAX_POLICY_BYTES if what == "policy" else MAX_CHECKPOINT_BYTES)
    try:
        with warnings.catch_warnings():  # torch warns of sparse layouts it reads: refused below, in one line
            warnings.simplefilter("ignore")
            payload = torch.load(path, weights_only=True, map_location="cpu")
    except pickle.UnpicklingError as exc:
        text = " ".join(str(exc).split())
        found = text.split("WeightsUnpickler error:", 1)
        reason = found[1].split(". ")[0].strip() if len(found) == 2 else "an object torch does not load safely"
        raise InputError(f"refused: the {what} holds more than tensors and plain data, and sinroute never runs "
                         f"code from a file ({reason[:200]})", source=str(path)) from None
    except Exception as exc:  # torch.load fails on damaged files with any type it meets
        raise InputError(f"not a readable {what} (truncated or not written by sinroute: "
                         f"{type(exc).__name__})", source=str(path)) from None
    if not isinstance(payload, dict):
        raise InputError(f"not a sinroute {what} (not a dictionary)", source=str(path))
    if type(payload.get("run_format")) is not int or payload.get("run_format") not in formats:
        raise InputError(f"{what} of run format {payload.get('run_format')!r}; this sinroute reads format "
                         f"{_either(formats)} (train again)", source=str(path))
    return payload


class MetricsLog:
    """``metrics.csv``: one row per finished training episode."""

    def __init__(self, path: Path, rows: list[dict] | None = None):
        self.path = path
        self.rows = list(rows or [])

    def add(self, episode: dict) -> None:
        self.rows.append(episode)

    def write(self) -> None:
        with atomic_path(self.path, immediate=True) as tmp:
            with open(tmp, "w", newline="") as handle:
                writer = csv.DictWriter(handle, fieldnames=METRICS_COLUMNS)
                writer.writeheader()
                for row in self.rows:
                    writer.writerow({k: row[k] for k in METRICS_COLUMNS})


def _plain(value):
    """``value`` with numpy scalars as Python numbers and numpy arrays as tensors, which is all
    ``torch.load(weights_only=True)`` reads back besides tensors and plain containers."""
    if isinstance(value, dict):
        return type(value)((k, _plain(v)) for k, v in value.items())
    if isinstance(value, (list, tuple)):
        return type(value)(_plain(v) for v in value)
    if isinstance(value, np.ndarray):
        return torch.from_numpy(value.copy())
    if isinstance(value, np.generic):
        return value.item()
    return value


def save_torch(path: Path, payload: dict) -> None:
    """``payload`` with the run format, written at once (checkpoints must survive a kill)."""
    with atomic_path(path, immediate=True) as tmp:
        torch.save(_plain({"run_format": RUN_FORMAT, **payload}), tmp)


def write_config(run: Path, algo: str, config) -> None:
    write_text_atomic(run / "config.json", json_text(run_config_json(algo, config)) + "\n", immediate=True)


def load_policy(run: str | os.PathLike):
    """(algo, EnvConfig, greedy act function, observation size) of a run folder's ``policy.pt``,
    read with ``weights_only=True``; a malformed or foreign file is an InputError."""
    path = Path(run) / "policy.pt"
    if not Path(run).is_dir():
        raise InputError("no such run folder", source=str(run))
    if not path.is_file():
        raise InputError("no policy.pt: not a finished training run", source=str(run))
    payload = safe_torch_load(path, "policy", POLICY_FORMATS)
    try:
        algo, obs_dim, num_actions = payload["algo"], payload["obs_dim"], payload["num_actions"]
        hidden, fourier, state_dict = payload["hidden"], payload["fourier"], payload["state_dict"]
        if not (isinstance(algo, str) and all(isinstance(v, int) and not isinstance(v, bool) and 0 < v <= 100_000
                                              for v in (obs_dim, num_actions))
                and isinstance(fourier, int) and not isinstance(fourier, bool) and 0 <= fourier <= 64
                and isinstance(state_dict, dict)):
            raise TypeError("fields of the wrong type")
        if algo not in POLICY_ALGOS:
            raise InputError(f"algo {short_repr(algo)} is none of sinroute's ({', '.join(POLICY_ALGOS)})", key="algo")
        env_config = config_from_json(EnvConfig, payload["env"], source=str(path))
        kind = payload.get("network", "mlp")
        if kind == "vin":
            from .vin import ValueIterationNetwork

            gamma = payload.get("gamma")
            if not (isinstance(gamma, float) and 0.0 < gamma < 1.0):
                raise InputError(f"gamma must be a number in (0, 1), got {short_repr(gamma)}", key="gamma")
            network = ValueIterationNetwork(check_hidden(hidden))
        elif kind == "mlp":
            network = mlp(obs_dim, num_actions, check_hidden(hidden), fourier)
        else:
            raise InputError(f"network {short_repr(kind)} is none of sinroute's (mlp, vin)", key="network")
        if not all(isinstance(v, torch.Tensor) and v.layout == torch.strided and not v.is_meta
                   and v.dtype.is_floating_point for v in state_dict.values()):
            raise TypeError("weights that are not dense real tensors with data (sparse, meta, integer, boolean or "
                            "complex)")
        network.load_state_dict(state_dict)
    except InputError as exc:
        raise InputError(str(exc), source=str(path)) from None
    except (KeyError, TypeError, RuntimeError, ValueError, NotImplementedError) as exc:
        raise InputError(f"not a sinroute policy ({type(exc).__name__}: {str(exc)[:160]})", source=str(path)) from None
    if not all(torch.isfinite(v).all() for v in network.state_dict().values()):
        raise InputError("not a usable policy (NaN or infinite weights)", source=str(path))
    network.eval()
    if kind == "vin":
        from .vin import VinPolicy

        return algo, env_config, VinPolicy(network, gamma), int(obs_dim)
    return algo, env_config, greedy_act(network), int(obs_dim)


def save_policy(run: Path, algo: str, config, network: nn.Sequential, obs_dim: int, num_actions: int) -> None:
    """``policy.pt``: the network whose argmax is the greedy action (actor logits or Q-values),
    with what rebuilds it (``config.hidden``, the frequencies of its own Fourier layer: 0 since
    format 4, the env encodes) and the run's EnvConfig; a value-iteration network
    (:mod:`planner.vin`) as ``network: "vin"`` with the discount it plans with."""
    from .vin import ValueIterationNetwork

    extra = {}
    if isinstance(network, ValueIterationNetwork):
        own, extra = 0, {"network": "vin", "gamma": float(config.gamma)}
    else:
        own = network[0].k_pi.numel() if isinstance(network[0], FourierFeatures) else 0
    save_torch(run / "policy.pt", {
        "algo": algo, "env": asdict(config.env), "obs_dim": obs_dim, "num_actions": num_actions,
        "hidden": list(config.hidden), "fourier": int(own), "state_dict": network.state_dict(), **extra,
    })

#: Where a run of several learners keeps each one's own run folder: ``<run>/learners/<k>``.
LEARNERS_DIR = "learners"
