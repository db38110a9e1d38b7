"""``crdagger tasks ...``: list the tasks, render a test case, replay a stored episode."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from crdagger.cli.common import console, fail, print_json

app = typer.Typer(
    help="Tasks: list them, render a test case, replay an episode.", no_args_is_help=True
)

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")
CLIP_SUFFIXES = (".mp4", ".gif")


def _task(name: str):
    from crdagger.sim.render import ensure_gl

    ensure_gl()  # must precede the first mujoco import
    from crdagger.sim.tasks import get_task

    try:
        return get_task(name)
    except KeyError as e:
        fail(str(e.args[0]))


def _check_out(out: Path, suffixes: tuple[str, ...]) -> None:
    if out.suffix.lower() not in suffixes:
        fail(f"output {out} must end in one of: {', '.join(suffixes)}")
    parent = out.parent if str(out.parent) else Path(".")
    if not parent.is_dir():
        fail(f"cannot write {out}: directory {parent} does not exist")
    import os

    if not os.access(parent, os.W_OK) or (out.exists() and not os.access(out, os.W_OK)):
        fail(f"cannot write {out}: permission denied")


@app.command("list")
def list_cmd(
    json: Annotated[
        bool, typer.Option("--json", help="Print machine-readable output only.")
    ] = False,
) -> None:
    """Registered tasks with their description, stages and number of test cases."""
    from dataclasses import asdict

    from crdagger.sim.tasks import TASKS

    rows = []
    for name, cls in TASKS.items():
        t = cls()
        rows.append(
            {
                "name": name,
                "description": cls.description,
                "stages": list(cls.stages),
                "test_cases": len(t.test_cases()),
                "obs_dim": t.obs_dim,
                "episode_timeout_s": t.config.duration_s,
                "why_position_only_fails": cls.why_position_only_fails,
                "measured_speed": cls.measured_speed,
                # what `crdagger train` and `crdagger pipeline` train with unless told otherwise
                "training": asdict(cls.training),
            }
        )
    if json:
        print_json(rows)
        return
    from rich.table import Table

    table = Table(title="tasks")
    for col in ("name", "description", "stages", "test cases"):
        table.add_column(col)
    for r in rows:
        table.add_row(r["name"], r["description"], " → ".join(r["stages"]), str(r["test_cases"]))
    console.print(table)


@app.command("show")
def show_cmd(
    task: Annotated[str, typer.Argument(help="Task name (see `crdagger tasks list`).")],
    out: Annotated[Path, typer.Option("--out", help="Image to write (.png/.jpg).")] = Path(
        "scene.png"
    ),
    case: Annotated[int, typer.Option("--case", help="Index of the fixed test case.")] = 0,
    width: Annotated[int, typer.Option(help="Image width [px] (at most the scene's 320).")] = 320,
    height: Annotated[int, typer.Option(help="Image height [px] (at most 240).")] = 240,
) -> None:
    """Render a test case's initial scene offscreen (EGL, or MUJOCO_GL=osmesa)."""
    t = _task(task)
    n = len(t.test_cases())
    if not (0 <= case < n):
        fail(f"case index {case} out of range for {task}; valid: 0..{n - 1}")
    _check_out(out, IMAGE_SUFFIXES)
    from crdagger.runtime.replay import render_case

    c = t.test_case(case)
    try:
        render_case(t, c, out, width, height)
    except RuntimeError as e:
        fail(str(e))
    console.print(f"wrote {out}  ({task}, case {case}: {c.family})")
    if t.measured_speed:
        console.print(
            f"speed, measured: {t.measured_speed} (`crdagger tasks speed {task}` times it here)"
        )


@app.command("speed")
def speed_cmd(
    task: Annotated[str, typer.Argument(help="Task name (see `crdagger tasks list`).")],
    episodes: Annotated[
        int, typer.Option("--episodes", help="Expert episodes on the first test cases.")
    ] = 3,
    json: Annotated[
        bool, typer.Option("--json", help="Print machine-readable output only.")
    ] = False,
) -> None:
    """Time the privileged expert on the first test cases: physics steps/s, wall per episode."""
    from crdagger.evaluation.speed import task_speed

    t = _task(task)
    try:
        rows = task_speed(t, episodes)
    except ValueError as e:
        fail(str(e))
    if json:
        print_json({"task": t.name, "episodes": rows})
        return
    from rich.table import Table

    table = Table(title=f"{t.name}: the privileged expert (wall times: this machine)")
    for col in ("case", "success", "sim [s]", "wall [s]", "physics steps/s", "real time"):
        table.add_column(col, justify="right")
    for r in rows:
        table.add_row(
            str(r["case"]),
            "yes" if r["success"] else "no",
            f"{r['sim_s']:.2f}",
            f"{r['wall_s']:.2f}",
            f"{r['physics_hz']:,.0f}",
            f"{r['realtime_factor']:.1f}x",
        )
    console.print(table)


@app.command("replay")
def replay_cmd(
    store: Annotated[
        Path, typer.Argument(help="Episode store (zarr directory) or a recording .npz.")
    ],
    episode: Annotated[int, typer.Option("--episode", help="Episode index in the store.")] = 0,
    out: Annotated[Path, typer.Option("--out", help="Clip to write (.mp4 or .gif).")] = Path(
        "clip.gif"
    ),
    fps: Annotated[float, typer.Option(help="Frames per second of simulated time.")] = 25.0,
    width: Annotated[int, typer.Option(help="Frame width [px].")] = 240,
    height: Annotated[int, typer.Option(help="Frame height [px].")] = 180,
) -> None:
    """Re-simulate a recorded episode from its pose commands and write a short clip."""
    _check_out(out, CLIP_SUFFIXES)
    if not store.exists():
        fail(f"{store} does not exist")
    if store.suffix == ".npz":
        from crdagger.runtime.episode import EpisodeRecording

        rec = EpisodeRecording.load_npz(store)
        task_name, case_json, streams = rec.meta["task"], rec.meta["case"], rec.streams
        servo = rec.meta.get("servo")
    else:
        from crdagger.data.errors import StoreError
        from crdagger.data.store import EpisodeStore

        try:
            s = EpisodeStore.open(store)
        except StoreError as e:
            fail(str(e))
        ids = s.episode_ids
        if episode not in ids:
            fail(
                f"episode {episode} not in {store}; valid: {ids[0]}..{ids[-1]}"
                if ids
                else f"{store} has no episodes"
            )
        ep = s.read_episode(
            episode,
            streams=["robot", "human_wrench"]
            if "human_wrench" in s.streams(episode)
            else ["robot"],
        )
        task_name, case_json, streams = ep.meta.task, ep.meta.extra.get("case"), ep.streams
        servo = ep.meta.extra.get("servo")
        if case_json is None:
            fail(
                f"episode {episode} has no case in its metadata (extra.case); cannot re-simulate it"
            )
    t = _task(task_name)
    from crdagger.runtime.replay import replay_frames
    from crdagger.sim.render import save_clip
    from crdagger.sim.robot import ServoConfig

    frames = replay_frames(
        t,
        t.case_from_json(case_json),
        streams["robot"],
        streams.get("human_wrench"),
        fps,
        width,
        height,
        servo=ServoConfig(**servo) if servo else None,
    )
    try:
        save_clip(frames, out, fps=fps)
    except RuntimeError as e:
        fail(str(e))
    console.print(f"wrote {out}  ({len(frames)} frames, {task_name})")
