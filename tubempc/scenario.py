"""Scenarios: TOML files → validated, immutable dataclasses.

A scenario file has the sections below; every key is optional and defaults to the paper's
parameter table (section 4; reference notes §3). Angles are in **degrees in the file** and in
radians in the dataclasses. Unknown sections and keys are rejected; every value is checked for
type, finiteness and range, and a bad one raises :class:`~tubempc.errors.ScenarioError` whose
``field`` is ``"section.key"``::

    [scenario]   name (default: the file stem), seed (int >= 0), description
    [trajectory] kind = "challenging" | "agriculture" | "csv"; csv (path, relative to the TOML
                 file, only with kind = "csv"); speed (waypoint CSVs, m/s); steps (optional cap
                 on the number of control steps); distance_m (optional target length);
                 csv_text (the CSV's content instead of reading csv: what a run's announcement
                 carries, Scenario.self_contained)
    [robot]      b, Ts, v_track_max, substeps
    [controller] N, Q (3 diagonal entries), R (2), Phi (3), Lambda (2)
    [sets]       W, E (half-widths: m, m, deg), gamma ([lo, hi] m/s), slip_nominal,
                 design_slip_range ([lo, hi], the slip range of the input set used to design Ω)
    [slip]       kind = "smooth" | "abrupt" | "constant"; mean; spread; measurement_noise_std;
                 n_jumps (abrupt only)
    [noise]      state_std (m, m, deg: std of the noise added to the measured pose)
    [lf]         beta, xi
    [initial]    pose (m, m, deg)

Defaults that the paper does not give (documented choices): slip spread 0.04, slip measurement
noise std 0.005, pose noise std (1 mm, 1 mm, 0.05°) — all chosen so that their effect on one step
stays inside the paper's ``W`` (±3.5 mm, ±0.25°); design slip range [0, 0.2] (notes §7).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from tubempc.errors import ScenarioError
from tubempc.robot import slip as slip_mod
from tubempc.robot import trajectories
from tubempc.robot.model import RobotParams
from tubempc.toml_files import Section, list_shipped, read_toml

__all__ = [
    "TrajectorySpec",
    "ControllerParams",
    "SetParams",
    "SlipSpec",
    "NoiseSpec",
    "LFParams",
    "Scenario",
    "load_scenario",
    "scenario_from_dict",
    "list_scenarios",
    "scenario_hash",
    "build_reference",
    "build_slip",
]

TRAJECTORY_KINDS = ("challenging", "agriculture", "csv")
MAX_CSV_TEXT_BYTES = 48 * 1024
"""Largest trajectory CSV a scenario carries as text (a run's announcement is at most 64 KiB)."""
SLIP_KINDS = ("smooth", "abrupt", "constant")
DEFAULT_DISTANCE_M = {"challenging": 70.0, "agriculture": 160.0}


@dataclass(frozen=True, slots=True)
class TrajectorySpec:
    """Which reference to build. ``csv`` is a resolved path (kind "csv" only); ``csv_text``
    the file's content when the scenario carries it (a run's announcement: the path is then
    only its name, never opened)."""

    kind: str = "challenging"
    csv: str | None = None
    speed: float = 0.8
    steps: int | None = None
    distance_m: float | None = None
    csv_text: str | None = None


@dataclass(frozen=True, slots=True)
class ControllerParams:
    """Horizon and weights: ``Q, R`` for the local gain / LMI, ``Phi, Lambda`` for the MPC cost."""

    N: int = 3
    Q: tuple[float, ...] = (1.0, 1.0, 0.0001)
    R: tuple[float, ...] = (1.0, 1.0)
    Phi: tuple[float, ...] = (1.0, 1.0, 0.0001)
    Lambda: tuple[float, ...] = (1.0, 1.0)

    def matrices(self) -> dict[str, np.ndarray]:
        """``{"Q": (3,3), "R": (2,2), "Phi": (3,3), "Lambda": (2,2)}`` diagonal matrices."""
        return {k: np.diag(getattr(self, k)) for k in ("Q", "R", "Phi", "Lambda")}


@dataclass(frozen=True, slots=True)
class SetParams:
    """Sets of the design, SI units and radians: ``W``, ``E`` half-widths ``(m, m, rad)``."""

    W: tuple[float, float, float] = (0.0035, 0.0035, math.radians(0.25))
    E: tuple[float, float, float] = (0.5, 0.5, math.radians(20.0))
    gamma: tuple[float, float] = (0.1, 1.4)
    slip_nominal: float = 0.10
    design_slip_range: tuple[float, float] = (0.0, 0.1)


@dataclass(frozen=True, slots=True)
class SlipSpec:
    """True slip profile and its measurement noise."""

    kind: str = "smooth"
    mean: float = 0.10
    spread: float = 0.04
    measurement_noise_std: float = 0.005
    n_jumps: int = 5


@dataclass(frozen=True, slots=True)
class NoiseSpec:
    """Standard deviation of the noise added to the measured pose ``(m, m, rad)``."""

    state_std: tuple[float, float, float] = (0.001, 0.001, math.radians(0.05))


@dataclass(frozen=True, slots=True)
class LFParams:
    """Linear feedback controller (notes §5)."""

    beta: float = 1.0
    xi: float = 0.6


@dataclass(frozen=True, slots=True)
class Scenario:
    """A validated scenario (SI units, radians). Build it with :func:`load_scenario`."""

    name: str = "default"
    seed: int = 0
    description: str = ""
    trajectory: TrajectorySpec = field(default_factory=TrajectorySpec)
    robot: RobotParams = field(default_factory=RobotParams)
    controller: ControllerParams = field(default_factory=ControllerParams)
    sets: SetParams = field(default_factory=SetParams)
    slip: SlipSpec = field(default_factory=SlipSpec)
    noise: NoiseSpec = field(default_factory=NoiseSpec)
    lf: LFParams = field(default_factory=LFParams)
    initial_pose: tuple[float, float, float] = (0.0, 0.0, 0.0)

    @property
    def horizon(self) -> int:
        return self.controller.N

    @property
    def W_half(self) -> np.ndarray:
        """(3,) half-widths of W [m, m, rad]."""
        return np.array(self.sets.W)

    @property
    def E_half(self) -> np.ndarray:
        """(3,) half-widths of E [m, m, rad]."""
        return np.array(self.sets.E)

    def to_dict(self) -> dict[str, Any]:
        """JSON-able nested dict in the file's layout and units (degrees); loads back equal."""
        t = self.trajectory
        traj: dict[str, Any] = {"kind": t.kind, "speed": t.speed}
        for key in ("csv", "steps", "distance_m", "csv_text"):
            if getattr(t, key) is not None:
                traj[key] = getattr(t, key)
        s = self.sets
        return {
            "scenario": {"name": self.name, "seed": self.seed, "description": self.description},
            "trajectory": traj,
            "robot": {
                "b": self.robot.b,
                "Ts": self.robot.Ts,
                "v_track_max": self.robot.v_track_max,
                "substeps": self.robot.substeps,
            },
            "controller": {
                "N": self.controller.N,
                "Q": list(self.controller.Q),
                "R": list(self.controller.R),
                "Phi": list(self.controller.Phi),
                "Lambda": list(self.controller.Lambda),
            },
            "sets": {
                "W": _to_deg3(s.W),
                "E": _to_deg3(s.E),
                "gamma": list(s.gamma),
                "slip_nominal": s.slip_nominal,
                "design_slip_range": list(s.design_slip_range),
            },
            "slip": {
                "kind": self.slip.kind,
                "mean": self.slip.mean,
                "spread": self.slip.spread,
                "measurement_noise_std": self.slip.measurement_noise_std,
                **({"n_jumps": self.slip.n_jumps} if self.slip.kind == "abrupt" else {}),
            },
            "noise": {"state_std": _to_deg3(self.noise.state_std)},
            "lf": {"beta": self.lf.beta, "xi": self.lf.xi},
            "initial": {"pose": _to_deg3(self.initial_pose)},
        }

    def self_contained(self) -> Scenario:
        """The same scenario carrying the content of its trajectory's CSV file
        (``trajectory.csv_text``), so that it needs no file on another machine: what a run's
        announcement carries. Raises :class:`ScenarioError` if the file cannot be read."""
        t = self.trajectory
        if t.kind != "csv" or t.csv_text is not None:
            return self
        path = Path(t.csv)
        try:
            text = path.read_text()
        except (OSError, UnicodeDecodeError) as exc:
            raise ScenarioError(f"cannot read CSV file {path}: {exc}", "trajectory.csv") from exc
        if len(text.encode()) > MAX_CSV_TEXT_BYTES:
            raise ScenarioError(
                f"CSV file {path} is larger than {MAX_CSV_TEXT_BYTES} bytes: a run's "
                "announcement cannot carry it", "trajectory.csv",
            )  # fmt: skip
        return dataclasses.replace(self, trajectory=dataclasses.replace(t, csv_text=text))

    @property
    def content_hash(self) -> str:
        """Same as :func:`scenario_hash`."""
        return scenario_hash(self)


def _deg(x: float) -> float:
    return float(f"{math.degrees(x):.12g}")


def _to_deg3(v) -> list[float]:
    return [float(v[0]), float(v[1]), _deg(v[2])]


def scenario_hash(scenario: Scenario) -> str:
    """SHA-256 (hex) of the canonical JSON of :meth:`Scenario.to_dict`."""
    text = json.dumps(scenario.to_dict(), sort_keys=True, separators=(",", ":"), allow_nan=False)
    return hashlib.sha256(text.encode()).hexdigest()


_SECTIONS = {
    "scenario": ("name", "seed", "description"),
    "trajectory": ("kind", "csv", "speed", "steps", "distance_m", "csv_text"),
    "robot": ("b", "Ts", "v_track_max", "substeps"),
    "controller": ("N", "Q", "R", "Phi", "Lambda"),
    "sets": ("W", "E", "gamma", "slip_nominal", "design_slip_range"),
    "slip": ("kind", "mean", "spread", "measurement_noise_std", "n_jumps"),
    "noise": ("state_std",),
    "lf": ("beta", "xi"),
    "initial": ("pose",),
}


def _rad3(v: tuple[float, ...]) -> tuple[float, float, float]:
    return (v[0], v[1], math.radians(v[2]))


def scenario_from_dict(
    data: dict, base_dir: str | Path | None = None, default_name: str = "default"
) -> Scenario:
    """Validate a nested dict (the TOML layout, degrees) and build a :class:`Scenario`.

    ``base_dir`` resolves a relative ``trajectory.csv``; ``default_name`` is used when
    ``scenario.name`` is absent.
    """
    if not isinstance(data, dict):
        raise ScenarioError(f"a scenario must be a table, got {type(data).__name__}")
    unknown = sorted(set(data) - set(_SECTIONS))
    if unknown:
        raise ScenarioError(
            f"unknown section (allowed: {', '.join(_SECTIONS)})", field=str(unknown[0])
        )
    sec = {name: Section(data.get(name, {}), name, keys) for name, keys in _SECTIONS.items()}
    d = Scenario()

    s = sec["scenario"]
    name = s.string("name", default_name)
    if not name or not name.strip():
        raise ScenarioError("must not be empty", field="scenario.name")
    seed = s.integer("seed", d.seed, lo=0, hi=2**63 - 1)
    description = s.string("description", d.description)

    t = sec["trajectory"]
    kind = t.string("kind", d.trajectory.kind, TRAJECTORY_KINDS)
    csv_path = t.string("csv", None)
    csv_text = t.string("csv_text", None)
    if csv_text is not None and (kind != "csv" or len(csv_text.encode()) > MAX_CSV_TEXT_BYTES):
        raise ScenarioError(f'only with kind = "csv", at most {MAX_CSV_TEXT_BYTES} bytes',
                            field="trajectory.csv_text")  # fmt: skip
    if kind == "csv":
        if csv_path is None or not csv_path.strip():
            raise ScenarioError('required when trajectory.kind = "csv"', field="trajectory.csv")
        p = Path(csv_path)
        if not p.is_absolute() and base_dir is not None and csv_text is None:
            p = Path(base_dir) / p
        csv_path = str(p)
    elif csv_path is not None:
        raise ScenarioError(f'only allowed with kind = "csv" (kind is {kind!r})', "trajectory.csv")
    speed = t.number(
        "speed", d.trajectory.speed, trajectories.V_MIN, trajectories.V_MAX, True, True
    )
    steps = t.integer("steps", None, lo=1, hi=10_000_000)
    distance = t.number("distance_m", None, 0.0, 1e6, lo_open=True)
    if distance is not None and kind == "csv":
        raise ScenarioError('not used with kind = "csv"', field="trajectory.distance_m")
    trajectory = TrajectorySpec(kind, csv_path, speed, steps, distance, csv_text)

    r = sec["robot"]
    robot = RobotParams(
        b=r.number("b", d.robot.b, 0.0, 100.0, lo_open=True),
        Ts=r.number("Ts", d.robot.Ts, 0.0, 100.0, lo_open=True),
        v_track_max=r.number("v_track_max", d.robot.v_track_max, 0.0, 100.0, lo_open=True),
        substeps=r.integer("substeps", d.robot.substeps, lo=1, hi=10_000),
    )

    c = sec["controller"]
    dc = d.controller
    controller = ControllerParams(
        N=c.integer("N", dc.N, lo=1, hi=1000),
        Q=c.vector("Q", dc.Q, 3, lo=0.0),
        R=c.vector("R", dc.R, 2, lo=0.0, lo_open=True),
        Phi=c.vector("Phi", dc.Phi, 3, lo=0.0),
        Lambda=c.vector("Lambda", dc.Lambda, 2, lo=0.0, lo_open=True),
    )

    st = sec["sets"]
    ds = d.sets
    W = _rad3(st.vector("W", _to_deg3(ds.W), 3, lo=0.0, lo_open=True))
    E = _rad3(st.vector("E", _to_deg3(ds.E), 3, lo=0.0, lo_open=True))
    if E[2] >= math.radians(90.0):
        raise ScenarioError("element 2 (e_θ half-width) must be < 90 degrees", field="sets.E")
    if any(w >= e for w, e in zip(W, E)):
        raise ScenarioError("each half-width of W must be smaller than that of E", field="sets.W")
    gamma = st.vector("gamma", ds.gamma, 2, lo=0.0, lo_open=True)
    if not gamma[0] < gamma[1]:
        raise ScenarioError(f"must satisfy lo < hi, got {list(gamma)}", field="sets.gamma")
    if gamma[1] > robot.v_track_max:
        raise ScenarioError(
            f"upper bound {gamma[1]} exceeds robot.v_track_max {robot.v_track_max}",
            field="sets.gamma",
        )
    slip_nominal = st.number("slip_nominal", ds.slip_nominal, 0.0, 1.0, hi_open=True)
    dsr = st.vector("design_slip_range", ds.design_slip_range, 2, lo=0.0)
    if not dsr[0] <= dsr[1] < 1.0:
        raise ScenarioError(
            f"must satisfy 0 <= lo <= hi < 1, got {list(dsr)}", field="sets.design_slip_range"
        )
    sets = SetParams(W, E, gamma, slip_nominal, dsr)

    sl = sec["slip"]
    dsl = d.slip
    slip_kind = sl.string("kind", dsl.kind, SLIP_KINDS)
    mean = sl.number("mean", dsl.mean, 0.0, slip_mod.SLIP_MAX)
    spread = sl.number("spread", dsl.spread, 0.0, slip_mod.SLIP_MAX)
    if mean - spread < 0.0 or mean + spread > slip_mod.SLIP_MAX:
        raise ScenarioError(
            f"mean ± spread must stay in [0, {slip_mod.SLIP_MAX}], got {mean} ± {spread}",
            field="slip.spread",
        )
    noise_std = sl.number("measurement_noise_std", dsl.measurement_noise_std, 0.0, 0.2)
    n_jumps = sl.integer("n_jumps", dsl.n_jumps, lo=0, hi=100_000)
    if sl.has("n_jumps") and slip_kind != "abrupt":
        raise ScenarioError('only used with kind = "abrupt"', field="slip.n_jumps")
    slip = SlipSpec(slip_kind, mean, spread, noise_std, n_jumps)

    nz = sec["noise"]
    noise = NoiseSpec(_rad3(nz.vector("state_std", _to_deg3(d.noise.state_std), 3, lo=0.0)))

    lf_sec = sec["lf"]
    lf = LFParams(
        beta=lf_sec.number("beta", d.lf.beta, 0.0, 1e6, lo_open=True),
        xi=lf_sec.number("xi", d.lf.xi, 0.0, 1e6, lo_open=True),
    )

    init = sec["initial"]
    pose = _rad3(init.vector("pose", (0.0, 0.0, 0.0), 3, lo=-1e6, hi=1e6))

    return Scenario(
        name=name,
        seed=seed,
        description=description,
        trajectory=trajectory,
        robot=robot,
        controller=controller,
        sets=sets,
        slip=slip,
        noise=noise,
        lf=lf,
        initial_pose=pose,
    )


def list_scenarios() -> list[str]:
    """Names of the scenarios shipped in ``tubempc/scenarios``."""
    return list_shipped("scenarios")


def load_scenario(name_or_path: str | Path) -> Scenario:
    """Load and validate a scenario: a shipped name (``"challenging"``) or a path to a TOML file.

    Raises
    ------
    ScenarioError
        Unknown name, missing/unreadable file, invalid TOML, or any invalid field (``field``).
    """
    data, base_dir, stem, _ = read_toml(name_or_path, "scenarios", "scenario")
    return scenario_from_dict(data, base_dir=base_dir, default_name=stem)


def build_reference(scenario: Scenario) -> trajectories.Reference:
    """The scenario's reference (deterministic for ``scenario.seed``), cut to ``steps`` samples."""
    t, r = scenario.trajectory, scenario.robot
    if t.kind == "csv":
        try:
            ref = trajectories.from_csv(t.csv, Ts=r.Ts, b=r.b, speed=t.speed, text=t.csv_text)
        except ScenarioError as exc:
            raise ScenarioError(exc.args[0], field="trajectory.csv") from exc
    else:
        generator = (
            trajectories.challenging if t.kind == "challenging" else trajectories.agriculture
        )
        distance = t.distance_m if t.distance_m is not None else DEFAULT_DISTANCE_M[t.kind]
        ref = generator(scenario.seed, Ts=r.Ts, b=r.b, distance_m=distance)
    if t.steps is not None:
        if t.steps > len(ref):
            raise ScenarioError(
                f"{t.steps} steps requested but the reference has {len(ref)} samples",
                field="trajectory.steps",
            )
        ref = ref.truncated(t.steps)
    return ref


def build_slip(scenario: Scenario, T: int | None = None) -> slip_mod.SlipProfile:
    """The scenario's true slip profile with ``T`` samples (default: the reference's length)."""
    if T is None:
        T = len(build_reference(scenario))
    s, Ts = scenario.slip, scenario.robot.Ts
    if s.kind == "smooth":
        return slip_mod.smooth(scenario.seed, T, s.mean, s.spread, Ts=Ts)
    if s.kind == "abrupt":
        return slip_mod.abrupt(scenario.seed, T, s.mean, s.spread, n_jumps=s.n_jumps, Ts=Ts)
    level = np.full(int(T), s.mean)
    return slip_mod.SlipProfile(np.arange(int(T)) * Ts, level, level.copy())
