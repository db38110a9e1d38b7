"""What a residual commands while the gear is on the axis (docs/training.md, look-ahead study).

    python experiments/analysis/residual_on_axis.py data/ablations/update-method-gear-insert-<utc>

For every evaluation store of the study with a ``residual`` stream: of the rollouts that
started on the axis, how many stalled there (not fully seated), and, over the residual's
outputs while the bore is 1–11.5 mm down the axis, the mean lateral and vertical delta of its
first frame and its target force along world z (rotated to world with the measured pose).
A post-hoc reading of stored rollouts: it uses the case's true board height, never a policy.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

from crdagger import geometry
from crdagger.data.store import EpisodeStore
from crdagger.sim.tasks.gear_insert import AXIS_HEIGHT, BOARD_TOP


def on_axis_frames(store: EpisodeStore) -> dict[str, object]:
    """Counts and per-frame arrays (lateral, dz [m]; target fz [N]) over the on-axis frames."""
    started = stalled = 0
    lateral, dz, fz = [], [], []
    for i in store.episode_ids:
        meta = store.meta(i)
        if not meta.stage_results.get("started_on_axis"):
            continue
        started += 1
        stalled += not meta.stage_results["fully_seated"]
        robot, res = store.read(i, "robot"), store.read(i, "residual")
        tip_z = BOARD_TOP + meta.extra["case"]["elevation_m"] + AXIS_HEIGHT
        k = np.searchsorted(robot["t"], res["t"]).clip(0, len(robot["t"]) - 1)
        R = geometry.pose7_to_matrix(robot["pose_meas"][k])[:, :3, :3]
        depth = robot["pose_meas"][k, 2] - tip_z
        on = (depth < -0.001) & (depth > -(AXIS_HEIGHT - 0.0005))
        delta = np.einsum("nij,nj->ni", R, res["action"][:, 0, :3])[on]
        force = np.einsum("nij,nj->ni", R, res["action"][:, 0, 9:12])[on]
        lateral.append(np.linalg.norm(delta[:, :2], axis=1))
        dz.append(delta[:, 2])
        fz.append(force[:, 2])
    return {"started": started, "stalled": stalled, "lateral": lateral, "dz": dz, "fz": fz}


def _line(name: str, parts: list[dict[str, object]]) -> str:
    cat = lambda key: np.concatenate([a for p in parts for a in p[key]] or [np.full(1, np.nan)])  # noqa: E731
    started = sum(p["started"] for p in parts)
    stalled = sum(p["stalled"] for p in parts)
    return (
        f"{name:28s} started {started:2d} stalled {stalled:2d} | on the axis: lateral "
        f"{np.mean(cat('lateral')) * 1e3:.2f} mm, dz {np.mean(cat('dz')) * 1e3:+.2f} mm, "
        f"target Fz {np.mean(cat('fz')):+.2f} N"
    )


def main(study_dir: str) -> None:
    arms: dict[str, list[dict[str, object]]] = {}
    for path in sorted(Path(study_dir, "evals").glob("*.zarr")):
        store = EpisodeStore.open(path)
        if not store.episode_ids or "residual" not in store.streams(store.episode_ids[0]):
            continue
        frames = on_axis_frames(store)
        print(_line(path.stem, [frames]))
        arms.setdefault(path.stem.rsplit("-s", 1)[0], []).append(frames)
    for arm, parts in arms.items():
        print(_line(f"{arm} (pooled)", parts))


if __name__ == "__main__":
    if len(sys.argv) != 2:
        sys.exit(__doc__)
    main(sys.argv[1])
