"""The simulated human's belt cue (missed slotting at the big pulley)."""

import numpy as np

from crdagger.human.corrector import SimulatedHuman
from crdagger.human.cues import cue_for
from crdagger.runtime.episode import run_episode
from crdagger.sim.tasks.belt_assembly import BeltAssemblyTask, BeltNoise


def _run(task, index, human):
    case = task.test_case(index)
    pol = task.expert(
        case, np.random.default_rng(case.seed + 1), source="observed", use_force=False
    )
    h = None
    if human:
        cue = cue_for(task)
        h = SimulatedHuman(cue, cue.human, mode="delta", seed=0)
    return run_episode(task, case, pol, seed=index, human=h, mode="delta" if human else "none").meta


def test_a_delta_correction_lifts_a_belt_held_too_low_into_the_slot():
    # Case 8's big-groove height estimate with a 6 mm (σ) bias: 12.7 mm too low, past the
    # ~8 mm the slot tolerates (the task's docstring). Alone, the stand-in slots the belt at
    # the base and never tightens it; the human lifts it to the slot and keeps it there.
    task = BeltAssemblyTask(noise=BeltNoise(bias_z_m=0.006))
    alone = _run(task, 8, human=False)
    assert alone["stage_results"]["slotted_on_big_pulley"]
    assert not alone["stage_results"]["tightened"]
    helped = _run(task, 8, human=True)
    assert helped["stage_results"]["tightened"]
    assert [c["reason"] for c in helped["corrections"]] == ["belt-off-slot"]


def test_the_belt_cue_leaves_a_belt_within_the_slots_tolerance_alone():
    # Case 5: estimate 3.1 mm too high, the fingertip up to ~7 mm over the groove centre.
    meta = _run(BeltAssemblyTask(), 5, human=True)
    assert meta["success"] and meta["corrections"] == []
