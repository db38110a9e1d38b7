"""Same seeds, same results, bit for bit: digests of every recorded stream of a few fixed-seed
episodes, through the public collection API, on both tasks.

Speed work on the 500 Hz path (robot, controller, human, recording) must not change a single
bit of what an episode records, or stored studies stop being reproducible. The expected
digests were computed on the code before that work; a change that is *meant* to change results
updates them (``python tests/runtime/test_determinism.py`` prints the current ones).

Covered: expert demos, delta corrections with the scripted ``degraded-expert`` and the
simulated human (both tasks), one gear episode with injected sensor faults and latency jitter
(the fault paths of the simulated arm), and one short gear episode of the three-rate policy
stack (a tiny seeded base with a small random residual: the path evaluation spends its time in).
"""

from __future__ import annotations

import json

import pytest
from rollouts import digests as _digests
from rollouts import tiny_stack, tiny_stack_models

from crdagger.runtime.collect import CollectConfig, collect
from crdagger.runtime.episode import RuntimeConfig
from crdagger.sim.robot import FaultInjection
from crdagger.sim.tasks import get_task

FAULTS = "spike:0.005,dropout:0.01,jitter-ms:4,seed:3"
# The gear runs are the un-meshed gear: `gear-insert` before issue 14, now
# `gear-insert-nomesh`. Its meta digests changed with that name alone (the recorded task);
# every stream kept its digest.
RUNS = {
    "gear-insert/expert": ("gear-insert-nomesh", "expert", 2, None),
    "gear-insert/delta": ("gear-insert-nomesh", "delta", 2, None),
    "gear-insert/delta+faults": ("gear-insert-nomesh", "delta", 1, FAULTS),
    "book-flip/expert": ("book-flip", "expert", 1, None),
    "book-flip/delta": ("book-flip", "delta", 1, None),
    "gear-insert/stack": ("gear-insert-nomesh", "stack", 1, None),
}

# Computed on commit 8d4a77a, before the speed work of issue 18; the robot streams of the
# episodes without a human updated when wrench_contact became wrist - handle there too
# (only that field changed: every other stream kept its digest). The book-flip meta digests
# changed when each case recorded its books' covers (issue 15: ``case.covers`` in the meta,
# the only difference); every book-flip stream kept its digest.
EXPECTED: dict[str, list[dict[str, str]]] = {
    "gear-insert/expert": [
        {
            "buttons": "bcd43db257bff39a",
            "human_wrench": "53074b67fbf51600",
            "obs": "4cb6ddd9fbe2f721",
            "robot": "1efb472f18b7cbd0",
            "meta": "a894725f7ea512fc",
        },
        {
            "buttons": "bcd43db257bff39a",
            "human_wrench": "0361beb984d86eea",
            "obs": "4f368614c2344715",
            "robot": "9a52738534d6ca87",
            "meta": "8afffe8312c8a989",
        },
    ],
    "gear-insert/delta": [
        {
            "buttons": "2bf299421dc8c56a",
            "human_wrench": "5fc6d57414d7f509",
            "obs": "09af5b84aad669af",
            "robot": "d01fe15ce7efa832",
            "meta": "ede22fb7d14c6c46",
        },
        {
            "buttons": "875272f5e926cf0c",
            "human_wrench": "56f14a7aa7a0e678",
            "obs": "7ce3d0600b4889e8",
            "robot": "a3192bd44559e282",
            "meta": "62d8d687e89c7c2a",
        },
    ],
    "gear-insert/delta+faults": [
        {
            "buttons": "759a5ae8d95fa64b",
            "human_wrench": "04a99466827bb6be",
            "obs": "95faf7c8190c8297",
            "robot": "11941e3fb42b7f83",
            "meta": "5f2bc8063e1b2543",
        }
    ],
    "book-flip/expert": [
        {
            "buttons": "bcd43db257bff39a",
            "human_wrench": "f475afce435a6971",
            "obs": "c0e1e03fffad587b",
            "robot": "af7b7664578767d4",
            "meta": "e5bfa27ba9f8553f",
        }
    ],
    "book-flip/delta": [
        {
            "buttons": "d623e8349033e96e",
            "human_wrench": "06b37fdfc35c3d8a",
            "obs": "ffc42de1e1b63b28",
            "robot": "0ec0ef24e071b8ea",
            "meta": "1f4a475e5cdee45c",
        }
    ],
    "gear-insert/stack": [
        {
            "base_commands": "6a97579deaa1500a",
            "buttons": "bcd43db257bff39a",
            "human_wrench": "8afe42c6ddd11f70",
            "obs": "d82b42a135b890c9",
            "residual": "01ee4c28c0abf6be",
            "robot": "715790c5aa9315f5",
            "meta": "05b61acfe92a177e",
        }
    ],
}


def _stack_episode(task):
    """2 s of a seeded, untrained base + residual stack (both networks tiny; the residual's
    output layer scaled down so its deltas stay small and the controller never faults)."""
    from crdagger.runtime.episode import run_episode

    base, residual = tiny_stack_models(task)
    stack = tiny_stack(base, residual, base_seed=1, residual_seed=4, seed=3)
    case = task.test_case(0)
    return run_episode(task, case, stack, seed=3, config=RuntimeConfig(duration_s=2.0))


def run(label: str) -> list[dict[str, str]]:
    task_name, mode, episodes, faults = RUNS[label]
    if mode == "stack":
        return [_digests(_stack_episode(get_task(task_name)))]
    runtime = RuntimeConfig(faults=FaultInjection.parse(faults) if faults else None)
    cfg = CollectConfig(
        mode=mode, policy="degraded-expert", episodes=episodes, seed=11, runtime=runtime
    )
    recs = []
    collect(get_task(task_name), cfg, on_episode=lambda i, rec: recs.append(rec))
    return [_digests(rec) for rec in recs]


@pytest.mark.parametrize("label", list(RUNS))
def test_recorded_streams_are_bit_identical_for_the_same_seeds(label):
    assert run(label) == EXPECTED[label]


if __name__ == "__main__":
    print(json.dumps({label: run(label) for label in RUNS}, indent=4))
