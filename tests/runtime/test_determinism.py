"""Same seeds, same results, bit for bit: digests of every recorded stream of a few fixed-seed
episodes, through the public collection API, on both tasks.

Speed work on the 500 Hz path (robot, controller, human, recording) must not change a single
bit of what an episode records, or stored studies stop being reproducible. The expected
digests were computed on the code before that work; a change that is *meant* to change results
updates them (``python tests/runtime/test_determinism.py`` prints the current ones, in the
arithmetic below).

The last bits of a small matrix product depend on the CPU: OpenBLAS, numpy and torch each pick
SIMD kernels at run time (with or without fused multiply-adds), so the same code gave other
digests on this project's AVX2 machine than on the earlier ones (most likely AVX-512). The episodes therefore run in a subprocess
with every library on its portable kernels (``PORTABLE_ARITHMETIC``): the same bits on any
x86-64 CPU. What the digests guard is the code's own order of operations.

Covered: expert demos, delta corrections with the scripted ``degraded-expert`` and the
simulated human (both tasks), one gear episode with injected sensor faults and latency jitter
(the fault paths of the simulated arm), and one short gear episode of the three-rate policy
stack (a tiny seeded base with a small random residual: the path evaluation spends its time in).
"""

from __future__ import annotations

import json
import os
import platform
import subprocess
import sys
from pathlib import Path

import pytest

from crdagger.runtime.collect import CollectConfig, collect
from crdagger.runtime.episode import RuntimeConfig
from crdagger.sim.robot import FaultInjection
from crdagger.sim.tasks import get_task

PORTABLE_ARITHMETIC = {
    "OPENBLAS_CORETYPE": "Prescott",  # OpenBLAS's SSE3 kernels: no FMA, on every x86-64
    "NPY_DISABLE_CPU_FEATURES": "X86_V3 X86_V4 AVX512_ICL AVX512_SPR",  # numpy's baseline loops
    "ATEN_CPU_CAPABILITY": "default",  # torch's unvectorised kernels
    "MKL_CBWR": "COMPATIBLE",  # MKL, where torch calls it: its CPU-independent paths
    "ONEDNN_MAX_CPU_ISA": "SSE41",  # oneDNN's convolutions (torch's mkldnn): no AVX JIT
    "OMP_NUM_THREADS": "1",  # one thread: no reduction split by the core count
    "MKL_NUM_THREADS": "1",
    "OPENBLAS_NUM_THREADS": "1",
}
"""The environment the digests are computed in (see the module docstring)."""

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

# History: computed on commit 8d4a77a, before the speed work of issue 18, with each machine's
# own kernels; the robot streams of the episodes without a human updated when wrench_contact
# became wrist - handle there too, and the book-flip meta digests when each case recorded its
# books' covers (issue 15). Those digests held on the earlier machines only (most likely AVX-512). Recomputed on
# 7bb50d3 in PORTABLE_ARITHMETIC (session 10: on an AVX2 machine the same code gave other
# digests), so the same bits on any x86-64 CPU; 7bb50d3 had kept every digest of 8d4a77a where
# nothing was meant to change. The stack's digests changed in session 13, when its residual
# got the force window training cuts (tests/runtime/test_stack.py): the other runs kept theirs.
EXPECTED: dict[str, list[dict[str, str]]] = {
    "gear-insert/expert": [
        {
            "buttons": "bcd43db257bff39a",
            "human_wrench": "53074b67fbf51600",
            "obs": "4cb6ddd9fbe2f721",
            "robot": "676e5a38575ac364",
            "meta": "000f7deed758d066",
        },
        {
            "buttons": "bcd43db257bff39a",
            "human_wrench": "0361beb984d86eea",
            "obs": "4f368614c2344715",
            "robot": "e627368d4d15e2b9",
            "meta": "1297839ea2ccfc6d",
        },
    ],
    "gear-insert/delta": [
        {
            "buttons": "2bf299421dc8c56a",
            "human_wrench": "b6f0a9f27b8081af",
            "obs": "bef193774a04db92",
            "robot": "f185bdc3690d44ba",
            "meta": "7aae8fc488fa907f",
        },
        {
            "buttons": "875272f5e926cf0c",
            "human_wrench": "fea590d3541d3a17",
            "obs": "7ea69cf69d9c05de",
            "robot": "c5a1b78ab3150102",
            "meta": "8e04d738f5228034",
        },
    ],
    "gear-insert/delta+faults": [
        {
            "buttons": "759a5ae8d95fa64b",
            "human_wrench": "7f28cb260e0e09aa",
            "obs": "95faf7c8190c8297",
            "robot": "b49dc5d3894e8ed8",
            "meta": "a239d59fbf661e43",
        }
    ],
    "book-flip/expert": [
        {
            "buttons": "bcd43db257bff39a",
            "human_wrench": "f475afce435a6971",
            "obs": "952b0d62e5da30e4",
            "robot": "6b66111b43226d67",
            "meta": "c2a7f9886e93c0e7",
        }
    ],
    "book-flip/delta": [
        {
            "buttons": "d623e8349033e96e",
            "human_wrench": "8517abafe2c58959",
            "obs": "ffc42de1e1b63b28",
            "robot": "ff04d8943ea8099b",
            "meta": "0bddfb8b47338e14",
        }
    ],
    "gear-insert/stack": [
        {
            "base_commands": "9cdec439a62369a8",
            "buttons": "bcd43db257bff39a",
            "human_wrench": "8afe42c6ddd11f70",
            "obs": "a0caeb2bba5a76d0",
            "residual": "3f14e68e6451760b",
            "robot": "39eb23dbaa85dc89",
            "meta": "05b61acfe92a177e",
        }
    ],
}


def _stack_episode(task):
    """2 s of a seeded, untrained base + residual stack (both networks tiny; the residual's
    output layer scaled down so its deltas stay small and the controller never faults)."""
    from rollouts import tiny_stack, tiny_stack_models

    from crdagger.runtime.episode import run_episode

    base, residual = tiny_stack_models(task)
    stack = tiny_stack(base, residual, base_seed=1, residual_seed=4, seed=3)
    case = task.test_case(0)
    return run_episode(task, case, stack, seed=3, config=RuntimeConfig(duration_s=2.0))


def run(label: str) -> list[dict[str, str]]:
    from rollouts import digests

    task_name, mode, episodes, faults = RUNS[label]
    if mode == "stack":
        return [digests(_stack_episode(get_task(task_name)))]
    runtime = RuntimeConfig(faults=FaultInjection.parse(faults) if faults else None)
    cfg = CollectConfig(
        mode=mode, policy="degraded-expert", episodes=episodes, seed=11, runtime=runtime
    )
    recs = []
    collect(get_task(task_name), cfg, on_episode=lambda i, rec: recs.append(rec))
    return [digests(rec) for rec in recs]


@pytest.fixture(scope="module")
def portable_digests() -> dict[str, list[dict[str, str]]]:
    """Every run's digests, computed by this file as a script under ``PORTABLE_ARITHMETIC``."""
    if platform.machine().lower() not in ("x86_64", "amd64"):
        pytest.skip(
            f"the recorded digests are x86-64's portable arithmetic, not {platform.machine()}'s"
        )
    # The script re-executes itself in PORTABLE_ARITHMETIC (see its __main__).
    done = subprocess.run([sys.executable, __file__], capture_output=True, text=True, timeout=900)
    assert done.returncode == 0, done.stderr[-4000:]
    return json.loads(done.stdout)


@pytest.mark.parametrize("label", list(RUNS))
def test_recorded_streams_are_bit_identical_for_the_same_seeds(label, portable_digests):
    assert portable_digests[label] == EXPECTED[label]


if __name__ == "__main__":
    if any(os.environ.get(k) != v for k, v in PORTABLE_ARITHMETIC.items()):
        # Again in the portable arithmetic (the libraries read it when they load).
        tests = str(Path(__file__).resolve().parents[1])
        env = {**os.environ, **PORTABLE_ARITHMETIC, "PYTHONPATH": tests}
        os.execve(sys.executable, [sys.executable, __file__], env)
    print(json.dumps({label: run(label) for label in RUNS}, indent=4))
