"""Worker functions for the multi-process tests (importable by spawned children)."""

from __future__ import annotations

import os
from pathlib import Path

from crdagger.tracking import RunRef, tracker_for
from crdagger.tracking import tags as T

N_METRICS = 300  # per worker, in batches of 50


def child_run(ref: RunRef, variant: str, seed: int, out_dir: str) -> str:
    """One study child: params, N_METRICS metrics (3 keys x 100 steps), an artifact."""
    tr = tracker_for(ref)
    tr.flush_every = 50
    art = Path(out_dir) / f"{variant}-{seed}.txt"
    art.write_text(f"pid {os.getpid()}\n")
    with tr.run(
        f"{variant}-s{seed}",
        ref.experiment,
        params={"variant": variant, "seed": seed},
        tags={T.VARIANT: variant, T.SEED: seed},
        parent=ref,
    ) as run:
        for step in range(N_METRICS // 3):
            run.log_metrics(
                {"loss": 1.0 / (step + 1), "success": seed + step, "lr": 1e-3}, step=step
            )
        run.log_artifact(art, subdir="notes")
        return run.run_id
