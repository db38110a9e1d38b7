"""``crdagger decompose STORE``: correction episodes -> residual training labels."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from crdagger.cli.common import console, fail, print_json, warn


def decompose(
    store: Annotated[Path, typer.Argument(help="Episode store to label.")],
    lookahead_ms: Annotated[
        str,
        typer.Option(
            help="Δt of paper eq. 3 [ms]: the command-to-motion latency, or 'auto' to estimate it "
            "from correction-free frames."
        ),
    ],
    strategy: Annotated[
        str,
        typer.Option(help="zero-label (no-correction frames -> zero residual) or whole-episode."),
    ] = "zero-label",
    wrench_window_s: Annotated[
        float, typer.Option(help="Centred moving-average window on the contact wrench [s].")
    ] = 1.0,
    reference: Annotated[
        str, typer.Option(help="Delta reference: pose_ref (robot stream) or base_commands.")
    ] = "pose_ref",
    out: Annotated[
        Path | None, typer.Option(help="Write a derived store here instead of labelling STORE.")
    ] = None,
    mode: Annotated[
        list[str] | None,
        typer.Option(help="Correction modes that provide training frames (repeatable)."),
    ] = None,
    json: Annotated[
        bool, typer.Option("--json", help="Print machine-readable output only.")
    ] = False,
) -> None:
    """Compute delta-pose and wrench labels, correction segments and onsets.

    Replaces the store's labels atomically (or writes a derived store with --out) and warns
    where the tracking error before a correction exceeds the correction itself.
    """
    from rich.table import Table

    from crdagger.data.decompose import DecomposeConfig, decompose_store, estimate_store_lookahead_s
    from crdagger.data.errors import StoreError

    estimated = None
    try:
        if lookahead_ms == "auto":
            estimated = estimate_store_lookahead_s(store)
            la = estimated["lookahead_s"] * 1000.0
        else:
            try:
                la = float(lookahead_ms)
            except ValueError:
                fail(
                    f"--lookahead-ms must be a number of milliseconds or 'auto', got {lookahead_ms!r}"
                )
        kw = {"modes": tuple(mode)} if mode else {}
        cfg = DecomposeConfig(
            lookahead_ms=la,
            strategy=strategy,  # type: ignore[arg-type]
            wrench_window_s=wrench_window_s,
            reference=reference,  # type: ignore[arg-type]
            **kw,
        )
        on_warning = None if json else (lambda w: warn(w))
        report = decompose_store(store, cfg, out=out, on_warning=on_warning)
    except (StoreError, ValueError) as e:
        fail(str(e))
    if json:
        print_json({**report.to_json(), "estimated_lookahead": estimated})
        return
    if estimated is not None:
        console.print(
            f"estimated look-ahead {la:.0f} ms (mean tracking error {estimated['error_mm']:.2f} mm "
            f"over {estimated['episodes']} episodes)"
        )
    for note in report.notes:
        warn(note, label="note:")
    table = Table(title=f"labels {report.run_id} in {report.store}")
    for col in ("episodes", "frames", "train", "correction", "zero-label", "segments", "warnings"):
        table.add_column(col, justify="right")
    table.add_row(
        str(report.episodes),
        str(report.frames),
        str(report.train_frames),
        str(report.correction_frames),
        str(report.zero_label_frames),
        str(report.segments),
        str(len(report.warnings)),
    )
    console.print(table)
