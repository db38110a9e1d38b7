import numpy as np
import pytest

from crdagger.sim.tasks import TASKS, get_task, task_names


def test_registry_names_and_unknown_task_lists_choices():
    assert task_names() == [
        "gear-insert",
        "book-flip",
        "belt-assembly",
        "gear-insert-nomesh",
        "cable-routing",
    ]
    with pytest.raises(
        KeyError,
        match="valid tasks: gear-insert, book-flip, belt-assembly, gear-insert-nomesh, cable-routing",
    ):
        get_task("peg")


# Each task's number of fixed test cases and stages (the paper's: 20 rollouts and 3 stages for
# gear and book, 32 rollouts and 4 stages for the belt; the meshing gear adds `meshed`).
SIZES = {
    "gear-insert": (20, 4),
    "book-flip": (20, 3),
    "belt-assembly": (32, 4),
    "gear-insert-nomesh": (20, 3),
    "cable-routing": (20, 3),
}


def test_every_registered_task_has_its_sizes_here():
    assert set(SIZES) == set(TASKS)


@pytest.mark.parametrize("name", list(TASKS))
def test_interface_is_complete(name):
    t = get_task(name)
    assert t.description and t.why_position_only_fails and len(t.stages) == SIZES[name][1]
    assert t.obs_dim == sum(w for _, w in t.obs_fields)
    assert t.config.duration_s > 0


@pytest.mark.parametrize("name", list(TASKS))
def test_test_cases_are_fixed_and_fresh_ones_differ(name):
    n = SIZES[name][0]
    a, b = get_task(name).test_cases(), get_task(name).test_cases()
    assert len(a) == n and a == b
    assert [c.index for c in a] == list(range(n))
    assert all(c.split == "test" for c in a)
    fresh = get_task(name).test_cases(case_seed=7)
    assert len(fresh) == n and fresh != a
    assert fresh == get_task(name).test_cases(case_seed=7)
    t = get_task(name)
    with pytest.raises(IndexError, match=f"valid: 0..{n - 1}"):
        t.test_case(n)
    # Metadata round trip: a case rebuilds from its JSON.
    assert t.case_from_json(a[3].to_json()) == a[3]


@pytest.mark.parametrize("name", list(TASKS))
def test_deployment_cases_come_from_the_test_distribution_but_never_replay_it(name):
    t = get_task(name)
    fixed = t.test_cases()
    dep = t.deployment_cases(50, np.random.default_rng(3))
    assert len(dep) == 50 and all(c.split == "deploy" and c.index == -1 for c in dep)
    assert dep == t.deployment_cases(50, np.random.default_rng(3))  # seeded
    assert not {c.seed for c in dep} & {c.seed for c in fixed}  # no evaluation case replayed
    assert len({c.seed for c in dep}) == 50  # 50 distinct cases, not a list cycled
    # every family of the test list, in about its proportion
    fams = {c.family for c in fixed}
    counts = {f: sum(c.family == f for c in dep) for f in fams}
    assert all(abs(k - 50 / len(fams)) <= 0.4 * 50 / len(fams) for k in counts.values()), counts
    assert t.case_from_json(dep[0].to_json()) == dep[0]


def test_gear_test_cases_are_the_papers_shift():
    t = get_task("gear-insert")
    cases = t.test_cases()
    assert len({c.board_xy for c in cases}) == 5  # five base locations
    assert all(c.elevation_m == pytest.approx(0.03) for c in cases)  # board elevated 3 cm
    rng = np.random.default_rng(0)
    train = [t.sample_training_case(rng) for _ in range(20)]
    assert all(c.elevation_m == 0.0 and c.split == "train" for c in train)
    # corrections are collected where the policy is deployed: on the elevated board
    dep = t.deployment_cases(20, rng)
    assert all(c.elevation_m == pytest.approx(0.03) for c in dep)


def test_book_test_families_hold_unseen_books_and_training_does_not():
    from crdagger.sim.tasks.book_flip import BOOKS

    t = get_task("book-flip")
    cases = t.test_cases()
    fams = {}
    for c in cases:
        fams.setdefault(c.family, []).append(c)
    assert sorted(fams) == ["one-book-far", "one-book-near", "two-books-far", "two-books-near"]
    assert all(len(v) == 5 for v in fams.values())
    assert all(len(c.books) == (1 if c.family.startswith("one") else 2) for c in cases)
    assert sum(not BOOKS[b].seen for c in fams["one-book-far"] for b in c.books) == 2
    rng = np.random.default_rng(0)
    train = [t.sample_training_case(rng) for _ in range(30)]
    assert all(BOOKS[b].seen for c in train for b in c.books)
