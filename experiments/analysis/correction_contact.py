"""Where the human's corrections happen: in the air or in contact (docs/training.md).

    python experiments/analysis/correction_contact.py data/stores/<task>/corrections-<utc>.zarr

For every correction recorded in the store's episode metadata (delta and whole-episode kinds
apart): whether the tool touched anything (contact force over 1 N) in the 50 ms before the
onset, the share of corrected frames in contact, and when contact first came after the onset.
"""

from __future__ import annotations

import sys

import numpy as np

from crdagger.data.store import EpisodeStore

CONTACT_N = 1.0


def main(path: str) -> None:
    store = EpisodeStore.open(path)
    rows: dict[str, list[tuple[float, float, float]]] = {"delta": [], "whole-episode": []}
    for i in store.episode_ids:
        meta = store.meta(i)
        robot = store.read(i, "robot")
        t, force = robot["t"], np.linalg.norm(robot["wrench_contact"][:, :3], axis=1)
        kind = "whole-episode" if meta.whole_episode_correction else "delta"
        for c in meta.extra.get("corrections", []):
            a, b = np.searchsorted(t, [c["start_s"], c["end_s"]])
            touching = force[a:b] > CONTACT_N
            first = float(t[a + np.argmax(touching)] - t[a]) if touching.any() else np.nan
            before = force[max(a - int(0.05 / (t[1] - t[0])), 0) : a + 1].max()
            rows[kind].append((float(before > CONTACT_N), float(touching.mean()), first))
    if not any(rows.values()):
        print(f"no corrections recorded in {path}")
    for kind, r in rows.items():
        if not r:
            continue
        x = np.array(r)
        came = x[np.isfinite(x[:, 2]), 2]
        first = f"median {np.median(came):.2f} s" if len(came) else "-"
        print(
            f"{kind:13s} {len(x):3d} corrections | in contact at onset {x[:, 0].mean():.0%} | "
            f"corrected frames in contact {x[:, 1].mean():.0%} | first contact after onset "
            f"{first}, never {np.isnan(x[:, 2]).mean():.0%}"
        )


if __name__ == "__main__":
    if len(sys.argv) != 2:
        sys.exit(__doc__)
    main(sys.argv[1])
