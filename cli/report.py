"""``crdagger report ...``: figures (PNG) and tables (CSV) from episode stores, each also an
MLflow run (``--no-track`` to skip).

Every report reads the workspace's latest matching stores unless told otherwise, writes to
``reports/<name>/`` (``--out``), and with ``--json`` prints only its numeric summary.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any

import typer

from crdagger.cli.common import console, fail, print_json, warn
from crdagger.data.faults import failed_by

if TYPE_CHECKING:
    from crdagger.reports.common import Report

app = typer.Typer(
    help="Reports: velocity smoothness, distribution shift, stage-wise success, tracking error, "
    "paired ablation comparisons, the paper's findings.",
    no_args_is_help=True,
)

Task = Annotated[
    str | None, typer.Option("--task", help="Task name (default: the workspace's latest task).")
]
Out = Annotated[
    Path | None, typer.Option("--out", help="Output directory (default: reports/<report name>/).")
]
Json = Annotated[bool, typer.Option("--json", help="Print the numeric summary only (JSON).")]
NoTrack = Annotated[bool, typer.Option("--no-track", help="Do not log the report to MLflow.")]
Stores = Annotated[list[Path] | None, typer.Option(help="Episode store (repeatable).")]
_HEADLINE = {
    "velocity-smoothness": "summary",
    "distribution-shift": "distance",
    "stagewise": "headline",
    "tracking-error": "episodes",
    "ablation": "headline",
    "findings": "headline",
}


def _task(task: str | None, given: list[Path] | None = None) -> str:
    if task:
        return task
    if given:
        from crdagger.data.errors import StoreError
        from crdagger.data.store import EpisodeStore

        try:
            return EpisodeStore.open(given[0]).task
        except StoreError as e:
            fail(str(e))
    from crdagger.workspace import default_task

    return default_task()


def _resolve(given: list[Path] | None, default: Any) -> list[Path]:
    """The stores the user named, else ``default()`` (MissingStepError -> exit 2)."""
    from crdagger.workspace import MissingStepError

    if given:
        return list(given)
    try:
        d = default()
    except MissingStepError as e:
        fail(str(e))
    return d if isinstance(d, list) else [d]


def _build(fn: Any, *args: Any, **kw: Any) -> Report:
    from crdagger.data.errors import StoreError

    try:
        return fn(*args, **kw)
    except (StoreError, ValueError) as e:  # InputError is a ValueError
        fail(str(e))


def _finish(
    report: Report,
    task: str,
    out: Path | None,
    json: bool,
    no_track: bool,
    params: dict,
    extra: dict[str, Path] | None = None,
) -> None:
    """Save PNG/CSV/summary, log the run, print the summary (``extra``: files the command
    wrote itself, listed with the others)."""
    from crdagger import workspace

    out_dir = out if out is not None else workspace.reports_dir() / report.name
    try:
        written = report.save(out_dir) | (extra or {})
    except OSError as e:
        report.close()
        fail(f"cannot write {out_dir}: {e}")
    run_id = _log(report, task, out_dir, no_track, params)
    report.close()
    if json:
        print_json(
            {
                "report": report.name,
                "task": task,
                **report.summary,
                "out": str(out_dir),
                "files": {k: str(v) for k, v in written.items()},
                "run_id": run_id,
            }
        )
        return
    import pandas as pd
    from rich.table import Table

    df = report.tables[_HEADLINE[report.name]]
    # Whole at 80 columns (the CSV next to it has every digit): numbers keep 3 digits, speeds
    # are shown in mm/s, headers wrap between words (mean_post_m_s -> "mean post"), and a unit
    # that every unit-carrying column shares goes to the title instead of each header.
    heads = [_header(str(c)) for c in df.columns]
    units = {u for _, u in heads if u}
    shared = units.pop() if len(units) == 1 else None
    title = f"{task}: {report.name}" + (f" [{shared}]" if shared else "")
    scale = [1000.0 if str(c).endswith("_m_s") else 1.0 for c in df.columns]
    rows = [
        [f"{v * k:.3g}" if isinstance(v, float) else str(v) for v, k in zip(r, scale, strict=True)]
        for r in df.itertuples(index=False)
    ]
    table = Table(title=title)
    for i, (c, (name, unit)) in enumerate(zip(df.columns, heads, strict=True)):
        head = name if shared or not unit else f"{name} [{unit}]"
        # each column as wide as its longest cell or header *word*: a header wraps between
        # words, nothing is cut (rich alone squeezed "episodes" to "episo…" at 80 columns)
        table.add_column(
            head,
            justify="right" if pd.api.types.is_numeric_dtype(df[c]) else "left",
            no_wrap=i == 0,  # the first column names the row (an arm, a stage)
            width=max([*map(len, head.split()), *(len(r[i]) for r in rows)]),
        )
    for r in rows:
        table.add_row(*r)
    console.print(table)
    for arm, mix in report.summary.get("failure_modes", {}).items():
        console.print(failed_by(arm, mix))
    for name, p in written.items():
        console.print(f"{name}: {p}")
    if run_id:
        console.print(f"logged as MLflow run {run_id}")


_UNITS = {"_m_s": "mm/s", "_mm": "mm", "_m": "m", "_n": "N", "_s": "s"}


def _header(column: str) -> tuple[str, str]:
    """A column name as (words, unit): ``mean_post_m_s`` -> ("mean post", "mm/s")."""
    for suffix, unit in _UNITS.items():
        if column.endswith(suffix):
            return column.removesuffix(suffix).replace("_", " "), unit
    return column.replace("_", " "), ""


def _log(report: Report, task: str, out_dir: Path, no_track: bool, params: dict) -> str | None:
    from crdagger.tracking import TrackingError, get_tracker
    from crdagger.tracking.step import log_report, open_step

    try:
        with open_step(
            get_tracker(no_track=no_track),
            "report",
            task,
            name=f"report-{report.name}-{task}",
            params={"report": report.name, **params},
        ) as run:
            log_report(run, report, out_dir)
            return run.run_id
    except TrackingError as e:
        warn(f"not logged ({e}); the report is in {out_dir}")
        return None


DeltaStores = Annotated[
    list[Path] | None,
    typer.Option(help="Store(s) of on-policy delta corrections (default: latest holding them)."),
]
TakeoverStores = Annotated[
    list[Path] | None,
    typer.Option(help="Store(s) of take-over corrections (default: latest holding them)."),
]


@app.command("velocity-smoothness")
def velocity_smoothness_cmd(
    task: Task = None,
    delta: DeltaStores = None,
    takeover: TakeoverStores = None,
    window_s: Annotated[
        float, typer.Option(help="Half-width of the window around events (seconds).")
    ] = 1.5,
    post_s: Annotated[float, typer.Option(help="'Right after the switch' window (seconds).")] = 0.5,
    out: Out = None,
    json: Json = False,
    no_track: NoTrack = False,
) -> None:
    """TCP speed within ±1.5 s of correction starts/ends: on-policy delta vs take-over."""
    from crdagger.reports.data_quality import velocity_smoothness
    from crdagger.reports.inputs import corrections_store

    t = _task(task, delta or takeover)
    d = _resolve(delta, lambda: corrections_store(t, "delta"))
    k = _resolve(takeover, lambda: corrections_store(t, "takeover"))
    rep = _build(velocity_smoothness, d, k, window_s=window_s, post_s=post_s)
    _finish(
        rep,
        t,
        out,
        json,
        no_track,
        {"delta": d, "takeover": k, "window_s": window_s, "post_s": post_s},
    )


@app.command("distribution-shift")
def distribution_shift_cmd(
    task: Task = None,
    demos: Annotated[
        list[Path] | None, typer.Option(help="Store(s) of base demos (default: latest demos).")
    ] = None,
    delta: DeltaStores = None,
    takeover: TakeoverStores = None,
    points: Annotated[int, typer.Option(min=2, help="Samples of normalised time.")] = 101,
    out: Out = None,
    json: Json = False,
    no_track: NoTrack = False,
) -> None:
    """Time-normalised TCP trajectories per axis: base demos vs delta vs take-over, with the
    Wasserstein-1 distance of each mode to the demos."""
    from crdagger.reports.data_quality import distribution_shift
    from crdagger.reports.inputs import corrections_store
    from crdagger.workspace import latest_store

    t = _task(task, demos or delta or takeover)
    m = _resolve(demos, lambda: latest_store(t, "demos"))
    d = _resolve(delta, lambda: corrections_store(t, "delta"))
    k = _resolve(takeover, lambda: corrections_store(t, "takeover"))
    rep = _build(distribution_shift, m, d, k, n_points=points)
    _finish(rep, t, out, json, no_track, {"demos": m, "delta": d, "takeover": k, "points": points})


@app.command("stagewise")
def stagewise_cmd(
    task: Task = None,
    eval: Annotated[
        list[Path] | None,
        typer.Option(
            "--eval",
            help="Evaluation store (repeatable; default: the latest evaluations store, which "
            "holds the policy and its matched base arm).",
        ),
    ] = None,
    label: Annotated[
        list[str] | None,
        typer.Option(help="Method name for the i-th --eval store (default: episodes' policy)."),
    ] = None,
    latest_per_method: Annotated[
        bool,
        typer.Option(
            help="With several --eval stores: take each method from the last store that has it "
            "(a re-evaluation supersedes) instead of pooling its episodes."
        ),
    ] = False,
    out: Out = None,
    json: Json = False,
    no_track: NoTrack = False,
) -> None:
    """Stage-wise success per method with Wilson 95% intervals (bars + table)."""
    from crdagger.reports.stagewise import stagewise_success
    from crdagger.workspace import latest_store

    if label and not eval:
        fail("--label names --eval stores: give the stores with --eval")
    if label and len(label) > len(eval or []):
        fail(f"{len(label)} --label values for {len(eval or [])} --eval stores")
    t = _task(task, eval)
    e = _resolve(eval, lambda: latest_store(t, "evaluations"))
    rep = _build(stagewise_success, e, label, latest_per_method=latest_per_method)
    _finish(
        rep,
        t,
        out,
        json,
        no_track,
        {"eval": e, "labels": label or [], "latest_per_method": latest_per_method},
    )


@app.command("tracking-error")
def tracking_error_cmd(
    task: Task = None,
    store: Annotated[
        Path | None, typer.Option(help="Episode store (default: latest corrections store).")
    ] = None,
    pre_window_s: Annotated[
        float, typer.Option(help="Window before each correction start (seconds).")
    ] = 0.5,
    lookahead_ms: Annotated[
        float | None,
        typer.Option(
            help="Compare with the reference Δt earlier [ms] (default: the labels' "
            "look-ahead if decomposed, else 0)."
        ),
    ] = None,
    out: Out = None,
    json: Json = False,
    no_track: NoTrack = False,
) -> None:
    """Max/RMS tracking error per episode and before each correction, with histograms, and the
    corrections `crdagger decompose` flagged as possibly misread."""
    from crdagger.reports.tracking_error import tracking_error
    from crdagger.workspace import latest_store

    t = _task(task, [store] if store else None)
    (s,) = _resolve([store] if store else None, lambda: latest_store(t, "corrections"))
    rep = _build(tracking_error, s, pre_window_s=pre_window_s, lookahead_ms=lookahead_ms)
    _finish(
        rep,
        t,
        out,
        json,
        no_track,
        {"store": s, "pre_window_s": pre_window_s, "lookahead_ms": rep.summary["lookahead_ms"]},
    )


@app.command("ablation")
def ablation_cmd(
    study: Annotated[str, typer.Argument(help="The ablation (as given to `crdagger ablate`).")],
    task: Task = None,
    against: Annotated[
        str | None,
        typer.Option(help="Compare every arm with this one (default: each arm's matched base)."),
    ] = None,
    study_dir: Annotated[
        list[Path] | None,
        typer.Option(
            "--study-dir",
            help="A run of the study: its data/ablations/<study>-<task>-<stamp> directory "
            "(default: the latest). Repeat to pool runs that hold other seeds.",
        ),
    ] = None,
    obs: Annotated[
        str,
        typer.Option(
            "--obs", help="lowdim | image: which study's latest run (image: the wrist-camera one)."
        ),
    ] = "lowdim",
    out: Out = None,
    json: Json = False,
    no_track: NoTrack = False,
) -> None:
    """Paired comparison of the latest run of an ablation (or of the --study-dir runs, pooled):
    each arm vs its matched base (or --against ARM) on the same rollouts — difference,
    bootstrap 95% CI, wins/losses, McNemar p."""
    from crdagger.reports.ablation import paired_comparison
    from crdagger.studies.ablate import arm_evals, latest_state, level_arms, report_dir
    from crdagger.studies.specs import STUDIES

    if study not in STUDIES:
        fail(f"unknown ablation {study!r}; valid: {', '.join(STUDIES)}")
    if study_dir:
        from crdagger.studies.ablate import AblationState

        states = []
        for d in study_dir:
            if not (d / "state.json").is_file():
                fail(f"{d} is not an ablation run directory (no state.json)")
            st = AblationState.load(d)
            if st.config.get("study") != study:
                fail(f"{d} is a {st.config.get('study')} ablation, not {study}")
            states.append(st)
        kinds = {st.config.get("obs", "lowdim") for st in states}
        if len(kinds) > 1:
            fail(
                "the --study-dir runs mix low-dim and wrist-camera (--obs image) studies: "
                "pool runs of one kind"
            )
        tasks = {st.config.get("task") for st in states}
        if len(tasks) > 1:
            fail(
                f"the --study-dir runs are of different tasks ({', '.join(sorted(map(str, tasks)))})"
            )
        t = tasks.pop() or _task(task)
    else:
        t = _task(task)
        from crdagger.runtime.episode import OBS_KINDS

        if obs not in OBS_KINDS:
            fail(f"--obs must be one of {', '.join(OBS_KINDS)}, got {obs!r}")
        latest = latest_state(study, t, obs)
        if latest is None:
            flag = "" if obs == "lowdim" else f" --obs {obs}"
            fail(
                f"no {study}{flag} ablation on {t} yet: run `crdagger ablate {study} --task {t}{flag}` first"
            )
        states = [latest]
    arms = [a for st in states for a in arm_evals(st)]  # paired_comparison refuses duplicates
    if not arms:
        fail(
            f"the {study} ablation in {states[0].directory} has no evaluated arm yet: run "
            f"`crdagger ablate {study} --task {t}{'' if obs == 'lowdim' else f' --obs {obs}'} --resume`"
        )
    rep = _build(
        paired_comparison,
        arms,
        against,
        title=f"ablation {study} on {t}: paired on the same rollouts",
    )
    levels = level_arms(states[0].config)
    if levels and against is None:  # correction-budget / base-quality: the paired curve
        from crdagger.reports.ablation_curves import paired_curve

        rep.tables["curve"], findings = paired_curve(study, rep.tables["paired"], levels)
        rep.summary["findings"] = findings
    _finish(
        rep,
        t,
        out
        if out is not None
        else report_dir(study, t, states[0].config.get("obs", "lowdim")) / "paired",
        json,
        no_track,
        {
            "study": study,
            "against": against or "matched base",
            "state": [str(st.directory) for st in states],
        },
    )


# what a study was run with that changes what it measures, shown on each row read from it
_STUDY_SETTINGS = (
    "episodes",
    "eval_episodes",
    "episode_s",
    "residual_epochs",
    "max_steps",
    "strategy",
    "lookahead_ms",
    "cumulative",
    "rounds",
    "variants",
)


def _study_runs(dirs: list[Path] | None) -> list:
    """The study directories (default: every one under data/ablations/), oldest first, as the
    findings report reads them."""
    from crdagger import workspace
    from crdagger.reports.findings import StudyRun
    from crdagger.studies.ablate import AblationState, arm_evals, level_arms

    root = workspace.data_dir() / "ablations"
    if dirs is None:
        dirs = sorted(p.parent for p in root.glob("*/state.json")) if root.is_dir() else []
    runs = []
    for d in dirs:
        try:
            st = AblationState.load(d)
            c = st.config
            runs.append(
                StudyRun(
                    directory=Path(d).resolve(),
                    study=c["study"],
                    task=c["task"],
                    parent_run_id=st.parent_run_id,
                    arms=tuple(arm_evals(st)),
                    run_ids={
                        o["eval_store"]: o.get("run_id")
                        for o in st.outputs.values()
                        if "eval_store" in o
                    },
                    levels=level_arms(c),
                    seeds=int(c.get("seeds", 1)),
                    settings={k: c[k] for k in _STUDY_SETTINGS if c.get(k) is not None},
                    obs=c.get("obs", "lowdim"),
                )
            )
        except (OSError, ValueError, KeyError) as e:  # JSONDecodeError is a ValueError
            why = f"missing {e}" if isinstance(e, KeyError) else str(e)
            fail(f"{d} is not a readable ablation run directory ({why})")
    return runs


@app.command("findings")
def findings_cmd(
    study_dir: Annotated[
        list[Path] | None,
        typer.Option(
            "--study-dir",
            help="A study directory (data/ablations/<study>-<task>-<stamp>; repeatable; "
            "default: every one in the workspace).",
        ),
    ] = None,
    readme: Annotated[
        Path | None,
        typer.Option(
            help="Also rewrite this file's findings block (README.md) from the recorded numbers."
        ),
    ] = None,
    out: Out = None,
    json: Json = False,
    no_track: NoTrack = False,
) -> None:
    """The paper's findings against the workspace's studies: per finding and task the paper's
    number, ours with Wilson 95% CIs and seeds, the paired difference (bootstrap 95% CI),
    whether the direction reproduces, the command that regenerates it and the runs it read.
    Writes reports/FINDINGS.md (or into --out)."""
    from crdagger import workspace
    from crdagger.reports.findings import findings_markdown, findings_report, replace_readme_block

    for d in study_dir or []:
        if not (d / "state.json").is_file():
            fail(f"{d} is not an ablation run directory (no state.json)")
    if readme is not None and not readme.is_file():
        fail(f"{readme} does not exist: --readme rewrites the findings block of an existing file")
    runs = _study_runs(study_dir)
    rep = _build(findings_report, runs)
    md = (out if out is not None else workspace.reports_dir()) / "FINDINGS.md"
    try:
        md.parent.mkdir(parents=True, exist_ok=True)
        md.write_text(findings_markdown(rep, str(workspace.root())) + "\n")
        if readme is not None:
            readme.write_text(_build(replace_readme_block, readme.read_text()))
    except OSError as e:
        rep.close()
        fail(f"cannot write {e.filename}: {e.strerror}")
    extra = {md.name: md} | ({readme.name: readme} if readme is not None else {})
    # one report over every task: its MLflow run goes to an experiment of its own, "findings"
    params = {"studies": [str(r.directory) for r in runs], "tasks": sorted({r.task for r in runs})}
    _finish(rep, "findings", out, json, no_track, params, extra)
