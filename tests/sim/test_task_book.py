import math

import mujoco
import numpy as np
import pytest

from crdagger.runtime import run_episode
from crdagger.sim.tasks import _script
from crdagger.sim.tasks.book_flip import BOOKS, X_WALL, Z_SHELF, BookFlipTask, BookNoise


@pytest.fixture(scope="module")
def task():
    return BookFlipTask()


def _case(task, books):
    return next(c for c in task.test_cases() if c.books == books)


def _retract_tool(task, ph):
    ph.robot.reset(_script.pose([-0.3, 0.0, 0.4]))


def test_standing_book_is_standing_and_flat_book_is_not(task):
    case = _case(task, ("A",))
    ph = task.make_physics(case)
    task.reset(ph, np.random.default_rng(0))
    _retract_tool(task, ph)
    mujoco.mj_forward(ph.model, ph.data)
    assert not task.is_standing(ph, 0)  # lying flat as reset
    h = task.new_history()
    task.update_history(ph, h)
    assert task.stage_results(ph, h)["standing"] is False
    # Stand it on its end against the wall: rotate so that its near end points up.
    b = BOOKS["A"]
    T = _script.pose(
        [X_WALL - b.t_m / 2 - 1e-4, case.y_m, Z_SHELF + b.h_m / 2 + 1e-4],
        _script.rot_y(math.pi / 2),
    )
    task.set_book_pose(ph, 0, T)
    mujoco.mj_forward(ph.model, ph.data)
    assert task.book_angle(task.book_pose(ph, 0)) == pytest.approx(math.pi / 2)
    assert task.is_standing(ph, 0)
    # And it stays standing on its own for a second of physics.
    for _ in range(500):
        ph.robot.step()
    assert task.is_standing(ph, 0)
    h.reached.update(inserted_under=True, rotated_up=True)
    assert task.stage_results(ph, h) == {
        "inserted_under": True,
        "rotated_up": True,
        "standing": True,
    }
    # Leaning back at 60 degrees is not standing.
    T = _script.pose([X_WALL - 0.06, case.y_m, Z_SHELF + 0.09], _script.rot_y(math.radians(60)))
    task.set_book_pose(ph, 0, T)
    mujoco.mj_forward(ph.model, ph.data)
    assert not task.is_standing(ph, 0)


def test_fork_tip_under_book_counts_as_inserted(task):
    case = _case(task, ("A", "D"))
    ph = task.make_physics(case)
    task.reset(ph, np.random.default_rng(0))
    edge = task.edge_pose(ph, 0)[:3, 3]
    # Tip 5 cm under the bottom book, just below its bottom face.
    ph.robot.reset(_script.pose(edge + [0.05, 0.0, 0.0008]))
    mujoco.mj_forward(ph.model, ph.data)
    h = task.new_history()
    task.update_history(ph, h)
    assert h.reached["inserted_under"]
    # In the gap between the two books: not inserted under the stack.
    ph.robot.reset(_script.pose(edge + [0.05, 0.0, BOOKS["A"].t_m + 0.0008]))
    mujoco.mj_forward(ph.model, ph.data)
    h = task.new_history()
    task.update_history(ph, h)
    assert not h.reached["inserted_under"]


def test_observation_has_no_thickness_and_is_biased(task):
    case = _case(task, ("B", "E"))
    ph = task.make_physics(case)
    rng = np.random.default_rng(0)
    task.reset(ph, rng)
    obs = np.array([task.observe(ph, rng) for _ in range(100)])
    assert obs.shape == (100, 29)
    assert np.all(obs[:, 18] == 1.0) and np.all(obs[:, 28] == 1.0)
    err = obs[:, 9:12].mean(axis=0) - task.edge_pose(ph, 0)[:3, 3]
    np.testing.assert_allclose(err, ph.episode["edge_bias"][0][0], atol=5e-4)
    one = _case(task, ("A",))
    ph1 = task.make_physics(one)
    task.reset(ph1, rng)
    assert np.all(task.observe(ph1, rng)[19:] == 0.0)  # empty second slot


def test_expert_flips_a_thin_unseen_book_with_sane_physics(task):
    case = _case(task, ("D",))
    rec = run_episode(task, case, task.expert(case, np.random.default_rng(0)), seed=0)
    m = rec.meta
    assert m["stage_results"] == {"inserted_under": True, "rotated_up": True, "standing": True}
    assert m["health"]["finite"] and m["health"]["warnings"] == {}
    assert m["health"]["max_penetration_m"] < 3e-3
    assert m["fault"] is None


def test_position_only_retracts_too_early_on_a_thin_book():
    """The paper's second failure mode: rotated up but falls back when the fork retracts."""
    # No height bias, so the insertion succeeds and the thinness alone is what fails.
    task = BookFlipTask(noise=BookNoise(bias_z_m=0.0))
    case = _case(task, ("D",))
    physics = task.make_physics(case)
    rec = run_episode(
        task,
        case,
        task.expert(case, np.random.default_rng(0), source="observed", use_force=False),
        seed=0,
        physics=physics,
    )
    assert rec.meta["stage_results"] == {
        "inserted_under": True,
        "rotated_up": True,
        "standing": False,
    }
    assert task.book_angle(task.book_pose(physics, 0)) < math.radians(75)
