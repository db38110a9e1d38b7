"""Policy checkpoints: a directory holding ``weights.pt`` + ``config.json``.

``weights.pt`` is a plain ``state_dict`` (tensors only) written with ``torch.save`` and read with
``torch.load(weights_only=True)``: loading a checkpoint never unpickles arbitrary objects.
(safetensors would do as well; it is not a dependency.) ``config.json`` says everything needed
to rebuild and to trust the model::

    {"format": "crdagger-policy", "format_version": 1,
     "kind": "diffusion",                      # which model class (see register_model_kind)
     "model_config": {...},                    # the model's config dataclass
     "task": "gear-insert",
     "obs_spec": {"fields": [["tool_pose9", 9], ...], "width": 12, "n_steps": 2, "rate_hz": 10},
     "action_spec": {"fields": [["tcp_pose9", 9]], "width": 9, "horizon": 32, "dt_s": 0.1, ...},
     "data": [{"path": ..., "digest": ..., "episodes": [...], "label": "pose_ref"}, ...],
     "method": "base", "seed": 0, "versions": {...}, "fit": {...}, "summary": {...}}

Files are replaced atomically (write a temporary file, then ``os.replace``), so a crash while
saving leaves the previous checkpoint intact. A training run's directory is also a checkpoint
directory; its ``last/`` sub-directory holds the resumable training state (see
:mod:`crdagger.training.fit`).
"""

from __future__ import annotations

import json
import os
import platform
import uuid
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from torch import nn

from crdagger.sim.task_revisions import current_revision, recorded_task

__all__ = [
    "CONFIG_FILE",
    "FORMAT",
    "WEIGHTS_FILE",
    "CheckpointError",
    "CheckpointInfo",
    "load_policy",
    "read_checkpoint",
    "register_model_kind",
    "save_policy",
    "save_tensors",
    "versions",
]

FORMAT, FORMAT_VERSION = "crdagger-policy", 1
WEIGHTS_FILE, CONFIG_FILE = "weights.pt", "config.json"


class CheckpointError(ValueError):
    """A checkpoint is missing, damaged, or for something else than the caller expects."""


@dataclass(frozen=True)
class _Kind:
    config_from_json: Callable[[dict[str, Any]], Any]
    build: Callable[[Any], nn.Module]


_KINDS: dict[str, _Kind] = {}


def register_model_kind(
    kind: str,
    config_from_json: Callable[[dict[str, Any]], Any],
    build: Callable[[Any], nn.Module],
) -> None:
    """Teach :func:`load_policy` a model class: ``config_from_json(d) -> config`` and
    ``build(config) -> nn.Module`` (e.g. the residual registers ``"residual"``)."""
    _KINDS[kind] = _Kind(config_from_json, build)


def _ensure_builtin_kinds() -> None:
    """The package's own kinds, registered on first use (imported lazily: torch models)."""
    if "diffusion" not in _KINDS:
        from crdagger.policies.diffusion import DiffusionConfig, DiffusionPolicy

        register_model_kind("diffusion", DiffusionConfig.from_json, DiffusionPolicy)
    if "residual" not in _KINDS:
        from crdagger.policies.residual import CompliantResidualPolicy, ResidualConfig

        register_model_kind("residual", ResidualConfig.from_json, CompliantResidualPolicy)


def versions() -> dict[str, str]:
    import numpy as np

    import crdagger

    return {
        "crdagger": crdagger.__version__,
        "torch": torch.__version__,
        "numpy": np.__version__,
        "python": platform.python_version(),
    }


@dataclass(frozen=True)
class CheckpointInfo:
    """The parsed ``config.json`` of a checkpoint (``raw`` holds every key)."""

    path: Path
    kind: str
    task: str
    model_config: dict[str, Any]
    obs_spec: dict[str, Any]
    action_spec: dict[str, Any]
    method: str
    seed: int | None
    data: list[dict[str, Any]] = field(default_factory=list)
    raw: dict[str, Any] = field(default_factory=dict)

    @property
    def obs_width(self) -> int:
        return int(self.obs_spec["width"])


def _atomic_write(path: Path, write: Callable[[Path], None]) -> None:
    tmp = path.with_name(f".{path.name}.{uuid.uuid4().hex}.tmp")
    try:
        write(tmp)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def save_tensors(state: Any, path: str | os.PathLike[str]) -> None:
    """``torch.save`` through a Python file, so a failed write (a full disk) is an ``OSError``
    naming ``path`` rather than torch's ``RuntimeError`` from its own writer."""
    try:
        with open(path, "wb") as f:
            torch.save(state, f)
    except OSError as e:
        raise OSError(e.errno, e.strerror, str(path)) from None


def save_policy(
    directory: str | os.PathLike[str],
    model: nn.Module,
    *,
    kind: str,
    model_config: Any,
    task: str,
    obs_spec: dict[str, Any],
    action_spec: dict[str, Any],
    method: str,
    seed: int | None,
    data: list[dict[str, Any]] | None = None,
    extra: dict[str, Any] | None = None,
) -> Path:
    """Write ``weights.pt`` and ``config.json`` into ``directory`` (created if needed).

    ``model_config`` is a dataclass with ``to_json()`` (or a plain dict). ``extra`` keys (fit
    config, training summary, ...) are added to config.json.
    """
    d = Path(directory)
    d.mkdir(parents=True, exist_ok=True)
    cfg = model_config.to_json() if hasattr(model_config, "to_json") else dict(model_config)
    doc = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "kind": kind,
        "model_config": cfg,
        "task": task,
        "task_revision": current_revision(task),
        "obs_spec": obs_spec,
        "action_spec": action_spec,
        "data": data or [],
        "method": method,
        "seed": seed,
        "versions": versions(),
        **(extra or {}),
    }
    text = json.dumps(doc, indent=2, allow_nan=False)  # fail before touching the weights
    state = {k: v.detach().clone() for k, v in model.state_dict().items()}
    _atomic_write(d / WEIGHTS_FILE, lambda p: save_tensors(state, p))
    _atomic_write(d / CONFIG_FILE, lambda p: p.write_text(text + "\n"))
    return d


def read_checkpoint(directory: str | os.PathLike[str]) -> CheckpointInfo:
    """Parse and check a checkpoint's ``config.json`` (no weights are read)."""
    d = Path(directory)
    f = d / CONFIG_FILE
    if not d.is_dir():
        raise CheckpointError(f"{d} is not a checkpoint directory (it does not exist)")
    if not f.is_file() or not (d / WEIGHTS_FILE).is_file():
        raise CheckpointError(
            f"{d} is not a checkpoint: it needs {CONFIG_FILE} and {WEIGHTS_FILE} "
            "(a training run writes them at its first validation)"
        )
    try:
        doc = json.loads(f.read_text())
    except (OSError, ValueError) as e:
        raise CheckpointError(f"{f} is unreadable: {e}") from None
    if not isinstance(doc, dict):
        raise CheckpointError(f"{f} is not a checkpoint config (a JSON object is expected)")
    if doc.get("format") != FORMAT:
        raise CheckpointError(
            f"{d} is not a crdagger policy checkpoint (format={doc.get('format')!r})"
        )
    if doc.get("format_version") != FORMAT_VERSION:
        raise CheckpointError(
            f"{d} has checkpoint format version {doc.get('format_version')!r}; this crdagger "
            f"reads version {FORMAT_VERSION}"
        )
    for key, kind in (
        ("model_config", dict),
        ("obs_spec", dict),
        ("action_spec", dict),
        ("data", list),
    ):
        if key in doc and not isinstance(doc[key], kind):
            raise CheckpointError(
                f"{f}: {key} must be a JSON {'object' if kind is dict else 'list'}, "
                f"got {type(doc[key]).__name__}"
            )
    try:
        return CheckpointInfo(
            path=d,
            kind=str(doc["kind"]),
            task=recorded_task(str(doc["task"]), doc.get("task_revision")),
            model_config=dict(doc["model_config"]),
            obs_spec=dict(doc["obs_spec"]),
            action_spec=dict(doc["action_spec"]),
            method=str(doc["method"]),
            seed=doc.get("seed"),
            data=list(doc.get("data", [])),
            raw=doc,
        )
    except KeyError as e:
        raise CheckpointError(f"{f} lacks the key {e.args[0]!r}") from None


def load_policy(
    directory: str | os.PathLike[str],
    *,
    expect_task: str | None = None,
    expect_obs_width: int | None = None,
    expect_kind: str | None = None,
) -> nn.Module:
    """Rebuild the model of a checkpoint, in eval mode, with its weights and normalisers.

    Refuses (:class:`CheckpointError`, naming both values) a checkpoint for another task, obs
    width or model kind than expected, before any weights are read.
    """
    info = read_checkpoint(directory)
    if expect_task is not None and info.task != expect_task:
        raise CheckpointError(
            f"checkpoint {info.path} was trained for task {info.task!r}, not {expect_task!r}; "
            f"train one with `crdagger train --method {info.method} --task {expect_task}`"
        )
    if expect_obs_width is not None and info.obs_width != expect_obs_width:
        raise CheckpointError(
            f"checkpoint {info.path} takes observations of width {info.obs_width} "
            f"({_fields(info.obs_spec)}), but this task/data has width {expect_obs_width}"
        )
    if expect_kind is not None and info.kind != expect_kind:
        raise CheckpointError(
            f"checkpoint {info.path} holds a {info.kind!r} model, not {expect_kind!r}"
        )
    _ensure_builtin_kinds()
    if info.kind not in _KINDS:
        raise CheckpointError(
            f"checkpoint {info.path} holds an unknown model kind {info.kind!r}; known: "
            f"{', '.join(sorted(_KINDS))}"
        )
    kind = _KINDS[info.kind]
    try:
        model = kind.build(kind.config_from_json(info.model_config))
    except (TypeError, ValueError) as e:
        raise CheckpointError(f"checkpoint {info.path} has an invalid model_config: {e}") from None
    try:
        state = torch.load(info.path / WEIGHTS_FILE, map_location="cpu", weights_only=True)
        model.load_state_dict(state)
    except Exception as e:  # unpickling refusal, truncation, key/shape mismatch
        raise CheckpointError(f"{info.path / WEIGHTS_FILE} does not load: {e}") from None
    model.eval()
    return model


def _fields(spec: dict[str, Any]) -> str:
    fields = spec.get("fields") or []
    return ", ".join(f"{n}:{w}" for n, w in fields) or "unnamed fields"
