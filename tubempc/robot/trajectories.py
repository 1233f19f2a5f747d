"""Reference trajectories: a unicycle driven by reference track velocities (paper, section 4).

A :class:`Reference` is sampled at ``Ts``: the track velocities ``(v_r[k], v_l[k])`` are held over
``[t_k, t_{k+1})`` and the reference pose is integrated exactly (circular arcs), so a plant with
zero-order hold and perfectly compensated slip follows it exactly. The reference track velocities
are the reference unicycle's *ground* track velocities: ``v_ref = (v_r + v_l)/2``,
``ω_ref = (v_r - v_l)/b`` (no slip in the reference).

Generators (deterministic for a seed; every velocity within ``[V_MIN, V_MAX] = [0.1, 1.4]`` m/s,
the paper's Γ):

- :func:`challenging` (simulation 1, about 70 m): each track velocity is a sum of three sinusoids
  with seeded periods (12-45 s) and phases, rescaled by min-max so that both tracks span exactly
  ``[0.1, 1.4]``; never constant, and ``v_r ≠ v_l`` except at isolated instants.
- :func:`agriculture` (simulation 2, about 160 m): straight rows joined by alternating headland
  U-turns (heading change exactly π each), with half-cosine velocity ramps between rows and turns.
- :func:`from_csv`: columns ``t,v_r,v_l`` (resampled at ``Ts``), or waypoints ``x,y`` followed at a
  constant speed by a pure-pursuit unicycle whose track velocities stay in ``[0.1, 1.4]``.
"""

from __future__ import annotations

import csv
import io
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from tubempc.errors import DimensionError, ScenarioError
from tubempc.robot.error import wrap_angle
from tubempc.robot.model import unicycle_arc

__all__ = [
    "V_MIN",
    "V_MAX",
    "MAX_SAMPLES",
    "Reference",
    "ReferenceWindow",
    "integrate_unicycle",
    "challenging",
    "agriculture",
    "from_csv",
]

V_MIN = 0.1
V_MAX = 1.4

MAX_SAMPLES = 1_000_000
"""The most samples a reference may have (~97 h of a 0.35 s loop, ~200 MB while it is built; a
system's run has the same bound on its steps). Every process that reads a run's announcement
builds its reference, so a description of a longer one — a long ``distance_m``, a tiny ``Ts``,
a CSV of far-apart times or waypoints — is refused before anything is allocated."""
PURSUIT_WORK_MAX = 50_000_000
"""The most (samples × waypoint segments) a pure pursuit of CSV waypoints may cost (each
sample looks along the path's segments: a few seconds at this bound)."""


def _check_samples(n: float, what: str) -> None:
    """Refuse a reference of more than :data:`MAX_SAMPLES` samples (``what`` makes it so)."""
    if not n <= MAX_SAMPLES:  # (NaN refused too)
        raise ScenarioError(f"the reference would have {n:.4g} samples, more than "
                            f"{MAX_SAMPLES}: {what}", field="trajectory")  # fmt: skip


_TAG_CHALLENGING = 0xC4A1
_TAG_AGRICULTURE = 0xA6C1


def integrate_unicycle(v_r, v_l, Ts: float, b: float, pose0=(0.0, 0.0, 0.0)) -> np.ndarray:
    """Poses of a unicycle with track velocities held over each period (exact arcs).

    Parameters
    ----------
    v_r, v_l : (T,) track velocities [m/s]; sample k acts over ``[k Ts, (k+1) Ts)``.
    Ts : sampling period [s]. b : track width [m]. pose0 : (3,) initial pose.

    Returns
    -------
    (T, 3) poses at ``t_0 .. t_{T-1}`` (the last velocity sample only moves past the end).
    """
    v_r = np.asarray(v_r, dtype=float)
    v_l = np.asarray(v_l, dtype=float)
    v = 0.5 * (v_r + v_l)[:-1]
    omega = ((v_r - v_l) / b)[:-1]
    x0, y0, th0 = (float(c) for c in pose0)
    theta = th0 + np.concatenate([[0.0], np.cumsum(omega * Ts)])
    steps = unicycle_arc(
        np.stack([np.zeros_like(v), np.zeros_like(v), theta[:-1]], -1), v, omega, Ts
    )
    x = x0 + np.concatenate([[0.0], np.cumsum(steps[:, 0])])
    y = y0 + np.concatenate([[0.0], np.cumsum(steps[:, 1])])
    return np.stack([x, y, theta], axis=-1)



@dataclass(frozen=True, slots=True)
class ReferenceWindow:
    """The reference from step k to k+N (inclusive), known a priori (Assumption 2.1).

    Attributes
    ----------
    pose : (N+1, 3) reference poses (x_r, y_r, θ_r) [m, m, rad] at steps k..k+N.
    v_r, v_l : (N+1,) reference track velocities [m/s] at steps k..k+N.
    """

    pose: np.ndarray
    v_r: np.ndarray
    v_l: np.ndarray

    @property
    def horizon(self) -> int:
        return self.pose.shape[0] - 1


@dataclass(frozen=True, slots=True)
class Reference:
    """A sampled reference trajectory (immutable arrays).

    Attributes
    ----------
    t : (T,) sample times [s], ``t_k = t_0 + k Ts``.
    pose : (T, 3) reference poses (x_r, y_r, θ_r) [m, m, rad] (θ continuous, not wrapped).
    v_r, v_l : (T,) reference track velocities [m/s], held over ``[t_k, t_{k+1})``.
    distance_m : (T,) distance travelled by the reference up to ``t_k`` [m].
    """

    t: np.ndarray
    pose: np.ndarray
    v_r: np.ndarray
    v_l: np.ndarray
    distance_m: np.ndarray

    def __post_init__(self) -> None:
        for name in ("t", "pose", "v_r", "v_l", "distance_m"):
            arr = np.array(getattr(self, name), dtype=float)
            arr.flags.writeable = False
            object.__setattr__(self, name, arr)
        T = self.t.shape[0] if self.t.ndim == 1 else -1
        if T < 1:
            raise DimensionError(f"t must be (T,) with T >= 1, got {self.t.shape}")
        if self.pose.shape != (T, 3):
            raise DimensionError(f"pose must be ({T}, 3), got {self.pose.shape}")
        for name in ("v_r", "v_l", "distance_m"):
            if getattr(self, name).shape != (T,):
                raise DimensionError(f"{name} must be ({T},), got {getattr(self, name).shape}")

    @classmethod
    def from_velocities(
        cls, v_r, v_l, Ts: float, b: float, pose0=(0.0, 0.0, 0.0), t0: float = 0.0
    ) -> Reference:
        """Integrate the unicycle from track velocities ``v_r, v_l (T,)`` (exact arcs)."""
        v_r = np.asarray(v_r, dtype=float)
        v_l = np.asarray(v_l, dtype=float)
        if v_r.ndim != 1 or v_r.shape != v_l.shape or v_r.size < 1:
            raise DimensionError(f"v_r, v_l must be equal (T,), got {v_r.shape}, {v_l.shape}")
        pose = integrate_unicycle(v_r, v_l, Ts, b, pose0)
        speed = np.abs(0.5 * (v_r + v_l))
        distance = np.concatenate([[0.0], np.cumsum(speed[:-1] * Ts)])
        t = t0 + np.arange(v_r.size) * Ts
        return cls(t=t, pose=pose, v_r=v_r, v_l=v_l, distance_m=distance)

    def __len__(self) -> int:
        return self.t.shape[0]

    @property
    def Ts(self) -> float:
        """Sampling period [s] (NaN for a single sample)."""
        return float(self.t[1] - self.t[0]) if len(self) > 1 else float("nan")

    @property
    def total_distance_m(self) -> float:
        return float(self.distance_m[-1])

    def window(self, k: int, N: int) -> ReferenceWindow:
        """The reference at steps ``k .. k+N`` (inclusive), ``N + 1`` samples.

        Past the end the final sample (pose and velocities) is repeated as is: the pose is not
        extrapolated. Returns a :class:`tubempc.controllers.base.ReferenceWindow`.
        """
        if isinstance(k, bool) or int(k) != k or k < 0:
            raise ValueError(f"k must be an integer >= 0, got {k!r}")
        if isinstance(N, bool) or int(N) != N or N < 0:
            raise ValueError(f"N must be an integer >= 0, got {N!r}")
        idx = np.minimum(np.arange(int(k), int(k) + int(N) + 1), len(self) - 1)
        return ReferenceWindow(pose=self.pose[idx], v_r=self.v_r[idx], v_l=self.v_l[idx])

    def truncated(self, T: int) -> Reference:
        """The first ``T`` samples."""
        T = max(1, int(T))
        return Reference(self.t[:T], self.pose[:T], self.v_r[:T], self.v_l[:T], self.distance_m[:T])

    def to_csv(self, path) -> None:
        """Write columns ``t,v_r,v_l`` (full precision; :func:`from_csv` reads it back exactly)."""
        with open(path, "w", newline="") as fh:
            writer = csv.writer(fh)
            writer.writerow(["t", "v_r", "v_l"])
            for row in zip(self.t, self.v_r, self.v_l):
                writer.writerow([repr(float(x)) for x in row])


# ---------------------------------------------------------------------------------------------
# challenging (simulation 1)


def _sum_of_sines(t: np.ndarray, periods, phases, amps) -> np.ndarray:
    return sum(a * np.sin(2.0 * np.pi * t / p + f) for a, p, f in zip(amps, periods, phases))


def _rescale(z: np.ndarray, lo: float, hi: float) -> np.ndarray:
    z = (z - z.min()) / (z.max() - z.min())
    return np.clip(lo + (hi - lo) * z, lo, hi)


def challenging(
    seed: int = 0, Ts: float = 0.35, b: float = 0.5, distance_m: float = 70.0
) -> Reference:
    """The "challenging" reference of simulation 1 (about ``distance_m`` = 70 m).

    Both track velocities vary continuously, sweep all of ``[0.1, 1.4]`` m/s (min-max rescaled:
    each reaches 0.1 and 1.4), are never constant, and differ except at isolated instants, so the
    direction is always changing. The duration is adjusted (fixed-point iteration) so that the
    travelled distance is ``distance_m`` within a fraction of a percent.
    """
    rng = np.random.default_rng([int(seed), _TAG_CHALLENGING])
    params = []
    for _ in range(2):
        periods = rng.uniform(12.0, 45.0, size=3)
        phases = rng.uniform(0.0, 2.0 * np.pi, size=3)
        amps = rng.uniform(0.5, 1.0, size=3)
        params.append((periods, phases, amps))
    duration = distance_m / (0.5 * (V_MIN + V_MAX))
    for _ in range(8):
        _check_samples(duration / Ts + 1, "a shorter distance_m or a longer Ts")
        t = np.arange(int(round(duration / Ts)) + 1) * Ts
        v_r = _rescale(_sum_of_sines(t, *params[0]), V_MIN, V_MAX)
        v_l = _rescale(_sum_of_sines(t, *params[1]), V_MIN, V_MAX)
        travelled = float(np.sum(0.5 * (v_r + v_l)[:-1]) * Ts)
        if abs(travelled - distance_m) < 0.25 * V_MAX * Ts:
            break
        duration *= distance_m / travelled
    return Reference.from_velocities(v_r, v_l, Ts, b)


# ---------------------------------------------------------------------------------------------
# agriculture (simulation 2)


def _ramp(a: float, c: float, n: int) -> np.ndarray:
    """``n`` samples of a half-cosine ramp from ``a`` (excluded) to ``c`` (included)."""
    tau = np.arange(1, n + 1) / n
    return a + (c - a) * 0.5 * (1.0 - np.cos(np.pi * tau))


def agriculture(
    seed: int = 0,
    Ts: float = 0.35,
    b: float = 0.5,
    distance_m: float = 160.0,
    n_rows: int = 5,
) -> Reference:
    """The "agriculture-like" reference of simulation 2 (about ``distance_m`` = 160 m).

    ``n_rows`` straight rows at a seeded speed (0.9-1.1 m/s), joined by headland U-turns that
    alternate left and right, with a seeded radius (2.5-3 m) and speed (0.5-0.6 m/s). Between a
    row and a turn the speed ramps (half-cosine, 3 s) and the turn rate ramps up and down
    (half-cosine, 2 s) around a plateau; each turn's rate is scaled so that its heading change is
    exactly π. The row length is set so that the total distance is ``distance_m`` (to one step).
    The run starts at 0.1 m/s on both tracks and ramps up to the row speed over 5 s.
    """
    rng = np.random.default_rng([int(seed), _TAG_AGRICULTURE])
    v_row = float(rng.uniform(0.9, 1.1))
    v_turn = float(rng.uniform(0.5, 0.6))
    radius = float(rng.uniform(2.5, 3.0))
    # (the ramps and turns alone, then the rows: each counted before it is made)
    _check_samples((5.0 + (n_rows - 1) * (6.0 + np.pi * radius / v_turn + 2.0)) / Ts,
                   "a longer Ts")  # fmt: skip
    _check_samples(distance_m / (v_row * Ts), "a shorter distance_m or a longer Ts")
    n_speed = max(2, int(round(3.0 / Ts)))
    n_rate = max(2, int(round(2.0 / Ts)))
    omega_turn = v_turn / radius
    # turn rate profile: ramp up, plateau, ramp down, scaled to a heading change of exactly π
    n_plateau = max(0, int(round((np.pi / omega_turn - n_rate * Ts) / Ts)))
    shape = np.concatenate([_ramp(0.0, 1.0, n_rate), np.ones(n_plateau), _ramp(1.0, 0.0, n_rate)])
    turn_omega = shape * (np.pi / (shape.sum() * Ts))  # Σ ω_k Ts = π exactly, peak ≈ v_turn/R
    ramp_in = _ramp(V_MIN, v_row, max(2, int(round(5.0 / Ts))))
    slow_down = _ramp(v_row, v_turn, n_speed)
    speed_up = _ramp(v_turn, v_row, n_speed)
    fixed = (
        ramp_in.sum() + (n_rows - 1) * (slow_down.sum() + v_turn * turn_omega.size + speed_up.sum())
    ) * Ts
    n_row = max(1, int(round((distance_m - fixed) / (n_rows * v_row * Ts))))
    v_parts = [np.array([V_MIN]), ramp_in]
    w_parts = [np.array([0.0]), np.zeros(ramp_in.size)]
    for row in range(n_rows):
        v_parts.append(np.full(n_row, v_row))
        w_parts.append(np.zeros(n_row))
        if row == n_rows - 1:
            break
        side = 1.0 if row % 2 == 0 else -1.0  # alternate left and right U-turns
        v_parts += [slow_down, np.full(turn_omega.size, v_turn), speed_up]
        w_parts += [np.zeros(n_speed), side * turn_omega, np.zeros(n_speed)]
    v = np.concatenate(v_parts)
    omega = np.concatenate(w_parts)
    v_r = np.clip(v + 0.5 * b * omega, V_MIN, V_MAX)
    v_l = np.clip(v - 0.5 * b * omega, V_MIN, V_MAX)
    return Reference.from_velocities(v_r, v_l, Ts, b)


# ---------------------------------------------------------------------------------------------
# CSV


def _read_columns(path: Path, text: str | None = None) -> dict[str, np.ndarray]:
    """The columns of the CSV file at ``path``, or of its content ``text`` when given (a run's
    announcement carries it: ``path`` then only names it)."""
    if text is not None:
        rows = [r for r in csv.reader(io.StringIO(text)) if r and any(c.strip() for c in r)]
    elif not path.is_file():
        raise ScenarioError(f"CSV file not found: {path}", field="csv")
    else:
        try:
            with open(path, newline="") as fh:
                rows = [r for r in csv.reader(fh) if r and any(c.strip() for c in r)]
        except (OSError, UnicodeDecodeError) as exc:
            raise ScenarioError(f"cannot read CSV file {path}: {exc}", field="csv") from exc
    if not rows:
        raise ScenarioError(f"CSV file {path} is empty", field="csv")
    header = [h.strip().lower() for h in rows[0]]
    if len(set(header)) != len(header):
        raise ScenarioError(f"duplicate column names in {path}: {header}", field="csv")
    if {"t", "v_r", "v_l"} <= set(header):
        wanted = ["t", "v_r", "v_l"]
    elif {"x", "y"} <= set(header):
        wanted = ["x", "y"]
    else:
        if set(header) & {"t", "v_r", "v_l"} or not set(header) & {"x", "y"}:
            missing = [c for c in ("t", "v_r", "v_l") if c not in header]
        else:
            missing = [c for c in ("x", "y") if c not in header]
        raise ScenarioError(
            f"column {missing[0]!r} missing in {path}: expected columns t,v_r,v_l or x,y, "
            f"got {','.join(header)}",
            field=missing[0],
        )
    out: dict[str, list[float]] = {c: [] for c in wanted}
    for line, row in enumerate(rows[1:], start=2):
        for c in wanted:
            j = header.index(c)
            text = row[j].strip() if j < len(row) else ""
            try:
                value = float(text)
            except ValueError:
                raise ScenarioError(
                    f"line {line} of {path}: not a number: {text!r}", field=c
                ) from None
            if not math.isfinite(value):
                raise ScenarioError(f"line {line} of {path}: not finite: {text!r}", field=c)
            out[c].append(value)
    if len(out[wanted[0]]) < 2:
        raise ScenarioError(f"{path} needs at least 2 data rows", field=wanted[0])
    return {c: np.array(v) for c, v in out.items()}


def from_csv(
    path,
    Ts: float = 0.35,
    b: float = 0.5,
    speed: float = 0.8,
    lookahead_m: float = 1.5,
    pose0=(0.0, 0.0, 0.0),
    *,
    text: str | None = None,
) -> Reference:
    """A reference from a CSV file (or from its content ``text``: ``path`` only names it).

    - Columns ``t,v_r,v_l``: the velocities (within ``[0.1, 1.4]``) are resampled linearly on the
      grid ``t_0 + k Ts`` (used as they are when ``t`` already is that grid) and integrated from
      ``pose0``.
    - Columns ``x,y`` (waypoints, at least two, consecutive ones distinct): a unicycle starting at
      the first waypoint, heading to the second, follows the polyline at constant ``speed`` with
      pure pursuit (look-ahead ``lookahead_m``), its turn rate limited so that both track
      velocities stay in ``[0.1, 1.4]``; it stops when it reaches the last waypoint.

    Raises
    ------
    ScenarioError
        Missing/unreadable file (``field="csv"``), missing or non-numeric column, out-of-range
        velocities, non-increasing ``t`` (``field`` names the column).
    """
    path = Path(path)
    cols = _read_columns(path, text)
    if "t" in cols:
        t = cols["t"]
        if np.any(np.diff(t) <= 0):
            raise ScenarioError(f"column t of {path} must be strictly increasing", field="t")
        for c in ("v_r", "v_l"):
            bad = (cols[c] < V_MIN - 1e-12) | (cols[c] > V_MAX + 1e-12)
            if np.any(bad):
                line = int(np.argmax(bad)) + 2
                raise ScenarioError(
                    f"line {line} of {path}: {c} = {cols[c][bad][0]!r} outside "
                    f"[{V_MIN}, {V_MAX}] m/s",
                    field=c,
                )
        _check_samples((t[-1] - t[0]) / Ts + 1, f"the times of {path} span "
                       f"{t[-1] - t[0]:.4g} s at Ts = {Ts}")  # fmt: skip
        n = int(math.floor((t[-1] - t[0]) / Ts + 1e-9)) + 1
        grid = t[0] + np.arange(n) * Ts
        if t.size == n and np.allclose(t, grid, rtol=0.0, atol=1e-9 * max(1.0, abs(t[-1]))):
            v_r, v_l = cols["v_r"], cols["v_l"]
        else:
            v_r, v_l = np.interp(grid, t, cols["v_r"]), np.interp(grid, t, cols["v_l"])
        return Reference.from_velocities(v_r, v_l, Ts, b, pose0=pose0, t0=float(t[0]))
    return _pure_pursuit(np.stack([cols["x"], cols["y"]], -1), path, Ts, b, speed, lookahead_m)


def _pure_pursuit(
    points: np.ndarray, path: Path, Ts: float, b: float, speed: float, lookahead: float
) -> Reference:
    if not V_MIN < speed < V_MAX:
        raise ScenarioError(
            f"speed must be in ({V_MIN}, {V_MAX}) m/s, got {speed!r}", field="speed"
        )
    seg = np.diff(points, axis=0)
    seg_len = np.hypot(seg[:, 0], seg[:, 1])
    if np.any(seg_len <= 1e-9):
        line = int(np.argmax(seg_len <= 1e-9)) + 3
        raise ScenarioError(f"line {line} of {path}: repeated waypoint", field="x")
    s_start = np.concatenate([[0.0], np.cumsum(seg_len)])
    total = float(s_start[-1])
    samples = total / (speed * Ts)
    _check_samples(samples, f"the waypoints of {path} span {total:.4g} m at {speed} m/s and "
                   f"Ts = {Ts}")  # fmt: skip
    if not samples * seg.shape[0] <= PURSUIT_WORK_MAX:
        raise ScenarioError(f"{path}: {seg.shape[0]} segments over {samples:.4g} samples cost "
                            f"more than {PURSUIT_WORK_MAX:.3g} steps to follow: fewer "
                            "waypoints or a longer Ts", field="trajectory")  # fmt: skip

    def point_at(s: float) -> np.ndarray:
        if s >= total:  # extend the last segment beyond the end
            return points[-1] + (s - total) * seg[-1] / seg_len[-1]
        j = int(np.searchsorted(s_start, s, side="right") - 1)
        return points[j] + (s - s_start[j]) * seg[j] / seg_len[j]

    def project(p: np.ndarray, s_prev: float) -> float:
        best_s, best_d = s_prev, np.inf
        for j in range(seg.shape[0]):
            if s_start[j + 1] < s_prev - 1e-9 or s_start[j] > s_prev + 2.0 * lookahead:
                continue  # only look forward, within a window (paths may cross themselves)
            tau = float(np.clip(np.dot(p - points[j], seg[j]) / seg_len[j] ** 2, 0.0, 1.0))
            d = float(np.hypot(*(points[j] + tau * seg[j] - p)))
            s = s_start[j] + tau * seg_len[j]
            if d < best_d and s >= s_prev - 1e-9:
                best_s, best_d = s, d
        return best_s

    omega_max = 2.0 * min(V_MAX - speed, speed - V_MIN) / b
    pose = np.array([points[0, 0], points[0, 1], math.atan2(seg[0, 1], seg[0, 0])])
    s_prog = 0.0
    omegas: list[float] = []
    max_steps = int(10 * total / (speed * Ts)) + 100
    while s_prog < total - 0.5 * speed * Ts and len(omegas) < max_steps:
        target = point_at(s_prog + lookahead)
        delta = target - pose[:2]
        alpha = float(wrap_angle(math.atan2(delta[1], delta[0]) - pose[2]))
        omega = float(np.clip(2.0 * speed * math.sin(alpha) / lookahead, -omega_max, omega_max))
        omegas.append(omega)
        pose = unicycle_arc(pose, speed, omega, Ts)
        s_prog = project(pose[:2], s_prog)
    omegas.append(0.0)
    omega = np.array(omegas)
    v_r = np.clip(speed + 0.5 * b * omega, V_MIN, V_MAX)
    v_l = np.clip(speed - 0.5 * b * omega, V_MIN, V_MAX)
    p0 = (points[0, 0], points[0, 1], math.atan2(seg[0, 1], seg[0, 0]))
    return Reference.from_velocities(v_r, v_l, Ts, b, pose0=p0)
