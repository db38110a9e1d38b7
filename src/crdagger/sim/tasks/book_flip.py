"""book-flip: slide a fork under one or two books lying on a shelf, rotate them up and push
them against the wall so they stand on their own (paper §5.1, Fig. 3; 4 test cases × 5).

Geometry and why (DESIGN.md §8, measured on prototypes of this task):

- Books lie flat with their far end 0.5 mm from the wall (a 4 cm gap let the wedge shove the book
  instead of sliding under it). Each has a 2 mm bevel on its near bottom edge (without it the fork
  jammed even with perfect perception) and is a convex mesh on a free joint.
- The fork is a 1.6 mm plate, 10 cm long, 6 cm wide, approached 10° nose down, so its leading
  edge (1.6 mm tall) meets the 2 mm bevel and wedges under.
- Test cases (20): one book far from the shelf's open end, one book near it (1-3 cm), two stacked
  books far, two near; 3 seen + 2 unseen books per single-book family, seen/unseen combinations
  for the two-book families. Unseen books are *thin* (8-12 mm, lighter); training cases use the
  three seen books (26-34 mm) only, far from the edge. "Near the edge" is read as near the
  shelf's open (lateral) end: a placement outside the training range, physically the same.
- Friction: 0.3 everywhere (scene default) except the fork, a polished steel blade: 0.1 with
  ``priority=1`` (MuJoCo otherwise takes the larger coefficient of a pair). With 0.3 a fork
  that hit a book's side while rotating lifted its near end by friction alone (20 N × 0.3 > half
  the book's weight) and slid under it even 8 mm too high, hiding the paper's failure mode.

Why the paper's two failure modes are reachable (and why force fixes them):

- "Inserting too high": the fork height comes from the book's edge estimate, biased per episode by
  N(0, 6 mm) in z. Measured here: 3 mm too high still inserts, 5 mm fails (the prototype's
  threshold was ~3.9 mm): it then hits the book's side (a large force along the fork), which a
  force-aware policy reads as "back off, lower, retry". Calibration (session 2): the paper's base
  sees RGB only and lists "inserting too high" as its first common failure. With σ = 4 mm the
  position-only stand-in (``--policy degraded-expert``, 20 fixed test cases, seed 0) failed 6/20,
  only 1 of them a missed insertion, 70% success — above the paper's regime (base 40%) and
  missing one of its two failure modes; with σ = 6 mm it fails 9/20, 5 missed insertions and
  4 thin books falling back, 55%. The value was chosen on that stand-in alone, before any
  residual or baseline ran on it. A diffusion base trained on 150 expert demos does better on
  insertion than the stand-in (65%: 3 missed insertions, 4 thin books falling back): the shelf
  height is the same in every case, so a learned policy can lean on it instead of the biased
  edge estimate. The shelf was deliberately not randomised to push the base down: the paper's
  shelf is fixed too.
- "Retracting too early": nothing in the observation gives a book's *thickness* (a pose estimate
  has none); a position-only policy reproduces the push endpoint of its seen-book demos
  (``NOMINAL_THICKNESS`` per book). A thin book is then pushed ~(30 - t) mm short, stays leaning on
  the fork below its tipping angle (atan(H/t) ~ 87°), and falls back when the fork retracts. The
  prototype found exactly this for books under ~14 mm; a force-aware push ("until the book
  presses back") makes them stand. Seen and heavier books are past tipping either way.

Covers (what the wrist camera sees, ``--obs image``; paper §5.1: the book flip is tested on
books the base never saw, so their covers are unseen too). Each case stores its books' covers by
name (``covers``, bottom first, like the cable's ``rgba``): a base colour, and for some a MuJoCo
builtin texture (checker, gradient) in a second colour. Training cases draw them from
``TRAIN_COVERS``, test cases (and the deployment cases drawn from the test distribution) from
``TEST_COVERS``, a disjoint set: no test cover is ever seen in a demo, also on the seen books.
The draw is seeded by the case's own seed in a stream of its own (``COVER_STREAM``), so it
draws nothing from the case sampler: every case keeps the placements, seeds and perception
biases it had before covers existed, and all methods meet the same covers on the same test
case. A cover is appearance only: rgba, textures and materials do not enter MuJoCo's dynamics
(tested: the same case under two covers records bit-identical robot streams). A case recorded
before covers existed has none stored and wears the old covers (red bottom, blue top).

Observation (``obs_fields``, 29 floats): ``tool_pose9`` (9; measured TCP pose, 0.1 mm / 1 mrad
noise) and, per book slot (bottom book first; a missing second book is all zeros),
``bookK_edge_pose9`` (9; the frame at the centre of the book's near bottom edge, axes of the
book: x toward its far end, z its top normal; per-episode bias N(0, 3 mm) in x, y, N(0, 6 mm) in z and 1°
in orientation, per-frame noise 1 mm / 0.5°) and ``bookK_present`` (1).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np

from crdagger import geometry
from crdagger.control.so3 import exp_so3
from crdagger.sim.scene import SceneSpec, ToolSpec
from crdagger.sim.tasks import _script
from crdagger.sim.tasks.base import (
    Case,
    EstimateSource,
    PerceptionNoise,
    Policy,
    StageHistory,
    Task,
    TaskConfig,
    TaskPhysics,
    TrainingDefaults,
)

Z_SHELF = 0.10
"""Shelf surface height [m]."""
X_WALL = 0.12
"""x of the wall's front face [m]; books lie along +x toward it."""
SHELF_END_Y = 0.40
"""The shelf's open end (y) [m]."""
WALL_GAP = 0.0005
BEVEL = 0.002
FORK_LENGTH = 0.10
FORK_HALF_WIDTH = 0.03
FORK_THICKNESS = 0.0016
FORK_DROP = 0.03
"""Wrist sensor -> fork plate (the stem) [m]."""
NOSE_DOWN = math.radians(10.0)
INSERT_DEPTH = 0.06
"""How far the fork tip goes under the book's near edge [m]."""
NOMINAL_THICKNESS = 0.030
"""Mean thickness of the seen (training) books: what a position-only policy assumes."""


@dataclass(frozen=True)
class BookSpec:
    """A book: length ``h_m`` (along the flip direction = its standing height), width ``w_m``,
    thickness ``t_m`` [m], mass [kg], and whether training demos saw it."""

    h_m: float
    w_m: float
    t_m: float
    mass_kg: float
    seen: bool

    @property
    def tipping_angle_rad(self) -> float:
        """Rotation past which a book on its edge falls toward the wall by itself."""
        return math.atan2(self.h_m, self.t_m)


BOOKS: dict[str, BookSpec] = {
    "A": BookSpec(0.20, 0.15, 0.030, 0.50, True),
    "B": BookSpec(0.22, 0.16, 0.026, 0.60, True),
    "C": BookSpec(0.19, 0.14, 0.034, 0.55, True),
    "D": BookSpec(0.20, 0.14, 0.010, 0.25, False),
    "E": BookSpec(0.21, 0.15, 0.012, 0.30, False),
    "F": BookSpec(0.18, 0.13, 0.008, 0.20, False),
}
SEEN = ("A", "B", "C")

FAMILIES: dict[str, tuple[tuple[str, ...], ...]] = {
    "one-book-far": (("A",), ("B",), ("C",), ("D",), ("E",)),
    "one-book-near": (("A",), ("B",), ("C",), ("D",), ("F",)),
    "two-books-far": (("A", "D"), ("B", "E"), ("C", "F"), ("A", "C"), ("E", "D")),
    "two-books-near": (("B", "D"), ("C", "E"), ("A", "F"), ("B", "A"), ("F", "D")),
}
"""Test-case families (the paper's four), five cases each: books bottom to top."""


@dataclass(frozen=True)
class Cover:
    """A book cover: its colour ``rgba`` and a MuJoCo builtin texture ``pattern`` (``plain``:
    none; ``checker``, ``gradient``) between ``rgba`` and ``rgba2``."""

    rgba: tuple[float, float, float, float]
    pattern: str = "plain"
    rgba2: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 1.0)


TRAIN_COVERS: dict[str, Cover] = {
    "red": Cover((0.7, 0.2, 0.2, 1.0)),
    "blue": Cover((0.2, 0.3, 0.7, 1.0)),
    "dark-green": Cover((0.15, 0.4, 0.22, 1.0)),
    "brown-checker": Cover((0.45, 0.3, 0.18, 1.0), "checker", (0.28, 0.18, 0.1, 1.0)),
}
"""The covers of the demo books (the first two: the covers of every case before covers were
stored, ``DEFAULT_COVERS``)."""
TEST_COVERS: dict[str, Cover] = {
    "yellow": Cover((0.9, 0.8, 0.2, 1.0)),
    "white": Cover((0.9, 0.9, 0.86, 1.0)),
    "teal-checker": Cover((0.1, 0.6, 0.6, 1.0), "checker", (0.9, 0.9, 0.86, 1.0)),
    "pink-gradient": Cover((0.95, 0.5, 0.7, 1.0), "gradient", (0.35, 0.1, 0.4, 1.0)),
}
"""The covers of the test books: none of them is a demo cover."""
COVERS: dict[str, Cover] = {**TRAIN_COVERS, **TEST_COVERS}
DEFAULT_COVERS = ("red", "blue")
"""Bottom and top book of a case stored without covers (recorded before they existed)."""
COVER_STREAM = 0xB00C
"""Seeds the cover draw beside the case's seed, apart from every other draw of the case."""


def draw_covers(seed: int, split: str, n: int) -> tuple[str, ...]:
    """``n`` distinct covers, bottom book first, for a case of ``seed`` and ``split``: test
    and deployment cases from :data:`TEST_COVERS`, training cases from :data:`TRAIN_COVERS`."""
    palette = TRAIN_COVERS if split == "train" else TEST_COVERS
    rng = np.random.default_rng([seed, COVER_STREAM])
    return tuple(str(c) for c in rng.choice(list(palette), size=n, replace=False))


@dataclass(frozen=True)
class BookCase(Case):
    """Attributes (beyond :class:`Case`): ``books`` (names, bottom first), ``y_m`` (stack centre
    along the wall), ``start_offset_m`` (TCP start offset from its nominal spot), ``covers``
    (each book's cover, a name in :data:`COVERS`; empty: :data:`DEFAULT_COVERS`)."""

    books: tuple[str, ...] = ("A",)
    y_m: float = 0.0
    start_offset_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    covers: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        bad = [c for c in self.covers if c not in COVERS]
        if bad or (self.covers and len(self.covers) != len(self.books)):
            raise ValueError(
                f"covers {list(self.covers)} for books {list(self.books)}: give one per book "
                f"from {', '.join(COVERS)}"
            )

    @property
    def specs(self) -> list[BookSpec]:
        return [BOOKS[b] for b in self.books]

    @property
    def book_covers(self) -> list[Cover]:
        """Each book's :class:`Cover`, bottom first."""
        return [COVERS[c] for c in (self.covers or DEFAULT_COVERS[: len(self.books)])]


@dataclass
class BookNoise(PerceptionNoise):
    """The book's perception model (std devs) [m, rad]: larger biases, and rotation terms."""

    bias_xy_m: float = 0.003
    bias_z_m: float = 0.006
    bias_rot_rad: float = math.radians(1.0)
    frame_m: float = 0.001
    frame_rot_rad: float = math.radians(0.5)


def _book_mesh(name: str, b: BookSpec) -> str:
    """Box with the near (-x) bottom edge bevelled, centred on the book's centre."""
    hx, hy, hz = b.h_m / 2, b.w_m / 2, b.t_m / 2
    v = []
    for y in (-hy, hy):
        v += [
            (hx, y, -hz),
            (hx, y, hz),
            (-hx, y, hz),
            (-hx, y, -hz + BEVEL),
            (-hx + BEVEL, y, -hz),
        ]
    verts = " ".join(f"{x:.6f} {y:.6f} {z:.6f}" for x, y, z in v)
    return f'<mesh name="{name}_mesh" vertex="{verts}"/>'


def _rgba(x) -> str:
    return " ".join(f"{v:.3f}" for v in x)


def _cover_xml(name: str, cover: Cover) -> tuple[str, str]:
    """``(asset XML, geom appearance attributes)`` of book ``name``'s cover. A plain cover is
    the geom's rgba (the scene of a case without covers is then the one it always had); a
    patterned one a cube texture (mapped on the mesh without texture coordinates) and its
    material."""
    if cover.pattern == "plain":
        return "", f'rgba="{_rgba(cover.rgba)}"'
    asset = (
        f'<texture name="{name}_tex" type="cube" builtin="{cover.pattern}" '
        f'rgb1="{_rgba(cover.rgba[:3])}" rgb2="{_rgba(cover.rgba2[:3])}" width="32" height="32"/>'
        f'<material name="{name}_mat" texture="{name}_tex"/>'
    )
    return asset, f'material="{name}_mat"'


def _fork_tool() -> ToolSpec:
    hl, ht = FORK_LENGTH / 2, FORK_THICKNESS / 2
    geoms = "\n".join(
        [
            f'<geom name="stem" type="capsule" fromto="0 0 0 0 0 {-FORK_DROP + 0.004}" size="0.007" mass="0.03" '
            'contype="0" conaffinity="0" rgba="0.4 0.4 0.45 1"/>',
            f'<geom name="fork" type="box" pos="{hl:.6f} 0 {-FORK_DROP:.6f}" size="{hl:.6f} {FORK_HALF_WIDTH} {ht:.6f}" '
            'mass="0.075" friction="0.1 0.005 0.0001" priority="1" rgba="0.7 0.7 0.75 1"/>',
        ]
    )
    return ToolSpec(
        geoms_xml=geoms,
        tcp_pos_m=(FORK_LENGTH, 0.0, -FORK_DROP),
        handle_pos_m=(0.0, 0.0, -0.01),
        handle_mass_kg=0.05,
    )


def _stack_poses(case: BookCase) -> list[np.ndarray]:
    """Initial book-centre poses (flat, far ends at the wall gap), bottom first."""
    out, z = [], Z_SHELF
    for b in case.specs:
        p = [X_WALL - WALL_GAP - b.h_m / 2, case.y_m, z + b.t_m / 2]
        out.append(_script.pose(p))
        z += b.t_m
    return out


class BookFlipTask(Task):
    name: ClassVar[str] = "book-flip"
    description: ClassVar[str] = (
        "fork under one or two books, rotate them up, push them against the wall to stand (thin unseen books at test)"
    )
    stages: ClassVar[tuple[str, ...]] = ("inserted_under", "rotated_up", "standing")
    measured_speed: ClassVar[str] = (
        "privileged expert: 4.7-5.7 k physics steps/s in the 500 Hz loop, 1.05-1.14 s wall per 9.8-12.5 s episode (test cases 0-2, load ~2.5, session 7)"
    )
    why_position_only_fails: ClassVar[str] = (
        "Two failure modes (paper §5.2). Missed insertion: the fork height comes from a book-edge estimate "
        "biased by ~6 mm (σ); above ~4 mm too high the tip misses the 2 mm bevel and hits the book's side. The hit is a "
        "large force along the fork that a force-aware policy reads (back off, lower, retry). Incomplete "
        "flipping: a pose estimate carries no thickness, so a position-only policy pushes to the endpoint "
        "its seen-book (30 mm) demos showed; a thin unseen book (8-12 mm) is left leaning below its "
        "tipping angle and falls back when the fork retracts. Pushing until the book presses back "
        "(a contact force) makes every book stand."
    )
    obs_fields: ClassVar[tuple[tuple[str, int], ...]] = (
        ("tool_pose9", 9),
        ("book0_edge_pose9", 9),
        ("book0_present", 1),
        ("book1_edge_pose9", 9),
        ("book1_present", 1),
    )

    case_type: ClassVar[type[Case]] = BookCase
    training: ClassVar[TrainingDefaults] = TrainingDefaults(
        demos=150, base_epochs=30, base_lr=1e-3, corrections=50, residual_epochs=40
    )
    """Measured: 30 epochs = 3,630 steps on 150 demos, its episodes being longer than the
    gear's (docs/training.md, "Measured"); the residual studies trained 40 epochs."""
    camera: ClassVar[dict[str, Any]] = {
        "lookat": (0.0, 0.0, 0.18),
        "distance": 0.55,
        "azimuth": 50.0,
        "elevation": -20.0,
    }

    def __init__(self, config: TaskConfig | None = None, noise: BookNoise | None = None):
        super().__init__(config)
        self.noise = noise or BookNoise()

    @classmethod
    def default_config(cls) -> TaskConfig:
        return TaskConfig(duration_s=16.0, settle_s=1.5, n_test_cases=20, test_seed=4_000)

    # -- cases -------------------------------------------------------------------------------
    def _make_test_cases(self, rng: np.random.Generator) -> list[Case]:
        out: list[Case] = []
        for family, stacks in FAMILIES.items():
            near = family.endswith("near")
            for books in stacks:
                w = max(BOOKS[b].w_m for b in books)
                y = (
                    SHELF_END_Y - w / 2 - rng.uniform(0.01, 0.03)
                    if near
                    else rng.uniform(-0.1, 0.1)
                )
                seed = int(rng.integers(2**31))  # drawn in the order it always was
                out.append(
                    BookCase(
                        index=len(out),
                        seed=seed,
                        split="test",
                        family=family,
                        books=books,
                        y_m=float(y),
                        start_offset_m=_start_offset(rng),
                        covers=draw_covers(seed, "test", len(books)),
                    )
                )
        n = self.config.n_test_cases
        if n <= len(out):
            return out[:n]
        extra = []  # the first cases again, each with a new seed (and so its own covers)
        for i, c in enumerate(out[: n - len(out)]):
            seed = int(rng.integers(2**31))
            covers = draw_covers(seed, "test", len(c.books))  # type: ignore[attr-defined]
            extra.append(dataclasses.replace(c, index=len(out) + i, seed=seed, covers=covers))
        return out + extra

    def sample_training_case(self, rng: np.random.Generator) -> Case:
        n = int(rng.integers(1, 3))
        books = tuple(str(b) for b in rng.choice(SEEN, size=n, replace=False))
        seed = int(rng.integers(2**31))  # drawn in the order it always was
        return BookCase(
            index=-1,
            seed=seed,
            split="train",
            family="train",
            books=books,
            y_m=float(rng.uniform(-0.15, 0.15)),
            start_offset_m=_start_offset(rng),
            covers=draw_covers(seed, "train", n),
        )

    # -- scene -------------------------------------------------------------------------------
    def scene_spec(self, case: BookCase) -> SceneSpec:
        assets, bodies = [], []
        stack = zip(case.specs, _stack_poses(case), case.book_covers, strict=True)
        for k, (b, T, cover) in enumerate(stack):
            assets.append(_book_mesh(f"book{k}", b))
            cover_asset, look = _cover_xml(f"book{k}", cover)
            assets.append(cover_asset)
            p = T[:3, 3]
            bodies.append(
                f'<body name="book{k}" pos="{p[0]:.6f} {p[1]:.6f} {p[2]:.6f}">'
                f'<freejoint name="book{k}_free"/>'
                f'<geom name="book{k}_geom" type="mesh" mesh="book{k}_mesh" mass="{b.mass_kg}" {look}/>'
                "</body>"
            )
        world = f"""
    <geom name="shelf" type="box" pos="0 0 {Z_SHELF / 2:.6f}" size="0.15 {SHELF_END_Y:.6f} {Z_SHELF / 2:.6f}" rgba="0.55 0.4 0.25 1"/>
    <geom name="wall" type="box" pos="{X_WALL + 0.01:.6f} 0 {Z_SHELF + 0.175:.6f}" size="0.01 {SHELF_END_Y:.6f} 0.175" rgba="0.8 0.8 0.75 1"/>
    {"".join(bodies)}"""
        return SceneSpec(
            tool=_fork_tool(), world_xml=world, assets_xml="\n".join(a for a in assets if a)
        )

    def _resolve_ids(self, physics: TaskPhysics) -> None:
        import mujoco

        m, ob = physics.model, mujoco.mjtObj
        case: BookCase = physics.case  # type: ignore[assignment]
        physics.ids["tool"] = mujoco.mj_name2id(m, ob.mjOBJ_BODY, "tool")
        physics.ids["tcp"] = mujoco.mj_name2id(m, ob.mjOBJ_SITE, "tcp")
        physics.ids["fork"] = mujoco.mj_name2id(m, ob.mjOBJ_GEOM, "fork")
        for k in range(len(case.books)):
            physics.ids[f"book{k}"] = mujoco.mj_name2id(m, ob.mjOBJ_BODY, f"book{k}")
            physics.ids[f"book{k}_geom"] = mujoco.mj_name2id(m, ob.mjOBJ_GEOM, f"book{k}_geom")
            jnt = mujoco.mj_name2id(m, ob.mjOBJ_JOINT, f"book{k}_free")
            physics.ids[f"book{k}_qpos"] = int(m.jnt_qposadr[jnt])
            physics.ids[f"book{k}_qvel"] = int(m.jnt_dofadr[jnt])

    def set_book_pose(self, physics: TaskPhysics, k: int, T_world_book: np.ndarray) -> None:
        """Place book ``k`` (centre pose ``(4, 4)``) at rest; call ``mj_forward`` after."""
        a, v = physics.ids[f"book{k}_qpos"], physics.ids[f"book{k}_qvel"]
        physics.data.qpos[a : a + 7] = geometry.matrix_to_pose7(T_world_book)
        physics.data.qvel[v : v + 6] = 0.0

    def reset(self, physics: TaskPhysics, rng: np.random.Generator) -> None:
        import mujoco

        case: BookCase = physics.case  # type: ignore[assignment]
        for k, T in enumerate(_stack_poses(case)):
            self.set_book_pose(physics, k, T)
        mujoco.mj_forward(physics.model, physics.data)
        b0 = case.specs[0]
        tip = np.array([X_WALL - WALL_GAP - b0.h_m - 0.08, case.y_m, Z_SHELF + 0.05]) + np.asarray(
            case.start_offset_m
        )
        physics.robot.reset(_script.pose(tip, _script.rot_y(NOSE_DOWN)))
        crng = np.random.default_rng(case.seed)
        nz = self.noise
        physics.episode["edge_bias"] = [
            (
                np.array(
                    [
                        crng.normal(0, nz.bias_xy_m),
                        crng.normal(0, nz.bias_xy_m),
                        crng.normal(0, nz.bias_z_m),
                    ]
                ),
                exp_so3(crng.normal(0, nz.bias_rot_rad, 3)),
            )
            for _ in range(2)
        ]

    def camera_spec(self, physics: TaskPhysics) -> dict[str, Any]:
        y = physics.case.y_m  # type: ignore[attr-defined]
        return {**self.camera, "lookat": (0.02, y, Z_SHELF + 0.08)}

    # -- state ---------------------------------------------------------------------------------
    def book_pose(self, physics: TaskPhysics, k: int) -> np.ndarray:
        return physics.body_pose(f"book{k}")

    def edge_pose(self, physics: TaskPhysics, k: int) -> np.ndarray:
        """True frame at the centre of book ``k``'s near bottom edge ``(4, 4)``."""
        b = physics.case.specs[k]  # type: ignore[attr-defined]
        T = self.book_pose(physics, k)
        off = np.eye(4)
        off[:3, 3] = [-b.h_m / 2, 0.0, -b.t_m / 2]
        return T @ off

    @staticmethod
    def book_angle(T_world_book: np.ndarray) -> float:
        """How far a book is rotated up from lying flat [rad]: 0 flat, π/2 standing on its end.
        Measured as the elevation of its far->near axis (-x), so falling back reads small."""
        d = -T_world_book[:3, 0]
        return float(math.atan2(d[2], math.hypot(d[0], d[1])))

    def _contacts(self, physics: TaskPhysics) -> dict[str, int]:
        d, ids = physics.data, physics.ids
        case: BookCase = physics.case  # type: ignore[assignment]
        fork = ids["fork"]
        out = {f"fork_book{k}": 0 for k in range(len(case.books))}
        books = {ids[f"book{k}_geom"]: k for k in range(len(case.books))}
        for i in range(d.ncon):
            c = d.contact[i]
            g1, g2 = int(c.geom1), int(c.geom2)
            if fork in (g1, g2):
                other = g2 if g1 == fork else g1
                if other in books:
                    out[f"fork_book{books[other]}"] += 1
        return out

    def privileged(self, physics: TaskPhysics) -> dict[str, Any]:
        case: BookCase = physics.case  # type: ignore[assignment]
        books = []
        for k, b in enumerate(case.specs):
            T = self.book_pose(physics, k)
            books.append(
                {
                    "pose": T,
                    "edge_pose": self.edge_pose(physics, k),
                    "angle_rad": self.book_angle(T),
                    "thickness_m": b.t_m,
                    "length_m": b.h_m,
                    "tipping_angle_rad": b.tipping_angle_rad,
                }
            )
        return {
            "tcp_pose": physics.robot.tcp_pose(),
            "books": books,
            "stack_thickness_m": sum(b.t_m for b in case.specs),
            "contacts": self._contacts(physics),
            "contact_wrench_tcp": physics.robot.contact_wrench(),
        }

    # -- observations --------------------------------------------------------------------------
    def observe(self, physics: TaskPhysics, rng: np.random.Generator) -> np.ndarray:
        nz = self.noise
        out = np.zeros(self.obs_dim)
        T = physics.robot.tcp_pose()
        T[:3, 3] += rng.normal(0, nz.tool_pos_m, 3)
        T[:3, :3] = T[:3, :3] @ exp_so3(rng.normal(0, nz.tool_rot_rad, 3))
        out[:9] = geometry.matrix_to_pose9(T)
        for k in range(len(physics.case.books)):  # type: ignore[attr-defined]
            E = self.edge_pose(physics, k)
            bias_p, bias_R = physics.episode["edge_bias"][k]
            E[:3, 3] += bias_p + rng.normal(0, nz.frame_m, 3)
            E[:3, :3] = bias_R @ E[:3, :3] @ exp_so3(rng.normal(0, nz.frame_rot_rad, 3))
            i = 9 + 10 * k
            out[i : i + 9] = geometry.matrix_to_pose9(E)
            out[i + 9] = 1.0
        return out

    # -- stages --------------------------------------------------------------------------------
    def _tip_in_book(self, physics: TaskPhysics, k: int) -> np.ndarray:
        tip = physics.data.site_xpos[physics.ids["tcp"]]
        T = self.book_pose(physics, k)
        return T[:3, :3].T @ (tip - T[:3, 3])

    def update_history(self, physics: TaskPhysics, history: StageHistory) -> None:
        case: BookCase = physics.case  # type: ignore[assignment]
        b0 = case.specs[0]
        # Inserted: the fork tip is >= 2 cm under the bottom book (below its bottom face,
        # within its footprint) - under the whole stack, not in the gap between two books.
        p = self._tip_in_book(physics, 0)
        under = (
            -b0.h_m / 2 + 0.02 <= p[0] <= b0.h_m / 2
            and abs(p[1]) <= b0.w_m / 2
            and -b0.t_m / 2 - 0.004 <= p[2] <= -b0.t_m / 2 + 0.001
        )
        history.latch("inserted_under", under)
        angles = [self.book_angle(self.book_pose(physics, k)) for k in range(len(case.books))]
        history.peak("min_book_angle_peak", min(angles))
        history.latch("rotated_up", min(angles) >= math.radians(70.0))

    def is_standing(self, physics: TaskPhysics, k: int) -> bool:
        """Book ``k`` stands on its end on the shelf, near the wall, at rest, untouched by the fork."""
        T = self.book_pose(physics, k)
        b = physics.case.specs[k]  # type: ignore[attr-defined]
        v = physics.ids[f"book{k}_qvel"]
        speed = float(np.linalg.norm(physics.data.qvel[v : v + 3]))
        on_shelf = T[2, 3] > Z_SHELF + 0.3 * b.h_m and X_WALL - 0.08 < T[0, 3] < X_WALL
        return bool(self.book_angle(T) >= math.radians(80.0) and on_shelf and speed < 0.02)

    def final_stage_reached(self, physics: TaskPhysics) -> bool:
        case: BookCase = physics.case  # type: ignore[assignment]
        free = all(n == 0 for n in self._contacts(physics).values())
        return free and all(self.is_standing(physics, k) for k in range(len(case.books)))

    # -- expert --------------------------------------------------------------------------------
    def expert(
        self,
        case: Case,
        rng: np.random.Generator,
        source: EstimateSource = "privileged",
        use_force: bool = True,
    ):
        return BookExpert(self, rng, source=source, use_force=use_force)


def _start_offset(rng: np.random.Generator) -> tuple[float, float, float]:
    return tuple(float(x) for x in rng.uniform([-0.02, -0.02, -0.01], [0.02, 0.02, 0.03]))


class BookExpert(Policy):
    """Scripted flip: look (0.3-0.6 s) → approach in front of the bottom book's near edge, 10°
    nose down, just above the shelf → slide under by 6 cm (reference 1 mm into the shelf so the
    tip stays on it) → rotate the stack about its far bottom edge to vertical (the kinematics of a
    book whose far top edge slides on the wall) → push → retract 5 cm → wait.

    ``use_force``: the push adds an 8 N target wrench (the fork should feel the books press back
    with 8 N), so any book ends flush with the wall. Without it the push is a pose: flush for the
    assumed thickness. ``source="observed"`` plans on the mean of the observed edge estimates of
    the look phase and assumes ``NOMINAL_THICKNESS`` per book (a pose estimate has no thickness);
    ``"privileged"`` plans on the true edge and thicknesses.
    """

    def __init__(
        self, task: BookFlipTask, rng: np.random.Generator, source: EstimateSource, use_force: bool
    ):
        self.task, self.rng, self.source, self.use_force = task, rng, source, use_force
        self.done = False
        self._wref = np.zeros(6)

    def reset(self, physics: TaskPhysics) -> None:
        self._T0 = physics.robot.tcp_pose()
        self._t_look = float(self.rng.uniform(0.3, 0.6))
        self._traj: _script.PoseTrajectory | None = None
        self._obs_sum = np.zeros(3)
        self._n_obs = 0
        self._n_books = len(physics.case.books)  # type: ignore[attr-defined]
        self._last_obs = None
        self.done = False

    def _plan(self, physics: TaskPhysics, t0: float) -> None:
        rng = self.rng
        case: BookCase = physics.case  # type: ignore[assignment]
        if self.source == "privileged":
            edge = self.task.edge_pose(physics, 0)[:3, 3]
            stack_t = sum(b.t_m for b in case.specs)
        else:
            edge = self._obs_sum / max(self._n_obs, 1)
            stack_t = NOMINAL_THICKNESS * self._n_books
        speed = float(rng.uniform(0.8, 1.25))
        x_e, y_c, z_e = edge
        h2 = FORK_THICKNESS / 2
        # TCP height that puts the tip's lowest corner 0.5 mm above the shelf when nose down.
        z_hover = z_e + h2 * math.cos(NOSE_DOWN) + 0.0005
        R_nose = _script.rot_y(NOSE_DOWN)
        traj = _script.PoseTrajectory(self._T0, t0)
        pre = _script.pose([x_e - 0.03, y_c, z_hover + 0.01], R_nose)
        d = float(np.linalg.norm(pre[:3, 3] - self._T0[:3, 3]))
        traj.add(
            pre,
            max(0.8, d / (0.08 * speed)),
            _script.lateral_bump(rng, 0.005, pre[:3, 3] - self._T0[:3, 3]),
        )
        traj.add(_script.pose([x_e - 0.03, y_c, z_hover], R_nose), 0.4 / speed)
        # Slide under: reference 1 mm into the shelf keeps the tip sliding on it (~1 N).
        traj.add(
            _script.pose([x_e + INSERT_DEPTH, y_c, z_hover - 0.0015], R_nose),
            (0.03 + INSERT_DEPTH) / (0.035 * speed),
        )
        # Rotate: the stack pivots on its far bottom edge, which slides t·sin(φ) away from the
        # wall as the far top edge slides down it; the fork stays under the bottom face.
        x_pivot0 = X_WALL - WALL_GAP
        s = x_pivot0 - x_e - INSERT_DEPTH  # pivot -> tip distance along the bottom face
        phi_end = math.radians(90.0)
        n = 12
        t_rot = float(rng.uniform(2.5, 3.5)) / speed
        for i in range(1, n + 1):
            phi = phi_end * i / n
            px = X_WALL - WALL_GAP - stack_t * math.sin(phi)
            along = np.array([-math.cos(phi), math.sin(phi)])
            normal = np.array([math.sin(phi), math.cos(phi)])
            xz = np.array([px, Z_SHELF]) + s * along - (h2 + 0.0005) * normal
            pitch = -phi + NOSE_DOWN * max(0.0, 1.0 - phi / math.radians(20.0))
            traj.add(_script.pose([xz[0], y_c, xz[1]], _script.rot_y(pitch)), t_rot / n)
        R_up = _script.rot_y(-phi_end)
        face_x = X_WALL - stack_t  # the stack's front face when standing flush
        push = _script.pose([face_x - h2, y_c, Z_SHELF + s], R_up)
        traj.add(push, 0.5 / speed)
        self._t_push = traj.end_time
        traj.hold(float(rng.uniform(0.6, 0.9)))
        self._t_retract = traj.end_time
        back = push.copy()
        back[0, 3] -= 0.05
        traj.add(back, 1.0 / speed)
        traj.hold(0.2)
        self._traj = traj
        self._t_end = traj.end_time

    def act(
        self, t_s: float, physics: TaskPhysics, obs: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        if self._traj is None:
            if obs is not self._last_obs and obs[18] > 0.5:
                self._last_obs = obs
                self._obs_sum += obs[9:12]
                self._n_obs += 1
            if t_s < self._t_look:
                return self._T0, self._wref
            self._plan(physics, t_s)
        assert self._traj is not None
        T = self._traj.at(t_s)
        # Tool z is the fork's top-face normal; pressing the books, they push back along +z.
        self._wref[2] = (
            8.0 if (self.use_force and self._t_push - 0.2 <= t_s < self._t_retract) else 0.0
        )
        self.done = t_s >= self._t_end
        return T, self._wref
