"""``crdagger collect``: demos, rollouts and correction data into an episode store."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from crdagger.cli.common import console, fail, print_json

MODES = ("expert", "none", "delta", "takeover", "offline")
CASE_SETS = ("train", "deploy", "test")
KIND = {
    "expert": "demos",
    "none": "rollouts",
    "delta": "corrections",
    "takeover": "corrections",
    "offline": "corrections",
}


def resolve_policy(task: str, policy: str | None) -> str:
    """``--policy`` default: the latest base model of the task; a missing one names the step."""
    from crdagger import workspace

    if policy is None or policy == "latest":
        try:
            return str(workspace.latest_model(task, "base"))
        except workspace.MissingStepError as e:
            fail(f"{e} (or pass --policy degraded-expert to correct the scripted stand-in)")
    return policy


def collect(
    mode: Annotated[
        str,
        typer.Option(
            "--mode",
            help="delta (on-policy delta corrections, the paper's), takeover (HG-DAgger), offline (observe-then-collect), none (plain rollouts), expert (demos).",
        ),
    ] = "delta",
    task: Annotated[
        str | None,
        typer.Option(
            "--task", help="Task name (default: the workspace's; see `crdagger tasks list`)."
        ),
    ] = None,
    policy: Annotated[
        str | None,
        typer.Option(
            "--policy",
            help="Policy under correction: a base checkpoint dir, degraded-expert, or 'latest' (default: latest base model).",
        ),
    ] = None,
    residual: Annotated[
        str | None,
        typer.Option(
            "--residual", help="Residual checkpoint on top of the base (later DAgger rounds)."
        ),
    ] = None,
    episodes: Annotated[int, typer.Option("--episodes", help="Number of episodes to store.")] = 10,
    whole_episode: Annotated[
        int,
        typer.Option(
            "--whole-episode",
            help="With delta: this many episodes, spread evenly over the run, are corrected "
            "throughout (button held).",
        ),
    ] = 0,
    out: Annotated[
        Path | None,
        typer.Option(
            "--out",
            help="Episode store to create or append to (default: a new store under data/stores/<task>/).",
        ),
    ] = None,
    seed: Annotated[
        int, typer.Option("--seed", help="Seed of cases, policy variation, noise and the human.")
    ] = 0,
    cases: Annotated[
        str | None,
        typer.Option(
            "--cases",
            help="train (fresh training cases), deploy (fresh cases from the test distribution) or test (the fixed test list). Default: train for expert demos, deploy for corrections and rollouts.",
        ),
    ] = None,
    case_seed: Annotated[
        int | None,
        typer.Option(
            "--case-seed", help="With --cases test: a fresh test list drawn with this seed."
        ),
    ] = None,
    no_track: Annotated[bool, typer.Option("--no-track", help="Do not log an MLflow run.")] = False,
    inject_faults: Annotated[
        str | None,
        typer.Option(
            "--inject-faults",
            help="Test faults of the simulated arm, as KEY:VALUE,...: nan, spike, dropout (probability per 2 ms step of a NaN, a spike-n (150 N) spike or a stale wrist F/T reading), jitter-ms (extra command latency, uniform), seed. E.g. nan:0.001,spike:0.002,dropout:0.01,jitter-ms:4,seed:1. Faulted episodes are stored flagged; training skips them.",
        ),
    ] = None,
    obs: Annotated[
        str,
        typer.Option(
            "--obs",
            help="lowdim (the task's noisy pose estimates) or image (also the wrist camera's RGB frames at the observation rate, an `image` stream; needs offscreen GL: MUJOCO_GL=egl or osmesa).",
        ),
    ] = "lowdim",
    interactive: Annotated[
        bool,
        typer.Option(
            "--interactive",
            help="You correct, in the MuJoCo viewer at real time (delta, takeover or offline; needs a display). Space toggles the correction button, Enter ends an episode, Delete discards it. Stored with correction_source person.",
        ),
    ] = False,
    device: Annotated[
        str,
        typer.Option(
            "--device",
            help="With --interactive: viewer (Ctrl+right-drag the handle), keyboard (keypad nudges) or spacemouse (the package's spacemouse extra: pyspacemouse).",
        ),
    ] = "viewer",
    batch: Annotated[
        int | None,
        typer.Option(
            "--batch",
            help="Episodes run in lockstep, the policy's networks called once per tick for all (default: 10 for a trained policy, 1 for the scripted ones; a trained policy's episodes then differ at float rounding).",
        ),
    ] = None,
    json: Annotated[
        bool, typer.Option("--json", help="Print machine-readable output only.")
    ] = False,
) -> None:
    """Collect episodes (demos, rollouts or corrections) into an episode store."""
    from crdagger import workspace
    from crdagger.sim.tasks import get_task

    if mode not in MODES:
        fail(f"unknown mode {mode!r}; valid: {', '.join(MODES)}")
    if cases is not None and cases not in CASE_SETS:
        fail(f"unknown --cases {cases!r}; valid: {', '.join(CASE_SETS)}")
    if episodes < 1:
        fail(f"--episodes must be >= 1, got {episodes}")
    from crdagger.runtime.episode import OBS_KINDS

    if obs not in OBS_KINDS:
        fail(f"unknown --obs {obs!r}; valid: {', '.join(OBS_KINDS)}")
    if obs == "image":
        from crdagger.sim.camera import get_renderer

        try:
            get_renderer()  # no GL: say so before any store is created
        except RuntimeError as e:
            fail(str(e))
    faults = None
    if inject_faults is not None:
        from crdagger.sim.robot import FaultInjection

        try:
            faults = FaultInjection.parse(inject_faults)
        except ValueError as e:
            fail(f"--inject-faults {inject_faults!r}: {e}")
    task = task or workspace.default_task()
    try:
        t = get_task(task)
    except KeyError as e:
        fail(str(e.args[0]))
    if interactive:
        if batch not in (None, 1):
            fail("--interactive runs one episode at a time: drop --batch")
        _check_interactive(mode, device, whole_episode)
    pol = "expert" if mode == "expert" else resolve_policy(t.name, policy)
    try:
        out = out or workspace.new_store_path(t.name, KIND[mode])
    except OSError as e:
        fail(f"cannot create a store under {workspace.data_dir()}: {e.strerror or e}")
    run = _run_interactive if interactive else _run
    summary, ids, payload = run(
        t,
        mode,
        pol,
        residual,
        episodes,
        whole_episode,
        out,
        seed,
        cases,
        case_seed,
        no_track,
        json,
        faults,
        obs,
        device,
        **({} if interactive else {"batch": batch}),
    )
    if json:
        print_json(payload)
        return
    from rich.table import Table

    table = Table(
        title=f"{t.name}: {mode} with {payload['policy']} — stage-wise success ({payload['cases']} cases)"
    )
    for col in ("stage", "success", "rate", "95% CI (Wilson)"):
        table.add_column(col, justify="left" if col == "stage" else "right")
    for s, (k, n, lo, hi) in summary.rates().items():
        table.add_row(s, f"{k}/{n}", f"{k / n:.0%}", f"{lo:.0%}–{hi:.0%}")
    console.print(table)
    extra = f", {sum(summary.corrections)} corrections" if mode in ("delta", "takeover") else ""
    if mode == "offline":
        extra = (
            f", {summary.failures_found} failures in {summary.rollouts_observed} observed rollouts"
        )
    if payload["faulted"]:
        extra += f", {payload['faulted']} faulted (stored flagged; see `crdagger data info`)"
    if interactive:
        rtf = payload["realtime_factor"]
        extra += f", {payload['discarded']} discarded" + (f", real time {rtf:.2f}x" if rtf else "")
    console.print(f"{len(ids)} episodes in {summary.wall_s:.1f} s{extra} → {out}")


def _run(
    t,
    mode,
    pol,
    residual,
    episodes,
    whole_episode,
    out,
    seed,
    cases,
    case_seed,
    no_track,
    json,
    faults=None,
    obs="lowdim",
    device=None,
    batch=None,
):
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    from crdagger.data.errors import StoreError
    from crdagger.runtime.collect import CollectConfig, collect_to_store
    from crdagger.runtime.episode import RuntimeConfig
    from crdagger.tracking import get_tracker
    from crdagger.tracking.step import log_collect, log_episode, log_policy, open_step, wrote_store

    try:
        cfg = CollectConfig(
            mode=mode,
            policy=pol,
            residual=residual,
            episodes=episodes,
            cases=cases,
            seed=seed,
            case_seed=case_seed,
            whole_episode=whole_episode,
            batch=batch,
            runtime=RuntimeConfig(faults=faults, obs=obs),
        )
    except ValueError as e:
        fail(str(e))
    params = {
        "task": t.name,
        "mode": mode,
        "policy": cfg.spec.label,
        "policy_path": pol,
        "residual": residual,
        "episodes": episodes,
        "whole_episode": whole_episode,
        "cases": cfg.cases,
        "case_seed": case_seed,
        "seed": seed,
        "obs": obs,
        "batch": cfg.batch,
    }
    tracker = get_tracker(no_track=no_track)
    with open_step(
        tracker, "collect", t.name, name=f"collect-{mode}-{t.name}", params=params
    ) as mlrun:
        log_policy(mlrun, pol, residual)
        with Progress(
            TextColumn("{task.description}"),
            BarColumn(),
            MofNCompleteColumn(),
            TimeElapsedColumn(),
            console=console,
            disable=json,
        ) as progress:
            bar = progress.add_task(f"{t.name} {mode}", total=episodes)
            n_ok = n_corr = 0

            def on_episode(i, rec):
                nonlocal n_ok, n_corr
                n_ok += rec.success
                n_corr += len(rec.meta.get("corrections", []))
                desc = f"{t.name} {mode}: {n_ok}/{i + 1} succeeded"
                if mode in ("delta", "takeover"):
                    desc += f", {n_corr / (i + 1):.1f} corrections/episode"
                progress.update(bar, advance=1, description=desc)
                log_episode(mlrun, i, rec)

            try:
                summary, ids = collect_to_store(t, cfg, out, on_episode=on_episode)
            except (StoreError, OSError) as e:
                fail(f"cannot write store {out}: {e}")
            except (RuntimeError, ValueError) as e:
                fail(str(e))
        log_collect(mlrun, summary)
        wrote_store(mlrun, out)
    rates = summary.rates()
    payload = {
        "task": t.name,
        "mode": mode,
        "policy": cfg.spec.label,
        "cases": cfg.cases,
        "episodes": len(ids),
        "store": str(out),
        "episode_ids": ids,
        "faulted": _count_faulted(out, ids),
        "wall_s": summary.wall_s,
        "corrections_per_episode": summary.corrections,
        "rollouts_observed": summary.rollouts_observed,
        "failures_found": summary.failures_found,
        "stages": {
            s: {"success": k, "n": n, "rate": k / n, "ci95": [lo, hi]}
            for s, (k, n, lo, hi) in rates.items()
        },
    }
    return summary, ids, payload


def _count_faulted(out, ids) -> int:
    from crdagger.data.store import EpisodeStore

    store = EpisodeStore.open(out)
    return sum(store.meta(i).fault is not None for i in ids)


def _check_interactive(mode: str, device: str, whole_episode: int) -> None:
    """Before any store exists: the mode, the device and a display to open the viewer on."""
    from crdagger.human.devices import DEVICES
    from crdagger.human.interactive import display_error
    from crdagger.runtime.interactive import INTERACTIVE_MODES

    if mode not in INTERACTIVE_MODES:
        fail(f"--interactive corrects in {', '.join(INTERACTIVE_MODES)} mode, not {mode!r}")
    if device not in DEVICES:
        fail(f"unknown --device {device!r}; valid: {', '.join(DEVICES)}")
    if whole_episode:
        fail("--whole-episode is the simulated human's; with --interactive you press the button")
    problem = display_error()
    if problem:
        fail(problem)


def _run_interactive(
    t, mode, pol, residual, episodes, whole_episode, out, seed, cases, case_seed, no_track,
    json, faults=None, obs="lowdim", device="viewer",
):  # fmt: skip
    """``_run`` with a person at ``device`` (:func:`crdagger.runtime.interactive.collect_interactive`)."""
    import numpy as np

    from crdagger.data.errors import StoreError
    from crdagger.human.cues import cue_for
    from crdagger.human.devices import make_device
    from crdagger.runtime.collect import CollectConfig
    from crdagger.runtime.episode import RuntimeConfig
    from crdagger.runtime.interactive import collect_interactive
    from crdagger.tracking import get_tracker
    from crdagger.tracking.step import log_collect, log_episode, log_policy, open_step, wrote_store

    try:
        cfg = CollectConfig(
            mode=mode,
            policy=pol,
            residual=residual,
            episodes=episodes,
            cases=cases,
            seed=seed,
            case_seed=case_seed,
            runtime=RuntimeConfig(faults=faults, obs=obs),
        )
    except ValueError as e:
        fail(str(e))
    caps = cue_for(t).human
    params = {
        "task": t.name,
        "mode": mode,
        "policy": cfg.spec.label,
        "policy_path": pol,
        "residual": residual,
        "episodes": episodes,
        "cases": cfg.cases,
        "case_seed": case_seed,
        "seed": seed,
        "obs": obs,
        "interactive": True,
        "device": device,
    }
    tracker = get_tracker(no_track=no_track)
    with open_step(
        tracker, "collect", t.name, name=f"collect-{mode}-{t.name}-person", params=params
    ) as mlrun:
        log_policy(mlrun, pol, residual)
        if not json:
            console.print(
                f"{t.name}: {mode} by a person with the {device}: Space toggles the correction "
                "button, Enter ends an episode, Delete discards it, closing the window stops."
            )
        try:
            res = collect_interactive(
                t,
                cfg,
                out,
                lambda keys, session: make_device(device, keys, session, caps),
                on_episode=lambda i, rec: log_episode(mlrun, i, rec),
            )
        except (StoreError, OSError) as e:
            fail(f"cannot write store {out}: {e}")
        except (RuntimeError, ValueError) as e:
            fail(str(e))
        log_collect(mlrun, res.summary)
        wrote_store(mlrun, out)
    summary, ids = res.summary, res.ids
    rtf = float(np.median(res.rtf)) if res.rtf else None
    payload = {
        "task": t.name,
        "mode": mode,
        "policy": "person" if mode == "offline" else cfg.spec.label,
        "cases": cfg.cases,
        "episodes": len(ids),
        "store": str(out),
        "episode_ids": ids,
        "faulted": _count_faulted(out, ids),
        "wall_s": summary.wall_s,
        "corrections_per_episode": summary.corrections,
        "rollouts_observed": summary.rollouts_observed,
        "failures_found": summary.failures_found,
        "correction_source": "person",
        "device": device,
        "discarded": res.discarded,
        "realtime_factor": rtf,
        "stages": {
            s: {"success": k, "n": n, "rate": k / n, "ci95": [lo, hi]}
            for s, (k, n, lo, hi) in summary.rates().items()
        },
    }
    return summary, ids, payload
