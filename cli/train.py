"""``crdagger train``: one command for every update method (the method picks network, data and
labels; all share one fit loop)."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path
from typing import Annotated, Any

import typer

from crdagger.cli.common import console, err_console, fail, print_json, styled


def train(
    method: Annotated[
        str,
        typer.Option(
            help="base | retrain | finetune | finetune-kl | compliant-residual | residual."
        ),
    ] = "compliant-residual",
    task: Annotated[
        str | None, typer.Option(help="Task name (default: the workspace's latest task).")
    ] = None,
    data: Annotated[
        list[Path] | None,
        typer.Option(
            help="Episode store(s) to train on (repeatable; default: the latest demos and/or "
            "corrections store the method reads)."
        ),
    ] = None,
    base: Annotated[
        Path | None,
        typer.Option(help="Base checkpoint for finetune methods (default: the latest base)."),
    ] = None,
    out: Annotated[
        Path | None, typer.Option(help="Run/checkpoint directory (default: data/models/...).")
    ] = None,
    epochs: Annotated[
        int | None,
        typer.Option(
            help="Passes over the training samples (default: the task's recipe, `training` in `crdagger tasks list --json`: base / retrain its base epochs, residuals its residual epochs, finetunes 30)."
        ),
    ] = None,
    max_steps: Annotated[
        int | None, typer.Option(help="Stop after this many optimiser steps.")
    ] = None,
    batch_size: Annotated[int, typer.Option(help="Samples per optimiser step.")] = 128,
    lr: Annotated[
        float | None,
        typer.Option(
            help="Peak AdamW learning rate (default: base / retrain the task's base rate, else 3e-4)."
        ),
    ] = None,
    seed: Annotated[int, typer.Option(help="Seeds weights, batch order and noise.")] = 0,
    val_fraction: Annotated[
        float, typer.Option(help="Share of episodes held out for validation.")
    ] = 0.1,
    kl_weight: Annotated[
        float, typer.Option(help="finetune-kl: weight of the L2 toward the base's predictions.")
    ] = 1.0,
    threads: Annotated[
        int, typer.Option(help="torch threads (2 only when the machine is otherwise idle).")
    ] = 1,
    resume: Annotated[
        Path | None,
        typer.Option(help="Continue the run in this directory from its last saved step."),
    ] = None,
    # Residual options: None leaves the default of crdagger.training.request.ResidualOptions
    # (the one place they live; the help names them).
    sampler: Annotated[
        str | None,
        typer.Option(
            help="Residuals: uniform | around-onset | post-onset (default: post-onset, denser after a correction starts)."
        ),
    ] = None,
    sampler_weight: Annotated[
        float | None, typer.Option(help="Residuals: how much denser the window is (default: 4).")
    ] = None,
    sampler_window: Annotated[
        float | None, typer.Option(help="Residuals: dense window length [s] (default: 0.3).")
    ] = None,
    strategy: Annotated[
        str | None,
        typer.Option(
            help="Residuals: decomposition zero-label | whole-episode (default: the paper's choice for the task)."
        ),
    ] = None,
    head: Annotated[
        str | None,
        typer.Option(help="Residuals: action head mlp | gaussian | flow (default: mlp)."),
    ] = None,
    lookahead_ms: Annotated[
        str | None,
        typer.Option(
            help="Residuals: look-ahead Δt of eq. 3 [ms] for the labels, or 'auto' (default: the store's labels, else the estimated latency)."
        ),
    ] = None,
    no_base_action: Annotated[
        bool,
        typer.Option(
            "--no-base-action",
            help="Residuals: the contact-blind arm, poses relative to the newest measured pose instead of the base's command (with --method residual: neither force nor the pose lag).",
        ),
    ] = False,
    obs_force: Annotated[
        bool,
        typer.Option(
            "--obs-force",
            help="base / retrain: add the contact-wrench window (32 samples, 8 ms apart) to every observation frame.",
        ),
    ] = False,
    init_residual: Annotated[
        Path | None,
        typer.Option(
            help="Residuals: start from this residual checkpoint (same base, task and model), a finetune keeping its normalisers."
        ),
    ] = None,
    obs: Annotated[
        str,
        typer.Option(
            help="base / retrain: lowdim | image (also the wrist-camera frames, through a CNN trained with the policy; the store needs `crdagger collect --obs image`).",
        ),
    ] = "lowdim",
    no_track: Annotated[bool, typer.Option("--no-track", help="Do not log an MLflow run.")] = False,
    json: Annotated[
        bool, typer.Option("--json", help="Print machine-readable output only.")
    ] = False,
) -> None:
    """Train a policy: progress bar with loss, keep-best checkpoint, loss curves, resumable."""
    from crdagger.policies.checkpoint import CheckpointError
    from crdagger.training.methods import (
        MethodNotImplementedError,
        load_request,
        resolve_request,
    )
    from crdagger.workspace import MissingStepError

    try:
        from crdagger.data.errors import StoreError
    except ImportError:  # pragma: no cover - the store is part of the tree
        StoreError = ValueError  # type: ignore[assignment,misc]

    try:
        if resume is not None:
            # The directory given wins over the one recorded (the run may have been moved).
            request = replace(load_request(resume), out_dir=resume.resolve())
        else:
            from crdagger.training.methods import default_fit
            from crdagger.workspace import default_task

            task = task or default_task()
            fit_cfg = default_fit(
                task,
                method,
                epochs=epochs,
                max_steps=max_steps,
                batch_size=batch_size,
                lr=lr,
                seed=seed,
                val_fraction=val_fraction,
                num_threads=threads,
            )
            residual = method in ("compliant-residual", "residual")
            if no_base_action and not residual:
                fail(
                    f"--no-base-action is a residual option; --method {method} has no base action input"
                )
            from crdagger.runtime.episode import OBS_KINDS

            if obs not in OBS_KINDS:
                fail(f"--obs must be one of {', '.join(OBS_KINDS)}, got {obs!r}")
            if obs == "image" and method not in ("base", "retrain"):
                fail(
                    f"--obs image builds a new base network: use it with --method base or retrain, not {method} (a residual or finetune over an image base sees the images through it)"
                )
            if obs_force and method not in ("base", "retrain"):
                fail(
                    f"--obs-force builds a new base network: use it with --method base or retrain, not {method}"
                )
            options = residual_options(
                sampler,
                sampler_weight,
                sampler_window,
                strategy,
                head,
                lookahead_ms,
                base_action=False if no_base_action else None,
            )
            model = {}
            if obs_force:
                from crdagger.policies.diffusion import FORCE_OBS

                model = dict(FORCE_OBS)
            request = resolve_request(
                method,
                task=task,
                data=data,
                base=base,
                out_dir=out,
                fit=fit_cfg,
                kl_weight=kl_weight,
                model=model,
                options=options if residual else None,
                init_residual=init_residual and init_residual.resolve(),
            )
            if obs == "image":
                request = _with_image_shape(request)
        result = _tracked_train(request, resume is not None, json, no_track)
    except MissingStepError as e:
        fail(str(e))
    except MethodNotImplementedError as e:
        fail(str(e))
    except (CheckpointError, StoreError, FileExistsError, ValueError) as e:
        fail(str(e))
    except OSError as e:  # an unwritable --out or workspace, a full disk while saving
        fail(f"cannot use {e.filename or 'the run directory'}: {e.strerror or e}")
    payload = result.to_json()
    if json:
        print_json(payload)
        return
    f = result.fit
    console.print(
        styled("trained", "bold green", f" {result.method} for {result.task}: ")
        + f"{f.steps} steps "
        f"({f.steps_per_s:.1f}/s; {request.fit.epochs} epochs at lr {request.fit.lr:g}), best val loss "
        f"{'n/a' if f.best_val_loss is None else f'{f.best_val_loss:.4f}'} at step {f.best_step}; "
        f"{result.n_train_episodes}+{result.n_val_episodes} episodes, "
        f"{result.n_parameters:,} parameters ({result.n_trainable:,} trained)"
    )
    console.print(f"checkpoint: {result.out_dir}  (loss curves: loss.csv, loss.png)")
    for w in result.warnings:
        console.print(styled("warning:", "bold yellow", f" {w}"))


def _with_image_shape(request):
    """The request with ``model["image_shape"]`` set to its stores' frame size (ValueError
    naming a store without an image stream and `crdagger collect --obs image`)."""
    from crdagger.data.store import EpisodeStore
    from crdagger.training.datasets import image_shape_of

    shape = image_shape_of([EpisodeStore.open(p) for p in request.data])
    return replace(request, model={**request.model, "image_shape": list(shape)})


def residual_options(
    sampler=None,
    weight=None,
    window=None,
    strategy=None,
    head=None,
    lookahead_ms=None,
    base_action=None,
):
    """Validated :class:`~crdagger.training.request.ResidualOptions` from the command line's
    values; ``None`` leaves a field at its default (raises ValueError naming a bad value)."""
    from crdagger.training.request import ResidualOptions

    given = {
        "sampler": sampler,
        "sampler_weight": weight,
        "sampler_window_s": window,
        "strategy": strategy,
        "head": head,
        "lookahead_ms": lookahead_ms,
        "base_action": base_action,
    }
    return ResidualOptions.from_dict({k: v for k, v in given.items() if v is not None})


def _tracked_train(request, resume: bool, quiet: bool, no_track: bool):
    """Run the method as an MLflow run: params, loss metrics, the checkpoint and its lineage."""
    from crdagger.tracking import get_tracker
    from crdagger.tracking.step import FitMetrics, log_policy, log_train, open_step, read_stores
    from crdagger.training.methods import train as run_train

    with open_step(
        get_tracker(no_track=no_track),
        "train",
        request.task,
        name=f"train-{request.method}-{request.task}",
        params=request.to_json(),
    ) as mlrun:
        read_stores(mlrun, request.data, context="training")
        log_policy(mlrun, request.base, request.init_residual)
        callbacks = [FitMetrics(mlrun)] + (
            [] if quiet else [_Progress(request.method, request.task)]
        )
        with callbacks[-1] if not quiet else _nullcontext():
            result = run_train(request, callbacks, resume=resume)
        log_train(mlrun, result)
    return result


class _nullcontext:
    def __enter__(self) -> None:
        return None

    def __exit__(self, *exc: object) -> None:
        return None


class _Progress:
    """A rich progress bar on stderr (stdout stays clean) showing loss and validation loss."""

    def __init__(self, method: str, task: str):
        from rich.progress import (
            BarColumn,
            MofNCompleteColumn,
            Progress,
            TextColumn,
            TimeElapsedColumn,
            TimeRemainingColumn,
        )

        self.progress = Progress(
            TextColumn(f"[bold]{method}[/] {task}"),
            BarColumn(),
            MofNCompleteColumn(),
            TextColumn("loss {task.fields[loss]}  val {task.fields[val]}"),
            TimeElapsedColumn(),
            TimeRemainingColumn(),
            console=err_console,
            transient=False,
        )
        self.task_id: Any = None

    def __enter__(self) -> _Progress:
        self.progress.__enter__()
        return self

    def __exit__(self, *exc: object) -> None:
        self.progress.__exit__(*exc)  # type: ignore[arg-type]

    def on_start(self, info: dict[str, Any]) -> None:
        self.task_id = self.progress.add_task(
            "train", total=info["total_steps"], completed=info["start_step"], loss="-", val="-"
        )

    def on_step(self, step: int, metrics: dict[str, float]) -> None:
        if step % 5 == 0:
            self.progress.update(self.task_id, completed=step, loss=f"{metrics['loss']:.4f}")

    def on_eval(self, step: int, metrics: dict[str, float]) -> None:
        v = metrics["val_loss"]
        self.progress.update(self.task_id, completed=step, val="-" if v != v else f"{v:.4f}")

    def on_checkpoint(self, step: int, path: Path) -> None:
        return None

    def on_end(self, result: Any) -> None:
        self.progress.update(self.task_id, completed=result.steps)
