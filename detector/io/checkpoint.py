"""The detector checkpoint: one file with everything inference and training need.

A checkpoint is a ``torch.save`` of a plain dict (tensors, numbers, strings,
lists, tuples, dicts only), loaded with ``weights_only=True`` so that opening
a file never runs code from it::

    format          "mcff-detector"
    format_version  FORMAT_VERSION
    configs         {name: nested dict of a frozen config dataclass}
    models          {name: state_dict}            e.g. "mcff", "proposal_net"
    calibrators     {name: conformal state dict}  e.g. "coordinate", "boxwise", "mondrian"
    training        {epoch, optimizer states, history, rng states, ...}
    meta            {free-form provenance: command, seed, data, package version}

Configs are stored as dicts and rebuilt with :func:`config_from_dict`, which
recurses through nested dataclasses by their type hints and rejects unknown
keys, so a file written by an incompatible version fails with a clear error
instead of building a silently different model. Numpy arrays (the conformal
states) are stored as tensors and come back as arrays.
"""

from __future__ import annotations

import dataclasses
import os
import tempfile
import types
import typing
from collections.abc import Mapping
from importlib import resources
from pathlib import Path
from typing import Any, TypeVar

import numpy as np
import torch

from detector.errors import CheckpointError, ConfigError, MissingCheckpointError
from detector.io.kitti import file_mode

FORMAT = "mcff-detector"
FORMAT_VERSION = 1
DEFAULT_CHECKPOINT = "mcff_default.pt"
"""File name of the shipped checkpoint inside ``detector/checkpoints``."""

T = TypeVar("T")


def default_checkpoint_path() -> Path:
    """Path of the checkpoint shipped inside the installed package."""
    return Path(str(resources.files("detector") / "checkpoints" / DEFAULT_CHECKPOINT))


def resolve_checkpoint(path: str | os.PathLike[str]) -> Path:
    """``"default"`` -> the shipped file; anything else -> that path."""
    return default_checkpoint_path() if str(path) == "default" else Path(path)


def config_to_dict(config: Any) -> dict[str, Any]:
    """A (nested) frozen config dataclass -> plain dict."""
    if not dataclasses.is_dataclass(config) or isinstance(config, type):
        raise TypeError(f"expected a dataclass instance, got {type(config).__name__}")
    return dataclasses.asdict(config)


def _unwrap_optional(hint: Any) -> Any:
    if typing.get_origin(hint) in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(hint) if a is not type(None)]
        if len(args) == 1:
            return args[0]
    return hint


def _to_tuple(value: Any) -> Any:
    if isinstance(value, (list, tuple)):
        return tuple(_to_tuple(v) for v in value)
    return value


def config_from_dict(cls: type[T], data: dict[str, Any], where: str = "") -> T:
    """Rebuild a frozen config dataclass (recursively) from :func:`config_to_dict`."""
    where = where or cls.__name__
    if not isinstance(data, dict):
        raise CheckpointError(f"{where}: expected a dict, got {type(data).__name__}")
    fields = {f.name: f for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
    unknown = set(data) - set(fields)
    if unknown:
        raise CheckpointError(
            f"{where}: unknown fields {sorted(unknown)} (checkpoint from another version?)"
        )
    hints = typing.get_type_hints(cls)
    kwargs: dict[str, Any] = {}
    for name, value in data.items():
        hint = _unwrap_optional(hints[name])
        if dataclasses.is_dataclass(hint) and isinstance(value, dict):
            kwargs[name] = config_from_dict(hint, value, f"{where}.{name}")  # type: ignore[arg-type]
        else:
            # torch.save keeps tuples, but configs written by hand (JSON) use lists.
            kwargs[name] = _to_tuple(value) if typing.get_origin(hint) is tuple else value
    return cls(**kwargs)


def config_with(config: T, overrides: Mapping[str, Any]) -> T:
    """A copy of a (nested) frozen config dataclass with fields replaced by dotted path.

    ``{"model.camera.crop_size_px": 32}`` replaces ``config.model.camera.crop_size_px``;
    a dict value stands for the dotted paths below it (``{"model.camera":
    {"crop_size_px": 32}}`` is the same). Lists become tuples where the field
    is a tuple, ints become floats where it is a float; a value of another type
    is refused. Each touched dataclass is rebuilt once with all its changes, so
    its ``__post_init__`` checks them together. Raises ``ConfigError`` naming the
    field for an unknown name, a path through a non-config, a wrong type, or a
    value the config rejects (:class:`ConfigError`, a ``ValueError``).
    """
    tree: dict[str, Any] = {}
    for path, value in _flatten(overrides).items():
        node = tree
        *parents, leaf = path.split(".")
        for name in parents:
            node = node.setdefault(name, {})
            if not isinstance(node, dict):
                raise ConfigError(f"{path}: a value was also given for a field above it")
        if isinstance(node.get(leaf), dict):
            raise ConfigError(f"{path}: a value was also given for a field below it")
        node[leaf] = value
    return _with_changes(config, tree, type(config).__name__)


def _flatten(overrides: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    """``{"a": {"b": 1}, "a.c": 2}`` -> ``{"a.b": 1, "a.c": 2}``; a path given twice is refused."""
    flat: dict[str, Any] = {}
    for key, value in overrides.items():
        items = (
            _flatten(value, f"{prefix}{key}.")
            if isinstance(value, dict)
            else {f"{prefix}{key}": value}
        )
        for path, leaf in items.items():
            if path in flat:
                raise ConfigError(f"{path}: given twice")
            flat[path] = leaf
    return flat


def _with_changes(config: Any, changes: dict[str, Any], where: str) -> Any:
    names = {f.name for f in dataclasses.fields(config)}
    hints = typing.get_type_hints(type(config))
    kwargs: dict[str, Any] = {}
    for name, value in changes.items():
        field = f"{where}.{name}"
        if name not in names:
            raise ConfigError(f"{where} has no field {name!r} (fields: {', '.join(sorted(names))})")
        current = getattr(config, name)
        if isinstance(value, dict):
            if not dataclasses.is_dataclass(current):
                raise ConfigError(f"{field} is not a config (it holds {current!r})")
            kwargs[name] = _with_changes(current, value, field)
        elif dataclasses.is_dataclass(current):
            raise ConfigError(f"{field} is a config: set its fields, got {value!r}")
        else:
            kwargs[name] = _coerce(value, _unwrap_optional(hints[name]), field)
    try:
        return dataclasses.replace(config, **kwargs)
    except (TypeError, ValueError) as exc:
        raise ConfigError(str(exc)) from None


def _coerce(value: Any, hint: Any, field: str) -> Any:
    """``value`` as the type ``hint`` of ``field`` asks, or ``ValueError``."""
    if typing.get_origin(hint) is typing.Literal:
        if value not in typing.get_args(hint):
            raise ConfigError(f"{field} must be one of {typing.get_args(hint)}, got {value!r}")
        return value
    if typing.get_origin(hint) is tuple:
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{field} must be a list, got {value!r}")
        return _to_tuple(value)
    is_number = isinstance(value, (int, float)) and not isinstance(value, bool)
    checks = {
        bool: isinstance(value, bool),
        int: isinstance(value, int) and not isinstance(value, bool),
        float: is_number,
        str: isinstance(value, str),
    }
    if hint in checks:
        if not checks[hint]:
            raise ConfigError(f"{field} must be of type {hint.__name__}, got {value!r}")
        return float(value) if hint is float else value
    return value


def _arrays_to_tensors(value: Any) -> Any:
    if isinstance(value, np.ndarray):
        return torch.from_numpy(np.ascontiguousarray(value))
    if isinstance(value, dict):
        return {k: _arrays_to_tensors(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return type(value)(_arrays_to_tensors(v) for v in value)
    return value


def _tensors_to_arrays(value: Any) -> Any:
    if isinstance(value, torch.Tensor):
        return value.numpy()
    if isinstance(value, dict):
        return {k: _tensors_to_arrays(v) for k, v in value.items()}
    return value


def save_checkpoint(
    path: str | os.PathLike[str],
    *,
    configs: dict[str, Any],
    models: dict[str, dict[str, torch.Tensor]],
    calibrators: dict[str, dict[str, Any]] | None = None,
    training: dict[str, Any] | None = None,
    meta: dict[str, Any] | None = None,
) -> Path:
    """Write a checkpoint atomically (temporary file, then rename over ``path``).

    ``configs`` values may be config dataclasses or their dicts.
    """
    path = Path(path)
    payload = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "configs": {
            k: config_to_dict(v) if dataclasses.is_dataclass(v) else v for k, v in configs.items()
        },
        "models": models,
        "calibrators": _arrays_to_tensors(calibrators or {}),
        "training": training or {},
        "meta": meta or {},
    }
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    os.close(fd)
    try:
        torch.save(payload, tmp)
        os.chmod(tmp, file_mode())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def load_checkpoint(path: str | os.PathLike[str]) -> dict[str, Any]:
    """Read and check a checkpoint; ``"default"`` reads the shipped one.

    Raises :class:`CheckpointError` naming the file when it is missing, not a
    checkpoint, corrupt, or of another format version. Calibrator states come
    back as numpy arrays.
    """
    resolved = resolve_checkpoint(path)
    if not resolved.is_file():
        hint = (
            " (the package ships no trained default yet: train one with `mcff detector train`)"
            if str(path) == "default"
            else ""
        )
        raise MissingCheckpointError(f"checkpoint {resolved} does not exist{hint}")
    try:
        payload = torch.load(resolved, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises many types for a bad file
        # torch's messages run over several lines: the first says what went wrong.
        first = next((line for line in str(exc).splitlines() if line.strip()), type(exc).__name__)
        raise CheckpointError(
            f"checkpoint {resolved} is corrupt or not a checkpoint: {first.strip()}"
        ) from exc
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        raise CheckpointError(f"{resolved} is not an MCFF detector checkpoint")
    version = payload.get("format_version")
    if version != FORMAT_VERSION:
        raise CheckpointError(
            f"checkpoint {resolved} has format version {version}; this package reads "
            f"version {FORMAT_VERSION}: retrain it with `mcff detector train`"
        )
    _check_finite_weights(payload.get("models", {}), resolved)
    payload["calibrators"] = _tensors_to_arrays(payload.get("calibrators", {}))
    payload["path"] = str(resolved)
    return payload


def _check_finite_weights(models: Any, path: Path) -> None:
    """CheckpointError naming ``path`` and the first tensor with a NaN or an infinity.

    A diverged run saves such weights; caught here, they fail at load time in
    one line instead of as a linear-algebra error deep in the fusion.
    """
    if not isinstance(models, dict):
        raise CheckpointError(f"checkpoint {path}: 'models' is not a dict of state dicts")
    for model, state in models.items():
        if not isinstance(state, Mapping):
            raise CheckpointError(f"checkpoint {path}: models[{model!r}] is not a state dict")
        for name, tensor in state.items():
            if (
                isinstance(tensor, torch.Tensor)
                and tensor.is_floating_point()
                and not bool(torch.isfinite(tensor).all())
            ):
                raise CheckpointError(
                    f"checkpoint {path}: {model}.{name} holds non-finite weights (NaN or inf; "
                    "a diverged training run?)"
                )
