"""The simulated human's belt cue (missed slotting at the big pulley)."""

import numpy as np

from crdagger.human.corrector import SimulatedHuman
from crdagger.human.cues import cue_for
from crdagger.runtime.episode import run_episode
from crdagger.sim.tasks.belt_assembly import BeltAssemblyTask, BeltNoise


def _run(task, index, human, meta_only=True):
    case = task.test_case(index)
    pol = task.expert(
        case, np.random.default_rng(case.seed + 1), source="observed", use_force=False
    )
    h = None
    if human:
        cue = cue_for(task)
        h = SimulatedHuman(cue, cue.human, mode="delta", seed=0)
    rec = run_episode(task, case, pol, seed=index, human=h, mode="delta" if human else "none")
    return rec.meta if meta_only else rec


def test_a_delta_correction_lifts_a_belt_held_too_low_toward_the_slot():
    # Case 8's big-groove height estimate with a 6 mm (σ) bias: 12.7 mm too low, past the
    # ~8 mm the slot tolerates (the task's docstring). Alone, the stand-in slots the belt at
    # the base and never tightens it; the human sees the belt off the slot and lifts it.
    # Whether the lifted belt then tightens is decided by the last bits of the belt's contact
    # physics (it did on an AVX-512 machine, not on an AVX2 one: the lift is ~4 mm of the
    # 12.7, the handle's cap against the arm's stiffness), so the test holds the lift itself.
    task = BeltAssemblyTask(noise=BeltNoise(bias_z_m=0.006))
    alone = _run(task, 8, human=False, meta_only=False)
    assert alone.meta["stage_results"]["slotted_on_big_pulley"]
    assert not alone.meta["stage_results"]["tightened"]
    helped = _run(task, 8, human=True, meta_only=False)
    (c,) = helped.meta["corrections"]
    assert c["reason"] == "belt-off-slot"
    n = min(len(alone.streams["robot"]["t"]), len(helped.streams["robot"]["t"]))
    t = helped.streams["robot"]["t"][:n]  # both episodes tick alike: the same times
    # The first 2 s of the push, after the hand's reaction (later the stand-in's own tightening
    # pull lifts the unhelped belt too).
    during = (t >= c["start_s"] + 0.3) & (t <= min(c["end_s"], c["start_s"] + 2.3))
    lift = helped.streams["robot"]["pose_meas"][:n, 2] - alone.streams["robot"]["pose_meas"][:n, 2]
    assert lift[during].min() > 0.001  # the tool held higher all along (2.2-4.3 mm measured)
    assert helped.meta["stage_results"]["slotted_on_big_pulley"]


def test_the_belt_cue_leaves_a_belt_within_the_slots_tolerance_alone():
    # Case 5: estimate 3.1 mm too high, the fingertip up to ~7 mm over the groove centre.
    meta = _run(BeltAssemblyTask(), 5, human=True)
    assert meta["success"] and meta["corrections"] == []
