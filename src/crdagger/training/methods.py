"""Update methods: what ``crdagger train --method M`` does. One registry, one fit loop.

A :class:`Method` resolves nothing itself: :func:`resolve_request` fills the defaults from the
workspace (latest stores of the kinds the method reads, the latest base model) and
:func:`train` runs the method. Methods registered here:

``base``
    the diffusion policy from scratch on expert demos (``correction_mode`` expert), labels
    ``pose_ref``. With ``model={"force_window": W, ...}`` (``--obs-force``): the base with
    force input, each observation frame followed by the contact-wrench window
    (:mod:`crdagger.policies.diffusion`); the checkpoint's ``obs_spec["wrench_window"]`` and
    ``model_config`` record it.
``retrain``
    from scratch on demos + corrections: demo labels ``pose_ref``; correction episodes
    (delta / takeover / whole-episode) labelled with the *corrected robot pose* ``pose_meas``
    (see :mod:`crdagger.training.datasets`), observe-then-collect (offline) demos ``pose_ref``.
``finetune``
    from a base checkpoint on correction data only, observation encoder frozen (its normaliser
    statistics too: the finetuned policy sees inputs exactly as the base did).
``finetune-kl``
    ``finetune`` plus ``kl_weight * ||eps_theta(x_k, k, o) - eps_base(x_k, k, o)||^2`` on the same
    noisy inputs: for diffusion models the KL between the finetuned and the base policy's
    reverse-process Gaussians at each step is, up to a per-step constant, this L2 between their
    noise predictions (DPOK, Fan et al. 2023, eq. 9), so it keeps the finetuned policy's
    predictions near the base's where the corrections say nothing.
``compliant-residual``, ``residual``
    the residual over a frozen base (:mod:`crdagger.training.residual`), configured by
    :class:`~crdagger.training.request.ResidualOptions`.

Adding a method: ``register_method(Method(name=..., summary=..., data_kinds=(...),
needs_base=..., run=fn))`` where ``fn(request, callbacks, resume) -> TrainResult``; build data with
:mod:`crdagger.training.datasets` (or your own ``BatchSource``), call
:func:`crdagger.training.fit.fit`, and write the checkpoint with
:func:`crdagger.policies.checkpoint.save_policy`.
"""

from __future__ import annotations

import contextlib
import json
import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from crdagger import workspace
from crdagger.training.fit import FitCallback, FitConfig
from crdagger.training.request import ResidualOptions, TrainRequest, TrainResult
from crdagger.training.residual import RESIDUAL_FIT, run_residual_method

__all__ = [
    "METHODS",
    "Method",
    "MethodNotImplementedError",
    "ResidualOptions",
    "TrainRequest",
    "TrainResult",
    "default_fit",
    "get_method",
    "load_request",
    "register_method",
    "resolve_request",
    "train",
]

REQUEST_FILE = workspace.REQUEST_FILE


class MethodNotImplementedError(NotImplementedError):
    """A registered method whose implementation has not landed yet."""


# run(request, callbacks, resume) -> TrainResult; resume: continue the run in request.out_dir.
RunFn = Callable[[TrainRequest, Sequence[FitCallback], bool], TrainResult]


@dataclass(frozen=True)
class Method:
    """A registered update method.

    Attributes:
        name: the ``--method`` value.
        summary: one line for ``--help`` and errors.
        data_kinds: store kinds read by default (``workspace.latest_store(task, kind)``).
        needs_base: needs a base checkpoint (default ``workspace.latest_model(task, "base")``).
        run: ``run(request, callbacks, resume) -> TrainResult``.
        implemented: ``False`` for a registered placeholder (refused before inputs resolve).
    """

    name: str
    summary: str
    data_kinds: tuple[str, ...]
    needs_base: bool
    run: RunFn
    implemented: bool = True


METHODS: dict[str, Method] = {}


def register_method(method: Method) -> Method:
    """Add (or replace) a method in the registry."""
    METHODS[method.name] = method
    return method


def get_method(name: str) -> Method:
    try:
        return METHODS[name]
    except KeyError:
        raise ValueError(f"unknown method {name!r}; methods: {', '.join(METHODS)}") from None


FINETUNE_EPOCHS = 30
"""Epochs of a finetune (the studies' ``finetune_epochs`` default)."""


def default_fit(task: str, method: str, **overrides: Any) -> FitConfig:
    """The :class:`FitConfig` ``method`` trains with on ``task``: the one recipe that
    ``crdagger train``, ``crdagger dagger``, the pipeline and the studies share. Epochs and
    peak lr come from the task's measured recipe (:class:`~crdagger.sim.tasks.base.
    TrainingDefaults`; a task not registered here, e.g. a robot's own: the generic sizes).
    From scratch (``base``, ``retrain``): the base's epochs at the base's rate
    (docs/training.md: at the fit loop's 3e-4 the base was still falling steeply when its
    schedule ended); residuals: the residual's epochs and :data:`~crdagger.training.residual.
    RESIDUAL_FIT`; finetunes: :data:`FINETUNE_EPOCHS`; both at the fit loop's rate.
    ``overrides`` (FitConfig fields) win where not None."""
    from crdagger.sim.tasks import TASKS
    from crdagger.sim.tasks.base import TrainingDefaults
    from crdagger.training.request import RESIDUAL_METHODS

    d = TASKS[task].training if task in TASKS else TrainingDefaults()
    if method in ("base", "retrain"):
        recipe: dict[str, Any] = {"epochs": d.base_epochs, "lr": d.base_lr}
    elif method in RESIDUAL_METHODS:
        recipe = {"epochs": d.residual_epochs, **RESIDUAL_FIT}
    else:
        recipe = {"epochs": FINETUNE_EPOCHS}
    return FitConfig(**{**recipe, **{k: v for k, v in overrides.items() if v is not None}})


def resolve_request(
    method: str,
    *,
    task: str | None = None,
    data: Sequence[str | os.PathLike[str]] | None = None,
    base: str | os.PathLike[str] | None = None,
    out_dir: str | os.PathLike[str] | None = None,
    **kwargs: Any,
) -> TrainRequest:
    """Fill in the workspace defaults; raises :class:`~crdagger.workspace.MissingStepError`
    naming the step to run when an input does not exist yet."""
    m = get_method(method)
    if not m.implemented:
        raise MethodNotImplementedError(_not_yet_message(method))
    task = task or workspace.default_task()
    if data:
        paths = tuple(Path(p).resolve() for p in data)
        for p in paths:
            if not p.exists():
                raise workspace.MissingStepError(
                    f"data store {p} does not exist; make one with "
                    f"`{workspace.how_to_make(m.data_kinds[0], task)}`"
                )
    else:
        paths = tuple(workspace.latest_store(task, kind) for kind in m.data_kinds)
    base_path = None
    if m.needs_base:
        base_path = Path(base).resolve() if base else workspace.latest_model(task, "base")
        if not base_path.exists():
            raise workspace.MissingStepError(
                f"base checkpoint {base_path} does not exist; run "
                f"`{workspace.how_to_make('base', task)}` first"
            )
    out = Path(out_dir).resolve() if out_dir else workspace.new_model_dir(task, method)
    return TrainRequest(method=method, task=task, data=paths, out_dir=out, base=base_path, **kwargs)


def load_request(run_dir: str | os.PathLike[str]) -> TrainRequest:
    """The request a run was started with (for ``crdagger train --resume DIR``)."""
    f = Path(run_dir) / REQUEST_FILE
    if not f.is_file():
        raise workspace.MissingStepError(
            f"{run_dir} is not a training run directory (no {REQUEST_FILE}); start one with "
            "`crdagger train`"
        )
    return TrainRequest.from_json(json.loads(f.read_text()))


def train(
    request: TrainRequest, callbacks: Sequence[FitCallback] = (), *, resume: bool = False
) -> TrainResult:
    """Run ``request.method``. ``resume=True`` continues the run in ``request.out_dir``."""
    m = get_method(request.method)
    out = request.out_dir
    f = out / REQUEST_FILE
    if resume:
        if not f.is_file():
            raise workspace.MissingStepError(f"nothing to resume in {out} (no {REQUEST_FILE})")
    else:
        if out.exists() and any(out.iterdir()):
            raise FileExistsError(f"{out} exists and is not empty; pass --resume to continue it")
    out.mkdir(parents=True, exist_ok=True)
    workspace.mark_model_complete(out, False)  # written again, last, when the run returns
    f.write_text(json.dumps(request.to_json(), indent=2) + "\n")
    try:
        result = m.run(request, callbacks, resume)
    except BaseException:
        if not resume and _holds_only_the_request(out):
            # Nothing to resume and nothing to keep: leave no directory behind.
            f.unlink(missing_ok=True)
            with contextlib.suppress(OSError):
                out.rmdir()
        raise
    workspace.mark_model_complete(out)
    return result


def _holds_only_the_request(out: Path) -> bool:
    return [p.name for p in out.iterdir()] == [REQUEST_FILE]


# ---------------------------------------------------------------------------------------------
# diffusion-policy methods


def _open_stores(request: TrainRequest) -> list[Any]:
    from crdagger.data.store import EpisodeStore

    stores = []
    for p in request.data:
        s = EpisodeStore.open(p)
        if s.task != request.task:
            raise ValueError(f"store {p} holds task {s.task!r}, not {request.task!r}")
        stores.append(s)
    widths = {s.obs_width for s in stores}
    if None in widths:
        bad = [str(s.path) for s in stores if s.obs_width is None]
        raise ValueError(f"stores without observations (obs stream): {', '.join(bad)}")
    if len(widths) > 1:
        raise ValueError(f"stores disagree on the observation width: {sorted(widths)}")
    return stores


def _select(
    stores: Sequence[Any],
    modes: frozenset[str],
    correction_label: str,
    include_faulted: bool = False,
    max_episodes: int | None = None,
) -> list[list[Any]]:
    """Episode items per group (demos, corrections), each to be split by episode separately
    (faulted episodes skipped unless ``include_faulted``; only the first ``max_episodes``
    of the selected ones, in store then episode order)."""
    from crdagger.training.datasets import (
        DEMO_MODES,
        EpisodeItem,
        label_column_for,
        training_episodes,
    )

    demos, corrections = [], []
    n = 0
    for s in stores:
        for i in training_episodes(s, include_faulted):
            mode = s.meta(i).correction_mode
            if mode not in modes:
                continue
            if max_episodes is not None and n >= max_episodes:
                break
            n += 1
            label = label_column_for(mode, correction_label)
            item = EpisodeItem(s, i, label)  # type: ignore[arg-type]
            (demos if mode in DEMO_MODES else corrections).append(item)
    return [g for g in (demos, corrections) if g]


def _obs_rate_hz(store: Any) -> float | None:
    for i in store.episode_ids[:1]:
        t = store.read(i, "obs", ["t"])["t"]
        if len(t) > 1:
            return float(round(1.0 / np.median(np.diff(t)), 3))
    return None


def _diffusion_run(
    request: TrainRequest,
    callbacks: Sequence[FitCallback],
    *,
    modes: frozenset[str],
    from_base: bool,
    kl: bool,
    resume: bool,
) -> TrainResult:
    import torch

    from crdagger.policies.checkpoint import load_policy, read_checkpoint, save_policy
    from crdagger.policies.diffusion import DiffusionConfig, DiffusionPolicy, relative_layout
    from crdagger.training.datasets import (
        BaseDataset,
        SampleConfig,
        obs_spec_of,
        split_episodes,
        store_identity,
    )
    from crdagger.training.fit import fit

    cfg = request.fit
    torch.set_num_threads(cfg.num_threads)
    stores = _open_stores(request)
    width = stores[0].obs_width
    groups = _select(stores, modes, request.correction_label, max_episodes=request.max_episodes)
    if not groups:
        wanted = ", ".join(sorted(modes))
        raise ValueError(
            f"no training episodes for --method {request.method} in "
            f"{', '.join(map(str, request.data))} (it uses correction modes: {wanted})"
        )
    train_items, val_items = [], []
    for g in groups:
        tr, va = split_episodes(g, cfg.val_fraction, cfg.seed)
        train_items += tr
        val_items += va

    base_model: DiffusionPolicy | None = None
    base_info = None
    if from_base:
        assert request.base is not None
        base_model = load_policy(
            request.base, expect_task=request.task, expect_obs_width=width, expect_kind="diffusion"
        )  # type: ignore[assignment]
        base_info = read_checkpoint(request.base)
        mcfg = base_model.config
        if request.model:
            raise ValueError("model overrides cannot be combined with a base checkpoint")
    else:
        # The relative representation (tool-relative actions and observations) unless the
        # request overrides it; the layout comes from the recorded observation fields.
        fields = obs_spec_of(stores[0], 1)["fields"]
        # A wrench window (--obs-force) follows the task's fields in every frame.
        wrench_width = 6 * int(request.model.get("force_window", 0))
        mcfg = DiffusionConfig(
            obs_dim=width + wrench_width, **{**relative_layout(fields), **request.model}
        )
    scfg = SampleConfig(
        mcfg.n_obs_steps,
        mcfg.horizon,
        mcfg.action_dt_s,
        force_window=mcfg.force_window,
        force_stride=mcfg.force_stride,
        image=mcfg.image_shape is not None,
    )
    train_ds = BaseDataset(train_items, scfg)
    val_ds = BaseDataset(val_items, scfg) if val_items else None

    torch.manual_seed(cfg.seed)  # initial weights
    if base_model is not None:
        model = DiffusionPolicy(mcfg)
        model.load_state_dict(base_model.state_dict())
        model.freeze_encoder()
        for p in base_model.parameters():
            p.requires_grad_(False)
    else:
        model = DiffusionPolicy(mcfg)
        if mcfg.legacy:
            model.fit_normalizers(train_ds.all_obs(), train_ds.all_actions())
        else:  # statistics of the representation: over whole samples
            every = train_ds.batch(np.arange(len(train_ds)), images=False)
            model.fit_normalizers(every["obs"], every["action"])

    loss_fn = None
    if kl:
        assert base_model is not None
        loss_fn = _KLRegularisedLoss(base_model, request.kl_weight)

    data_ids = []
    for s in stores:
        used = sorted({it.episode for it in (*train_items, *val_items) if it.source is s})
        ident = store_identity(s, used)
        ident["labels"] = sorted({it.label for it in (*train_items, *val_items) if it.source is s})
        ident["val_episodes"] = sorted(it.episode for it in val_items if it.source is s)
        data_ids.append(ident)
    obs_spec = obs_spec_of(stores[0], mcfg.n_obs_steps, _obs_rate_hz(stores[0]))
    if mcfg.force_window:
        # "width" stays the task's observation (what the runtime checks against the task);
        # the network's frame appends this window (model_config.obs_dim = width + 6 W).
        obs_spec["wrench_window"] = {
            "source": "robot/wrench_contact",
            "frame": "tcp",
            "samples": mcfg.force_window,
            "stride_ticks": mcfg.force_stride,
            "width": 6 * mcfg.force_window,
            "layout": "after the task fields, oldest sample first, [fx fy fz tx ty tz] each",
        }
    if mcfg.image_shape is not None:
        # The camera frame that comes with every observation frame (model_config.image_*).
        obs_spec["image"] = {
            "source": "image/rgb",
            "shape": list(mcfg.image_shape),
            "dtype": "uint8",
        }
    action_spec = {
        "fields": [["tcp_pose9", 9]],
        "width": mcfg.action_dim,
        "horizon": mcfg.horizon,
        "dt_s": mcfg.action_dt_s,
        "frame": "world",
        "meaning": "absolute T_world_tcp as pose9 (position + first two rows of R); frame j is "
        "for t_obs + (j + 1) * dt_s",
        "model_frame": mcfg.action_frame,
    }
    lineage = None
    if base_info is not None:
        lineage = {
            "path": str(base_info.path.resolve()),
            "method": base_info.method,
            "data": [{k: v for k, v in d.items() if k != "episodes"} for d in base_info.data],
        }

    def save_model(m: torch.nn.Module, out: Path, summary: dict[str, Any]) -> None:
        save_policy(
            out,
            m,
            kind="diffusion",
            model_config=mcfg,
            task=request.task,
            obs_spec=obs_spec,
            action_spec=action_spec,
            method=request.method,
            seed=cfg.seed,
            data=data_ids,
            extra={
                "fit": cfg.to_json(),
                "summary": summary,
                "base": lineage,
                "kl_weight": request.kl_weight if kl else None,
                "correction_label": request.correction_label,
            },
        )

    result = fit(
        model,
        train_ds,
        val_ds,
        cfg,
        request.out_dir,
        save_model=save_model,
        loss_fn=loss_fn,
        callbacks=callbacks,
        resume=resume,
    )
    return TrainResult(
        method=request.method,
        task=request.task,
        out_dir=request.out_dir,
        fit=result,
        n_train_samples=len(train_ds),
        n_val_samples=0 if val_ds is None else len(val_ds),
        n_train_episodes=len(train_items),
        n_val_episodes=len(val_items),
        n_parameters=model.n_parameters(),
        n_trainable=model.n_parameters(trainable_only=True),
        data=data_ids,
    )


class _KLRegularisedLoss:
    """DDPM loss + ``w * MSE(eps_theta, eps_base)`` on the same noisy batch (see module doc)."""

    def __init__(self, base: Any, weight: float):
        self.base, self.weight = base.eval(), weight

    def __call__(
        self, model: Any, batch: dict[str, Any], generator: Any
    ) -> tuple[Any, dict[str, float]]:
        import torch
        from torch.nn import functional as F

        nb = model.noisy_batch(batch, generator)
        eps = model.predict_noise(nb.x_k, nb.k, model.embed(nb))
        with torch.no_grad():
            eps_base = self.base.predict_noise(nb.x_k, nb.k, self.base.embed(nb))
        diffusion = F.mse_loss(eps, nb.noise)
        kl = F.mse_loss(eps, eps_base)
        loss = diffusion + self.weight * kl
        return loss, {"diffusion_loss": float(diffusion.detach()), "kl_loss": float(kl.detach())}


_ALL_TRAINING_MODES = frozenset({"expert", "offline", "delta", "takeover", "whole-episode"})
_CORRECTION_DATA_MODES = frozenset({"offline", "delta", "takeover", "whole-episode"})


def _not_yet_message(name: str) -> str:
    ready = ", ".join(n for n, m in METHODS.items() if m.implemented)
    return f"method {name!r} is not implemented yet (issue 7); available now: {ready}"


def _not_yet(name: str) -> RunFn:
    def run(request: TrainRequest, callbacks: Sequence[FitCallback], resume: bool) -> TrainResult:
        raise MethodNotImplementedError(_not_yet_message(name))

    return run


register_method(
    Method(
        "base",
        "diffusion policy from scratch on expert demos",
        ("demos",),
        False,
        lambda r, cb, resume: _diffusion_run(
            r, cb, modes=frozenset({"expert"}), from_base=False, kl=False, resume=resume
        ),
    )
)
register_method(
    Method(
        "retrain",
        "diffusion policy from scratch on demos + corrections (corrected robot pose labels)",
        ("demos", "corrections"),
        False,
        lambda r, cb, resume: _diffusion_run(
            r, cb, modes=_ALL_TRAINING_MODES, from_base=False, kl=False, resume=resume
        ),
    )
)
register_method(
    Method(
        "finetune",
        "finetune the base policy on corrections only, observation encoder frozen",
        ("corrections",),
        True,
        lambda r, cb, resume: _diffusion_run(
            r, cb, modes=_CORRECTION_DATA_MODES, from_base=True, kl=False, resume=resume
        ),
    )
)
register_method(
    Method(
        "finetune-kl",
        "finetune with an L2 penalty toward the base policy's noise predictions (DPOK)",
        ("corrections",),
        True,
        lambda r, cb, resume: _diffusion_run(
            r, cb, modes=_CORRECTION_DATA_MODES, from_base=True, kl=True, resume=resume
        ),
    )
)


register_method(
    Method(
        "compliant-residual",
        "the compliant residual policy: force in, wrench out, on corrections only (the paper's)",
        ("corrections",),
        True,
        run_residual_method,
    )
)
register_method(
    Method(
        "residual",
        "the residual policy without force in or out (the paper's ablation)",
        ("corrections",),
        True,
        run_residual_method,
    )
)
