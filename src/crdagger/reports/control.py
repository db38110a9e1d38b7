"""Figures for the controller tuning tools."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_step_response(res, out: Path) -> Path:
    """Commanded and measured displacement against the ideal spring-mass-damper."""
    plt = _pyplot()
    rot = res.axis.startswith("r")
    scale, unit = (1.0, "rad") if rot else (1000.0, "mm")
    fig, ax = plt.subplots(figsize=(7, 4), constrained_layout=True)
    ax.plot(res.t_s, res.ideal * scale, "k--", lw=2, label="ideal  M x'' + D x' + K x = F")
    ax.plot(res.t_s, res.commanded * scale, lw=1.5, label="controller command")
    ax.plot(res.t_s, res.measured * scale, lw=1.5, label="measured TCP (servo latency + lag)")
    ax.axhline(res.expected_deflection * scale, color="gray", lw=0.8, ls=":", label="F / K")
    s = res.summary
    ax.set(
        xlabel="time [s]",
        ylabel=f"displacement along {res.axis} [{unit}]",
        title=(
            f"Step response, {res.law}, {res.magnitude:g} {res.unit} on {res.axis}: "
            f"K={s['stiffness']:g} D={s['damping']:g} M={s['inertia']:g} (ζ={s['damping_ratio']:.2f})"
        ),
    )
    ax.title.set_fontsize(9)
    ax.grid(alpha=0.3)
    ax.legend(loc="lower right", fontsize=8)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=120)
    plt.close(fig)
    return out


def plot_tracking(rows, series: dict, out: Path) -> Path:
    """Reference vs measured x for eq. 1 / eq. 2, and the error table as bars."""
    plt = _pyplot()
    fig, (a0, a1) = plt.subplots(
        1, 2, figsize=(11, 4), constrained_layout=True, width_ratios=[2, 1]
    )
    t = series["t_s"]
    a0.plot(t, series["reference_x"] * 1000, "k--", lw=2, label="reference")
    for law in ("eq1", "eq2"):
        a0.plot(t, series[f"measured_x_{law}"] * 1000, lw=1.3, label=f"measured, {law}")
    a0.set(
        xlabel="time [s]",
        ylabel="x [mm]",
        title=f"Fast reference (peak {series['peak_speed_m_s']:.2f} m/s)",
    )
    a0.grid(alpha=0.3)
    a0.legend(fontsize=8)
    labels = [
        f"{r.law}\n{'look-ahead ' + format(r.lookahead_s * 1000, '.0f') + ' ms' if r.lookahead_s else 'no look-ahead'}"
        for r in rows
    ]
    x = np.arange(len(rows))
    a1.bar(x - 0.2, [r.max_error_mm for r in rows], 0.4, label="max")
    a1.bar(x + 0.2, [r.rms_error_mm for r in rows], 0.4, label="RMS")
    a1.set_xticks(x, labels, fontsize=7)
    a1.set(ylabel="tracking error [mm]", title="Tracking error")
    a1.grid(alpha=0.3, axis="y")
    a1.legend(fontsize=8)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=120)
    plt.close(fig)
    return out
