"""Hand-built episodes and stores with known speeds, trajectories and stage results (helpers of
the report tests; fixtures are in conftest.py)."""

from __future__ import annotations

import dataclasses
from pathlib import Path

from crdagger.data.episode import Episode
from crdagger.data.store import EpisodeStore
from crdagger.data.synthetic import synthetic_episode

TASK = "gear-insert"
BASE_SPEED = 0.05  # m/s along world x (synthetic reference velocity)
SPIKE_SPEED = 0.4  # m/s, the take-over jerk right after button-up
DOWN, UP = 1.6, 2.4  # button times [s]
SPIKE_S = (UP - 0.001, UP + 0.299)  # edges between 500 Hz samples: 150 samples t = 2.400..2.698


def with_speed_spike(ep: Episode, t0: float, t1: float, speed: float) -> Episode:
    """``ep`` with the measured tool speed set to ``speed`` [m/s] (along tool x) on [t0, t1)."""
    streams = {k: dict(v) for k, v in ep.streams.items()}
    robot = streams["robot"]
    twist = robot["twist_meas"].copy()
    on = (robot["t"] >= t0) & (robot["t"] < t1)
    twist[on, :3] = [speed, 0.0, 0.0]
    robot["twist_meas"] = twist
    return Episode(meta=ep.meta, streams=streams)


def correction_episode(mode: str, seed: int = 0, spike: bool = False, **kw) -> Episode:
    kw.setdefault("duration_s", 4.0)
    kw.setdefault("correction_s", (DOWN, UP))
    ep = synthetic_episode(task=TASK, correction_mode=mode, seed=seed, **kw)
    return with_speed_spike(ep, *SPIKE_S, SPIKE_SPEED) if spike else ep


def write_store(path: Path, episodes: list[Episode], task: str = TASK) -> Path:
    store = EpisodeStore.create(path, task)
    with store.writer() as w:
        for ep in episodes:
            w.append(ep)
    return path


def eval_episode(policy: str, stages: dict[str, bool], task: str = TASK) -> Episode:
    ep = synthetic_episode(
        task=task,
        correction_mode="none",
        correction_s=None,
        duration_s=0.05,
        success=all(stages.values()),
        stage_results=stages,
        with_base_commands=False,
    )
    ep.meta = dataclasses.replace(ep.meta, policy=policy)
    return ep


def demo_episodes(starts_z=(0.30, 0.31, 0.32), dz: float = 0.0, mode: str = "expert", **kw):
    return [
        synthetic_episode(
            task=TASK,
            correction_mode=mode,
            start_m=(0.4, 0.0, z + dz),
            correction_s=None,
            duration_s=2.0,
            seed=k,
            **kw,
        )
        for k, z in enumerate(starts_z)
    ]


def ws_store(home: Path, kind: str, k: int, episodes: list[Episode]) -> Path:
    """A store named like the workspace's (``<kind>-<stamp>.zarr``), stamp order = ``k``."""
    return write_store(
        home / "data" / "stores" / TASK / f"{kind}-2025010{k}T000000000000Z.zarr", episodes
    )
