"""Longitudinal slip profiles for the simulations, and noisy slip measurements.

The paper's slip "varies within the range previously defined" with a mean of 16 % in simulation 1
and 10 % in simulation 2 (section 4; the exact profiles are not given). Two deterministic
generators (for a seed):

- :func:`smooth`: per track a sum of three sinusoids with seeded frequencies and phases, centred
  and scaled so that the sample mean is exactly ``mean`` and the largest deviation is ``spread``.
- :func:`abrupt`: piecewise-constant levels with jumps at seeded instants (terrain changes),
  centred and scaled the same way (time-weighted mean exactly ``mean``).

All values lie in ``[mean - spread, mean + spread] ⊂ [0, SLIP_MAX]`` with ``SLIP_MAX = 0.35``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from tubempc.errors import DimensionError

__all__ = ["SLIP_MAX", "SlipProfile", "smooth", "abrupt", "measure"]

SLIP_MAX = 0.35
MEASURED_MAX = 0.9

# distinct random streams for distinct generators sharing one scenario seed
_TAG_SMOOTH = 0x5109
_TAG_ABRUPT = 0x5A17


@dataclass(frozen=True, slots=True)
class SlipProfile:
    """True slip over a run, one sample per control step.

    Attributes
    ----------
    t : (T,) times [s].
    i_R, i_L : (T,) slip of the right and left track, in [0, 1).
    """

    t: np.ndarray
    i_R: np.ndarray
    i_L: np.ndarray

    def __post_init__(self) -> None:
        for name in ("t", "i_R", "i_L"):
            arr = np.array(getattr(self, name), dtype=float)
            if arr.ndim != 1:
                raise DimensionError(f"{name} must be (T,), got {arr.shape}")
            arr.flags.writeable = False
            object.__setattr__(self, name, arr)
        if not (self.t.shape == self.i_R.shape == self.i_L.shape):
            raise DimensionError(
                f"t, i_R, i_L must have equal shapes, got "
                f"{self.t.shape}, {self.i_R.shape}, {self.i_L.shape}"
            )
        both = np.concatenate([self.i_R, self.i_L])
        if not np.all(np.isfinite(both)) or np.any(both < 0.0) or np.any(both >= 1.0):
            raise ValueError("slip values must be finite and in [0, 1)")

    def __len__(self) -> int:
        return self.t.shape[0]

    def at(self, k: int) -> np.ndarray:
        """Slip ``(i_R, i_L)`` at step k (the last sample past the end). Returns (2,)."""
        k = min(max(int(k), 0), len(self) - 1)
        return np.array([self.i_R[k], self.i_L[k]])

    def as_array(self) -> np.ndarray:
        """(T, 2) array of ``(i_R, i_L)``."""
        return np.stack([self.i_R, self.i_L], axis=-1)

    @property
    def mean(self) -> float:
        """Mean slip over both tracks and all samples."""
        return float(0.5 * (self.i_R.mean() + self.i_L.mean()))


def _check(T: int, mean: float, spread: float, Ts: float) -> None:
    if isinstance(T, bool) or int(T) != T or T < 1:
        raise ValueError(f"T must be an integer >= 1, got {T!r}")
    if not (np.isfinite(Ts) and Ts > 0):
        raise ValueError(f"Ts must be > 0, got {Ts!r}")
    if not (np.isfinite(spread) and spread >= 0):
        raise ValueError(f"spread must be >= 0, got {spread!r}")
    if not (np.isfinite(mean) and mean - spread >= 0.0 and mean + spread <= SLIP_MAX):
        raise ValueError(
            f"need 0 <= mean - spread and mean + spread <= {SLIP_MAX}, "
            f"got mean={mean!r}, spread={spread!r}"
        )


def _normalise(z: np.ndarray, weights: np.ndarray | None = None) -> np.ndarray:
    """Centre (weighted mean 0) and scale to max |z| = 1 (a constant signal becomes 0)."""
    z = z - np.average(z, weights=weights)
    peak = np.max(np.abs(z))
    return z / peak if peak > 0 else z


def smooth(
    seed: int, T: int, mean: float = 0.16, spread: float = 0.04, Ts: float = 0.35
) -> SlipProfile:
    """Smoothly varying slip (sums of sinusoids with seeded periods 20-120 s and phases).

    Parameters
    ----------
    seed : random seed. T : number of samples. mean : exact sample mean of each track's slip.
    spread : largest deviation from the mean. Ts : sampling period [s].
    """
    _check(T, mean, spread, Ts)
    rng = np.random.default_rng([int(seed), _TAG_SMOOTH])
    t = np.arange(int(T)) * Ts
    tracks = []
    for _ in range(2):
        periods = rng.uniform(20.0, 120.0, size=3)
        phases = rng.uniform(0.0, 2 * np.pi, size=3)
        amps = rng.uniform(0.5, 1.0, size=3)
        z = sum(a * np.sin(2 * np.pi * t / p + f) for a, p, f in zip(amps, periods, phases))
        tracks.append(mean + spread * _normalise(np.asarray(z, dtype=float)))
    return SlipProfile(t, np.clip(tracks[0], 0.0, SLIP_MAX), np.clip(tracks[1], 0.0, SLIP_MAX))


def abrupt(
    seed: int,
    T: int,
    mean: float = 0.10,
    spread: float = 0.05,
    n_jumps: int = 5,
    Ts: float = 0.35,
) -> SlipProfile:
    """Piecewise-constant slip with ``n_jumps`` seeded jumps (shared by both tracks).

    Each segment draws independent levels for the two tracks; the levels are centred and scaled
    so that the time average of each track is exactly ``mean`` and the largest deviation is
    ``spread`` (a single segment is the constant ``mean``).
    """
    _check(T, mean, spread, Ts)
    if isinstance(n_jumps, bool) or int(n_jumps) != n_jumps or n_jumps < 0:
        raise ValueError(f"n_jumps must be an integer >= 0, got {n_jumps!r}")
    rng = np.random.default_rng([int(seed), _TAG_ABRUPT])
    T = int(T)
    t = np.arange(T) * Ts
    n_jumps = min(int(n_jumps), T - 1)
    cuts = np.sort(rng.choice(np.arange(1, T), size=n_jumps, replace=False)) if n_jumps else []
    edges = np.concatenate([[0], cuts, [T]]).astype(int)
    lengths = np.diff(edges)
    tracks = []
    for _ in range(2):
        levels = _normalise(rng.uniform(-1.0, 1.0, size=lengths.size), weights=lengths)
        tracks.append(mean + spread * np.repeat(levels, lengths))
    return SlipProfile(t, np.clip(tracks[0], 0.0, SLIP_MAX), np.clip(tracks[1], 0.0, SLIP_MAX))


def measure(slip, rng: np.random.Generator, noise_std: float) -> np.ndarray:
    """Noisy slip measurement: ``slip + N(0, noise_std²)`` clipped to ``[0, 0.9]``.

    Parameters
    ----------
    slip : (..., 2) array of true slips, or a :class:`SlipProfile` (then (T, 2)).
    rng : numpy random generator (the caller owns the stream).
    noise_std : standard deviation of the additive Gaussian noise (>= 0).
    """
    if not (np.isfinite(noise_std) and noise_std >= 0):
        raise ValueError(f"noise_std must be >= 0, got {noise_std!r}")
    arr = slip.as_array() if isinstance(slip, SlipProfile) else np.asarray(slip, dtype=float)
    noisy = arr + (rng.normal(0.0, noise_std, size=arr.shape) if noise_std > 0 else 0.0)
    return np.clip(noisy, 0.0, MEASURED_MAX)
