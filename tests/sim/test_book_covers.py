"""The paper's visual variations (issue 15 item 4): book-flip's test books wear covers no demo
book wears, decided by each case's own seed and stored in its JSON; a cover is appearance only
(the same case under two covers records bit-identical streams, a rendered frame differs); a case
stored before covers existed loads with the old covers. The cable's per-case colour reaches its
scene and the wrist camera's frame.

Real MuJoCo throughout; the rendering tests are skipped only where no offscreen GL context can
be created (MUJOCO_GL=egl or osmesa)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from rollouts import digests

from crdagger.runtime.episode import RuntimeConfig, run_episode
from crdagger.sim.camera import WristCamera
from crdagger.sim.tasks import get_task
from crdagger.sim.tasks.book_flip import (
    COVERS,
    DEFAULT_COVERS,
    TEST_COVERS,
    TRAIN_COVERS,
    BookCase,
    draw_covers,
)


@pytest.fixture(scope="module")
def book():
    return get_task("book-flip")


def _physics(task, case):
    import mujoco

    p = task.make_physics(case)
    task.reset(p, np.random.default_rng(0))
    mujoco.mj_forward(p.model, p.data)
    return p


def _frame(task, case) -> np.ndarray:
    p = _physics(task, case)
    return WristCamera(p, task.config.camera, seed=0).render().astype(int)


def test_test_covers_are_never_training_covers(book):
    assert not set(TRAIN_COVERS) & set(TEST_COVERS)
    assert not {c.rgba for c in TRAIN_COVERS.values()} & {c.rgba for c in TEST_COVERS.values()}
    tests = book.test_cases()
    assert all(len(c.covers) == len(c.books) for c in tests)
    assert {x for c in tests for x in c.covers} <= set(TEST_COVERS)
    rng = np.random.default_rng(0)
    train = [book.sample_training_case(rng) for _ in range(60)]
    used = {x for c in train for x in c.covers}
    assert used <= set(TRAIN_COVERS) and len(used) == len(TRAIN_COVERS)  # every demo cover used
    deploy = book.deployment_cases(10, np.random.default_rng(1))
    assert {x for c in deploy for x in c.covers} <= set(TEST_COVERS)
    # two books on one stack never share a cover (the camera can tell them apart)
    assert all(len(set(c.covers)) == len(c.covers) for c in tests + train)


def test_covers_are_decided_by_the_case_seed(book):
    again = get_task("book-flip").test_cases()
    assert [c.covers for c in again] == [c.covers for c in book.test_cases()]
    c = book.test_case(12)
    assert c.covers == draw_covers(c.seed, "test", len(c.books))
    seeds = range(200)
    draws = {draw_covers(s, "test", 1) for s in seeds}
    assert len(draws) == len(TEST_COVERS)  # the seed spreads them over the whole palette


def test_covers_round_trip_through_json_and_old_cases_load_with_the_old_covers(book):
    c = book.test_case(10)  # two books
    d = c.to_json()
    assert d["covers"] == list(c.covers)
    assert book.case_from_json(d) == c
    old = {k: v for k, v in d.items() if k != "covers"}  # stored before covers existed
    legacy = book.case_from_json(old)
    assert legacy.covers == ()
    assert legacy.book_covers == [COVERS[n] for n in DEFAULT_COVERS]
    p = _physics(book, legacy)
    import mujoco

    rgba = [
        p.model.geom_rgba[mujoco.mj_name2id(p.model, mujoco.mjtObj.mjOBJ_GEOM, f"book{k}_geom")]
        for k in range(2)
    ]
    np.testing.assert_allclose(rgba, [[0.7, 0.2, 0.2, 1.0], [0.2, 0.3, 0.7, 1.0]])  # as before


def test_an_unknown_or_miscounted_cover_is_refused_naming_the_valid_ones():
    with pytest.raises(ValueError, match="give one per book from red, blue"):
        BookCase(index=0, seed=0, split="test", books=("A",), covers=("gold",))
    with pytest.raises(ValueError, match="give one per book"):
        BookCase(index=0, seed=0, split="test", books=("A", "D"), covers=("yellow",))


def _covered(book):
    plain = dataclasses.replace(book.test_case(10), covers=("red", "white"))
    return plain, dataclasses.replace(plain, covers=("teal-checker", "pink-gradient"))


def test_a_cover_changes_no_physics(book):  # no GL needed: the physics half holds everywhere
    runs = []
    for case in _covered(book):
        expert = book.expert(case, np.random.default_rng(1))
        rec = run_episode(book, case, expert, seed=3, config=RuntimeConfig(duration_s=0.5))
        runs.append({k: v for k, v in digests(rec).items() if k != "meta"})
    assert runs[0] == runs[1]  # every recorded stream, bit for bit
    assert "robot" in runs[0]


def test_a_cover_changes_a_rendered_frame(book, gl):
    plain, textured = _covered(book)
    a, b = _frame(book, plain), _frame(book, textured)
    assert a.shape == b.shape == (96, 96, 3)
    changed = np.abs(a - b).max(axis=2) > 20
    assert changed.mean() > 0.01, "the covers are not in view"
    assert changed.mean() < 0.6, "more than the books changed"


def test_the_cable_colour_reaches_the_scene_and_the_frame(gl):
    cable = get_task("cable-routing")
    white = cable.test_case(0)
    green = dataclasses.replace(white, rgba=(0.15, 0.65, 0.25, 1.0))
    p = _physics(cable, white)
    np.testing.assert_allclose(p.model.flex_rgba[0], white.rgba, atol=1e-6)
    a, b = _frame(cable, white), _frame(cable, green)
    assert (np.abs(a - b).max(axis=2) > 20).mean() > 0.005, "the cable is not in view"
