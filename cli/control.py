"""``crdagger control ...``: controller tuning tools on the simulated arm."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Annotated

import typer

from crdagger.cli.common import console, fail, print_json

app = typer.Typer(
    help="Tune and check the admittance controller (step response, tracking error).",
    no_args_is_help=True,
)

Law = Annotated[
    str,
    typer.Option(
        help="Control law: eq1 (position spring + damping) or eq2 (adds the velocity reference)."
    ),
]
Json = Annotated[bool, typer.Option("--json", help="Print machine-readable output only.")]


def _config(
    law: str,
    stiffness: list[float] | None,
    damping: list[float] | None,
    inertia: list[float] | None,
):
    from crdagger.control import AdmittanceConfig

    kw = {"law": law}
    for name, v in (("stiffness", stiffness), ("damping", damping), ("inertia", inertia)):
        if v:
            kw[name] = v
    try:
        return AdmittanceConfig(**kw)
    except ValueError as e:
        fail(str(e))


def _servo(latency_ms: float, lag_ms: float):
    from crdagger.sim.robot import ServoConfig

    try:
        return ServoConfig(latency_s=latency_ms / 1000.0, lag_s=lag_ms / 1000.0)
    except ValueError as e:
        fail(str(e))


@dataclass(frozen=True)
class _ServoDefaults:
    # Mirrors crdagger.sim.robot.ServoConfig (checked by a test) without importing mujoco at
    # --help time.
    latency_s: float = 0.008
    lag_s: float = 0.02


_SERVO = _ServoDefaults()
GainOpt = typer.Option(
    help="Override: 1, 2 (translation, rotation) or 6 values; repeat the option per value."
)


@app.command("step-response")
def step_response_cmd(
    axis: Annotated[str, typer.Option(help="Axis in the tool frame: x y z rx ry rz.")] = "x",
    force: Annotated[
        float, typer.Option(help="Constant force [N] (or torque [N·m] on rx/ry/rz).")
    ] = 5.0,
    duration: Annotated[float, typer.Option(help="Simulated seconds.")] = 1.5,
    law: Law = "eq2",
    stiffness: Annotated[list[float] | None, GainOpt] = None,
    damping: Annotated[list[float] | None, GainOpt] = None,
    inertia: Annotated[list[float] | None, GainOpt] = None,
    latency_ms: Annotated[float, typer.Option(help="Servo command latency [ms].")] = 1000
    * _SERVO.latency_s,
    lag_ms: Annotated[float, typer.Option(help="Servo first-order lag [ms].")] = 1000
    * _SERVO.lag_s,
    out: Annotated[
        Path, typer.Option(help="PNG of the response against the ideal spring-mass-damper.")
    ] = Path("reports/step-response.png"),
    json: Json = False,
):
    """Free-space step response against the ideal M x'' + D x' + K x = F."""
    from crdagger.reports.control import plot_step_response
    from crdagger.sim.tuning import AXES, step_response

    if axis not in AXES:
        fail(f"unknown axis {axis!r}; choose one of: {', '.join(AXES)}")
    if law not in ("eq1", "eq2"):
        fail(f"unknown law {law!r}; choose eq1 or eq2")
    cfg = _config(law, stiffness, damping, inertia)
    try:
        res = step_response(axis, force, duration, law, cfg, _servo(latency_ms, lag_ms))
    except ValueError as e:
        fail(str(e))
    try:
        png = plot_step_response(res, out)
    except OSError as e:
        fail(f"cannot write {out}: {e}")
    if json:
        print_json({**res.to_json(), "plot": str(png)})
        return
    s = res.summary
    u, k = ("rad", 1.0) if axis.startswith("r") else ("mm", 1000.0)
    from rich.table import Table

    tab = Table(
        title=f"Step response: {force:g} {res.unit} on {axis}, {law} (ζ = {s['damping_ratio']:.2f})"
    )
    for c in ("", f"steady state [{u}]", "overshoot [%]", "2% settling [s]"):
        tab.add_column(c, justify="right")
    tab.add_row("F / K", f"{s['expected_deflection'] * k:.4g}", "", "")
    for name in ("ideal", "commanded", "measured"):
        r = s[name]
        tab.add_row(
            name,
            f"{r['steady_state'] * k:.4g}",
            f"{r['overshoot_pct']:.1f}",
            f"{r['settling_time_s']:.3f}",
        )
    console.print(tab)
    console.print(
        f"RMS vs ideal: command {s['rms_commanded_vs_ideal'] * k:.3g} {u}, measured {s['rms_measured_vs_ideal'] * k:.3g} {u}"
    )
    console.print(f"plot: {png}")


@app.command("tracking-error")
def tracking_error_cmd(
    stroke: Annotated[float, typer.Option(help="Stroke of each move along x [m].")] = 0.2,
    move_time: Annotated[float, typer.Option(help="Duration of each minimum-jerk move [s].")] = 1.0,
    lookahead_ms: Annotated[
        float | None,
        typer.Option(help="Look-ahead Δt [ms] for eq. 3 matching (default: latency + lag)."),
    ] = None,
    latency_ms: Annotated[float, typer.Option(help="Servo command latency [ms].")] = 1000
    * _SERVO.latency_s,
    lag_ms: Annotated[float, typer.Option(help="Servo first-order lag [ms].")] = 1000
    * _SERVO.lag_s,
    out: Annotated[Path, typer.Option(help="PNG of the trajectories and errors.")] = Path(
        "reports/tracking-error.png"
    ),
    json: Json = False,
):
    """Max and RMS tracking error on a fast contact-free move: eq. 1 vs eq. 2, look-ahead off/on."""
    from crdagger.reports.control import plot_tracking
    from crdagger.sim.tuning import tracking_error

    servo = _servo(latency_ms, lag_ms)
    try:
        rows, series = tracking_error(
            stroke_m=stroke,
            move_s=move_time,
            lookahead_s=None if lookahead_ms is None else lookahead_ms / 1000.0,
            servo=servo,
        )
    except ValueError as e:
        fail(str(e))
    try:
        png = plot_tracking(rows, series, out)
    except OSError as e:
        fail(f"cannot write {out}: {e}")
    if json:
        print_json(
            {
                "rows": [r.__dict__ for r in rows],
                "peak_speed_m_s": series["peak_speed_m_s"],
                "plot": str(png),
            }
        )
        return
    from rich.table import Table

    tab = Table(
        title=f"Tracking error at peak {series['peak_speed_m_s']:.2f} m/s (latency {latency_ms:g} ms, lag {lag_ms:g} ms)"
    )
    for c in ("law", "look-ahead [ms]", "max [mm]", "RMS [mm]"):
        tab.add_column(c, justify="right")
    for r in rows:
        tab.add_row(
            r.law, f"{r.lookahead_s * 1000:.0f}", f"{r.max_error_mm:.1f}", f"{r.rms_error_mm:.1f}"
        )
    console.print(tab)
    console.print(f"plot: {png}")
