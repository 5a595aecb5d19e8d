"""Six-position accelerometer calibration: the faces, collecting them from still runs, and the fit.

Each face is held still in turn, so the true specific force is +1 g along one body axis. A linear
least-squares fit true_i = A·[reading_i; 1] (A 3×4) gives the correction corrected = matrix @
(reading - offset) with matrix = A[:, :3], offset = -matrix⁻¹·A[:, 3]. The sensor's own response
is E = matrix⁻¹ (reading = E·true + offset): its row norms are the scale factors, and the turn
of each row away from its body axis is that axis' misalignment.
"""

from dataclasses import dataclass

import numpy as np

from .stillness import StillRun, Window, turn_deg


@dataclass(frozen=True)
class Face:
    """A face of the device: the body axis (0, 1, 2) pointing up and its sign."""

    axis: int
    sign: int

    @property
    def up(self) -> np.ndarray:
        """The ideal accelerometer reading on this face, g."""
        v = np.zeros(3)
        v[self.axis] = self.sign
        return v

    @property
    def name(self) -> str:
        """e.g. '+Z up'."""
        return f"{'+' if self.sign > 0 else '-'}{'XYZ'[self.axis]} up"

    @property
    def down(self) -> str:
        """The face resting on the table, e.g. 'Z-' for +Z up."""
        return f"{'XYZ'[self.axis]}{'-' if self.sign > 0 else '+'}"

    @property
    def instruction(self) -> str:
        """What to tell the user."""
        return f"Place the device with its {self.name[:2]} axis pointing up (face {self.down} down)"

    def __str__(self) -> str:
        return f"{self.name} (face {self.down} down)"


# The order the guided calibration asks for them, the same as the simulator's six-faces script.
FACES = (Face(2, 1), Face(1, -1), Face(1, 1), Face(2, -1), Face(0, 1), Face(0, -1))


def face_of(direction, tolerance_deg: float) -> tuple[Face | None, float]:
    """The face a unit direction lies on and its angle from that face's axis (deg); None if beyond tolerance."""
    d = np.asarray(direction, dtype=float)
    axis = int(np.argmax(np.abs(d)))
    face = Face(axis, 1 if d[axis] > 0 else -1)
    off = turn_deg(d, face.up)
    return (face if off <= tolerance_deg else None), off


@dataclass(frozen=True)
class Position:
    """One collected face: the mean datasheet reading over a still run."""

    face: Face
    mean_g: np.ndarray  # (3,)
    std_g: np.ndarray  # (3,) per-axis standard deviation of the samples
    n: int
    t_start_s: float
    t_end_s: float

    @classmethod
    def from_run(cls, face: Face, run: StillRun) -> "Position":
        return cls(face, run.mean_g, run.std_g, run.n, run.t_start_s, run.t_end_s)


class FitError(ValueError):
    """Positions that cannot be fitted (a face missing or repeated)."""


@dataclass(frozen=True)
class Limits:
    """When a fit is refused."""

    max_residual_g: float = 0.03
    max_scale_error: float = 0.2  # |scale - 1|
    max_misalignment_deg: float = 10.0
    max_condition: float = 20.0  # of the design matrix [reading, 1] (six clean faces: √3)


@dataclass(frozen=True)
class SixPositionFit:
    """The fitted correction and its figures of merit."""

    positions: tuple[Position, ...]
    a: np.ndarray  # (3, 4): true = A·[reading; 1]
    residual_g: np.ndarray  # (6,) |A·[r;1] - true| per position, g
    condition: float  # of the design matrix

    @property
    def matrix(self) -> np.ndarray:
        """corrected = matrix @ (reading - offset), (3, 3)."""
        return self.a[:, :3]

    @property
    def offset_g(self) -> np.ndarray:
        """The reading at zero specific force, g (3,)."""
        return -np.linalg.solve(self.matrix, self.a[:, 3])

    @property
    def response(self) -> np.ndarray:
        """The sensor's response E (3, 3): reading = E·true + offset."""
        return np.linalg.inv(self.matrix)

    @property
    def scale(self) -> np.ndarray:
        """Scale factor per axis (3,): the norms of E's rows."""
        return np.linalg.norm(self.response, axis=1)

    @property
    def misalignment_deg(self) -> np.ndarray:
        """Angle of each sensing axis (a row of E) from its body axis (3,), degrees."""
        return np.array([turn_deg(row, np.eye(3)[i]) for i, row in enumerate(self.response)])

    @property
    def rotation(self) -> np.ndarray:
        """The rotation nearest to the scale-free response (3, 3): the common turn of all three axes."""
        u, _, vt = np.linalg.svd(self.response / self.scale[:, None])
        return u @ np.diag([1.0, 1.0, np.linalg.det(u @ vt)]) @ vt

    @property
    def rotation_deg(self) -> float:
        """Angle of `rotation`, degrees."""
        return float(np.degrees(np.arccos(np.clip((np.trace(self.rotation) - 1) / 2, -1.0, 1.0))))

    def problems(self, limits: Limits = Limits()) -> list[str]:
        """Why the fit must be refused (empty when it is acceptable)."""
        out = []
        if not np.all(np.isfinite(self.a)):
            return ["the fit is not finite"]
        if self.condition > limits.max_condition:
            out.append(f"the fit is ill-conditioned (condition number {self.condition:.3g} > "
                       f"{limits.max_condition:g}): the positions do not span the axes")
        worst = int(np.argmax(self.residual_g))
        if self.residual_g[worst] > limits.max_residual_g:
            out.append(f"residual {self.residual_g[worst]:.4f} g at position {worst + 1} "
                       f"({self.positions[worst].face.name}) > {limits.max_residual_g:g} g: the positions are "
                       f"not consistent (a face not flat, or the device moved)")
        for axis, s in zip("xyz", self.scale):
            if abs(s - 1) > limits.max_scale_error:
                out.append(f"scale of {axis} {s:.3f} is more than {limits.max_scale_error:.0%} from 1")
        for axis, m in zip("xyz", self.misalignment_deg):
            if m > limits.max_misalignment_deg:
                out.append(f"misalignment of {axis} {m:.2f}° > {limits.max_misalignment_deg:g}°")
        return out


def fit(positions) -> SixPositionFit:
    """Least-squares fit over six positions, one per face; FitError if a face is missing or repeated."""
    positions = tuple(positions)
    seen: dict[Face, int] = {}
    for i, p in enumerate(positions):
        if p.face in seen:
            raise FitError(f"face {p.face} is repeated (positions {seen[p.face] + 1} and {i + 1})")
        seen[p.face] = i
    missing = [f for f in FACES if f not in seen]
    if missing:
        raise FitError(f"face(s) missing: {', '.join(str(f) for f in missing)}")
    readings = np.array([p.mean_g for p in positions], dtype=float)
    truth = np.array([p.face.up for p in positions])
    x = np.column_stack([readings, np.ones(len(positions))])
    if not np.all(np.isfinite(x)):
        raise FitError("a position's mean reading is not finite")
    a_t, *_ = np.linalg.lstsq(x, truth, rcond=None)
    a = a_t.T
    residual = np.linalg.norm(x @ a_t - truth, axis=1)
    return SixPositionFit(positions=positions, a=a, residual_g=residual, condition=float(np.linalg.cond(x)))


# -- collecting positions from a stream of windows ---------------------------------------------------
@dataclass(frozen=True)
class Progress:
    """A still run on `face` is being collected: held_s of hold_s."""

    face: Face
    held_s: float
    hold_s: float


@dataclass(frozen=True)
class Moved:
    """The device moved before the hold was complete (reason from the stillness tests or the turn)."""

    face: Face | None
    held_s: float
    reason: str


@dataclass(frozen=True)
class NotAFace:
    """Still, but no axis is near vertical: off_deg from the nearest face."""

    direction: np.ndarray
    off_deg: float


@dataclass(frozen=True)
class Collected:
    """A face held for the whole hold; `repeat` when that face was already collected."""

    position: Position
    repeat: bool


class FaceCollector:
    """Turns stillness windows into positions: a still run on one face held for hold_s.

    After a face is collected, further still windows on it are ignored until the device moves or
    shows another face, so one placement gives one position.
    """

    def __init__(self, hold_s: float = 3.0, face_tolerance_deg: float = 20.0, max_turn_deg: float = 0.5):
        self.hold_s = hold_s
        self.face_tolerance_deg = face_tolerance_deg
        self.max_turn_deg = max_turn_deg
        self.collected: list[Position] = []
        self.reset()

    def reset(self) -> None:
        """Start afresh (e.g. after the user was asked to place the device): the current run is dropped."""
        self._run: list[Window] = []
        self._settled_on: Face | None = None  # the face just collected, while the device stays on it
        self._reported_off = False

    def feed(self, window: Window) -> list:
        """Events (Progress, Moved, NotAFace, Collected) caused by one more window."""
        if not window.still:
            events = []
            if self._run:
                events.append(Moved(self._face(), self._held(), window.reason))
            self._run, self._settled_on, self._reported_off = [], None, False
            return events
        face, off = face_of(window.direction, self.face_tolerance_deg)
        if face is None:
            events = [] if self._reported_off else [NotAFace(window.direction, off)]
            self._run, self._settled_on, self._reported_off = [], None, True
            return events
        self._reported_off = False
        if face == self._settled_on and not self._run:
            return []
        events = []
        if self._run and (face != self._face()
                          or turn_deg(self._run[0].direction, window.direction) > self.max_turn_deg):
            turn = turn_deg(self._run[0].direction, window.direction)
            events.append(Moved(self._face(), self._held(), f"turned {turn:.2f}° while held"))
            self._run = []
        self._settled_on = None
        self._run.append(window)
        held = self._held()
        if held < self.hold_s * (1 - 1e-9):
            events.append(Progress(face, held, self.hold_s))
            return events
        position = Position.from_run(face, StillRun(tuple(self._run)))
        repeat = any(p.face == face for p in self.collected)
        if not repeat:
            self.collected.append(position)
        self._run, self._settled_on = [], face
        events.append(Collected(position, repeat))
        return events

    def _face(self) -> Face:
        return face_of(self._run[0].direction, 90.0)[0]

    def _held(self) -> float:
        return sum(w.duration_s for w in self._run)

    @property
    def missing(self) -> list[Face]:
        """Faces not collected yet, in the guided order."""
        have = {p.face for p in self.collected}
        return [f for f in FACES if f not in have]
