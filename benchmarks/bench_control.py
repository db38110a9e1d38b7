"""Performance of the 500 Hz path, as ratios to its budgets (DESIGN.md §6).

    python benchmarks/bench_control.py

Prints, for the admittance step alone and for the closed simulated step (servo + physics +
sensors + controller), the time per step as a fraction of the 2 ms real-time budget (target
≤ 1% for the admittance step), the real-time factor (target ≥ 20x), and the closed step's
throughput as a ratio to raw ``mj_step`` on the same scene (target ≥ 50%).
``compiled_kernels`` is 1 where the compiled kernels ran (``crdagger._native``), 0 where the
Python references did (not built, or ``CRDAGGER_PURE_PYTHON=1``).
"""

from __future__ import annotations

import json
import sys

import mujoco
import numpy as np
from timing import best_of

from crdagger import native
from crdagger.control import AdmittanceController
from crdagger.sim.robot import SimRobot
from crdagger.sim.scene import SceneSpec, build_model

BUDGET_S = 0.002
TABLE = '<geom name="table" type="box" pos="0 0 0.18" size="0.3 0.3 0.02"/>'


def main() -> dict:
    T0 = np.eye(4)
    T0[2, 3] = 0.21
    ref = T0.copy()
    ref[2, 3] = 0.2  # pressing lightly on the table: contacts active, like a task
    w = np.array([0.5, -0.3, 4.0, 0.01, -0.02, 0.0])
    w_ref = np.array([0, 0, 2.0, 0, 0, 0])

    ctrl = AdmittanceController()
    ctrl.reset(T0)

    def admittance(n):
        for _ in range(n):
            ctrl.step(ref, w, w_ref)

    model = build_model(SceneSpec(world_xml=TABLE))
    robot = SimRobot(model)
    robot.reset(T0)
    loop = AdmittanceController()
    loop.reset(T0)

    def closed(n):
        for _ in range(n):
            robot.command(loop.step(ref, robot.wrist_wrench(), w_ref))
            robot.step()
            robot.tcp_pose()

    closed(500)  # settle into contact
    data = robot.data

    def raw(n):
        for _ in range(n):
            mujoco.mj_step(model, data)

    t_adm = best_of(admittance, 5000)
    t_closed = best_of(closed, 2000)
    t_raw = best_of(raw, 5000)
    res = {
        "admittance_step_us": t_adm * 1e6,
        "admittance_fraction_of_2ms_budget": t_adm / BUDGET_S,
        "admittance_ratio_to_1pct_target": (t_adm / BUDGET_S) / 0.01,
        "closed_step_us": t_closed * 1e6,
        "closed_fraction_of_2ms_budget": t_closed / BUDGET_S,
        "closed_real_time_factor": BUDGET_S / t_closed,
        "closed_rtf_ratio_to_20x_target": (BUDGET_S / t_closed) / 20.0,
        "raw_mj_step_us": t_raw * 1e6,
        "closed_throughput_ratio_to_raw_mj_step": t_raw / t_closed,
        "closed_vs_raw_ratio_to_50pct_target": (t_raw / t_closed) / 0.5,
        "contacts_active": int(data.ncon),
        "compiled_kernels": int(native.active()),
    }
    return res


if __name__ == "__main__":
    out = main()
    if "--json" in sys.argv:
        print(json.dumps(out, indent=2))
    else:
        for k, v in out.items():
            print(f"{k:42s} {v:10.4g}")
