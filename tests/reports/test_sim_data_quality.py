"""The paper's Finding 3 on real simulated episodes (gear insertion, the simulated human): take-over
corrections move the robot faster right after control authority switches, and stray further
from the base demos, than on-policy delta corrections of the same cases."""

from __future__ import annotations

import numpy as np
import pytest

from crdagger.data.store import EpisodeStore

pytest.importorskip("mujoco")


@pytest.fixture(scope="module")
def sim_stores(tmp_path_factory):
    from crdagger.human.corrector import SimulatedHuman
    from crdagger.human.cues import cue_for
    from crdagger.runtime.episode import run_episode
    from crdagger.sim.tasks import get_task

    task = get_task("gear-insert")
    root = tmp_path_factory.mktemp("sim")
    paths = {}
    for mode in ("expert", "delta", "takeover"):
        store = EpisodeStore.create(root / f"{mode}.zarr", task.name)
        with store.writer() as w:
            for k in (2, 3):
                case = task.test_cases()[k]
                if mode == "expert":
                    pol = task.expert(case, np.random.default_rng(k))
                    rec = run_episode(task, case, pol, seed=case.seed, mode="expert")
                else:
                    pol = task.expert(
                        case, np.random.default_rng(1), source="observed", use_force=False
                    )
                    cue = cue_for(task)
                    human = SimulatedHuman(cue, cue.human, mode=mode, seed=0)
                    rec = run_episode(task, case, pol, seed=case.seed, human=human, mode=mode)
                w.append(rec.to_episode())
        paths[mode] = store.path
    return paths


def test_takeover_is_faster_after_the_switch(sim_stores):
    from crdagger.reports.data_quality import velocity_smoothness

    rep = velocity_smoothness(sim_stores["delta"], sim_stores["takeover"])
    ratio = rep.summary["ratio_mean_post_takeover_to_delta"]
    assert ratio["start"] > 2 and ratio["all"] > 1.3  # here ~3.2 and ~1.7
    m = rep.summary["modes"]
    assert m["takeover"]["all"]["p95_post_m_s"] > m["delta"]["all"]["p95_post_m_s"]
    assert m["delta"]["start"]["n_events"] == 2
    rep.close()


def test_takeover_shifts_the_distribution_more(sim_stores):
    from crdagger.reports.data_quality import distribution_shift

    rep = distribution_shift(sim_stores["expert"], sim_stores["delta"], sim_stores["takeover"])
    w = rep.summary["modes"]
    assert w["takeover"]["w1_all_mm"] > w["delta"]["w1_all_mm"]
    rep.close()
