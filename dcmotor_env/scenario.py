"""Operating conditions: initial speed, set-point and load (constants or piecewise-constant profiles).

JSON form (the same keys are ``env.reset(options=...)`` keys)::

    {"omega0_rpm": 500, "setpoint_rpm": 1500, "load_torque_nm": 0.2, "duration_s": 1.5}
    {"omega0_rpm": 500, "setpoint_rpm": [[0, 1500], [1, 2000]], "load_torque_nm": [[0, 0.1], [1, 0.4]],
     "duration_s": 2.0}
    {"scenario": "trial3", "seed": 7}
"""

from __future__ import annotations

import itertools
import numbers
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from dcmotor_env import validate as v
from dcmotor_env.params import CONTROL_DT_S, SIM_DT_S, PlantConfig

Profile = tuple[tuple[float, float], ...]
ProfileLike = float | int | Sequence[Sequence[float]] | Profile

#: The paper's sampling ranges (Section V.F).
OMEGA0_RANGE_RPM = (500.0, 3000.0)
SETPOINT_RANGE_RPM = (0.0, 3000.0)
LOAD_RANGE_NM = (0.0, 0.5)
DEFAULT_DURATION_S = 1.5
MAX_DURATION_S = 3600.0
#: |load torque| [N m] a scenario may ask for: 2,000x the paper's range, and small enough that the initial
#: current i0 = T_L / Kt and the features computed from it stay finite in float32
MAX_LOAD_NM = 1e3

#: Trial 3 (Section VI): set-points on [0,1), [1,2), ... s, loads redrawn at t = 0 and each change.
TRIAL3_SETPOINTS_RPM = (1500.0, 2000.0, 2500.0, 2100.0, 1700.0)
TRIAL3_LOAD_RANGE_NM = (0.05, 0.5)

#: the paper's time grid (1e-4 s simulation, 0.01 s control), for the plant-free step counts
_PAPER_GRID = PlantConfig()

KEYS = frozenset({"omega0_rpm", "setpoint_rpm", "load_torque_nm", "duration_s"})
NAMED_KEYS = frozenset({"scenario", "seed"})


def _on_grid(x: float, step: float) -> bool:
    r = x / step
    return abs(r - round(r)) <= 1e-6


def _profile(name: str, value: Any, duration: float) -> Profile:
    if isinstance(value, numbers.Real) and not isinstance(value, bool):  # numpy scalars included
        return ((0.0, v.finite("Scenario", name, value)),)
    if isinstance(value, np.ndarray):
        value = value.tolist()
    if not isinstance(value, (list, tuple)) or len(value) == 0:
        raise ValueError(
            f"Scenario.{name} = {value!r}: must be a number or a non-empty list of [t_s, value] pairs"
        )
    out: list[tuple[float, float]] = []
    for item in value:
        if not isinstance(item, (list, tuple)) or len(item) != 2:
            raise ValueError(f"Scenario.{name}: entry {item!r} must be a [t_s, value] pair")
        t = v.finite("Scenario", f"{name}[t]", item[0])
        x = v.finite("Scenario", f"{name}[value]", item[1])
        out.append((t, x))
    if out[0][0] != 0.0:
        raise ValueError(f"Scenario.{name}: the profile must start at t = 0, got t = {out[0][0]!r}")
    for (t0, _), (t1, _) in itertools.pairwise(out):
        if not t1 > t0:
            raise ValueError(f"Scenario.{name}: profile times must increase strictly, got {t0!r} then {t1!r}")
    for t, _ in out:
        if t >= duration:
            raise ValueError(
                f"Scenario.{name}: change at t = {t!r} s is not before duration_s = {duration!r}"
            )
        if not _on_grid(t, SIM_DT_S):
            raise ValueError(
                f"Scenario.{name}: change at t = {t!r} s is not on the {SIM_DT_S} s simulation grid"
            )
    return tuple(out)


def check_setpoint_range(r: Any) -> tuple[float, float]:
    """``r`` as (lo, hi) rpm, refused unless SETPOINT_RANGE_RPM[0] <= lo < hi <= SETPOINT_RANGE_RPM[1]."""
    lo0, hi0 = SETPOINT_RANGE_RPM
    try:
        if isinstance(r, (str, bytes)) or any(isinstance(x, (bool, str, bytes)) for x in r):
            raise TypeError
        lo, hi = (float(x) for x in r)
    except (TypeError, ValueError):
        raise ValueError(f"setpoint_range_rpm = {r!r}: must be two numbers (lo, hi)") from None
    if not lo0 <= lo < hi <= hi0:
        raise ValueError(f"setpoint_range_rpm = {r!r}: must satisfy {lo0:g} <= lo < hi <= {hi0:g}")
    return lo, hi


@dataclass(frozen=True)
class Scenario:
    """One operating condition. Speeds in rpm, torque in N m, time in s.

    ``setpoint_rpm`` and ``load_torque_nm`` are numbers or piecewise-constant profiles
    ``((t_s, value), ...)`` starting at t = 0; they are stored as profiles. ``duration_s`` must be a whole
    number of 0.01 s control intervals. ``name``/``seed`` record where a named trial came from.
    """

    omega0_rpm: float
    setpoint_rpm: ProfileLike
    load_torque_nm: ProfileLike
    duration_s: float = DEFAULT_DURATION_S
    name: str | None = None
    seed: int | None = None

    def __post_init__(self) -> None:
        d = v.positive("Scenario", "duration_s", self.duration_s)
        if d > MAX_DURATION_S:
            raise ValueError(f"Scenario.duration_s = {self.duration_s!r}: must be <= {MAX_DURATION_S}")
        if not _on_grid(d, CONTROL_DT_S):
            raise ValueError(
                f"Scenario.duration_s = {self.duration_s!r}: must be a whole number of {CONTROL_DT_S} s steps"
            )
        object.__setattr__(self, "duration_s", round(d / CONTROL_DT_S) * CONTROL_DT_S)
        object.__setattr__(self, "omega0_rpm", v.finite("Scenario", "omega0_rpm", self.omega0_rpm))
        # a number stays a number; a profile is stored as a tuple of (t_s, value) pairs
        for name in ("setpoint_rpm", "load_torque_nm"):
            p = _profile(name, getattr(self, name), d)
            raw = getattr(self, name)
            constant = isinstance(raw, (int, float, np.floating, np.integer)) and not isinstance(raw, bool)
            object.__setattr__(self, name, p[0][1] if constant else p)
        big = [x for _, x in self.load_profile if abs(x) > MAX_LOAD_NM]
        if big:
            raise ValueError(f"Scenario.load_torque_nm = {big[0]!r}: |T_L| must be <= {MAX_LOAD_NM:g} N m")
        if self.seed is not None and (
            isinstance(self.seed, bool) or not isinstance(self.seed, (int, np.integer)) or self.seed < 0
        ):
            raise ValueError(f"Scenario.seed = {self.seed!r}: must be an int >= 0 or None")
        if self.seed is not None:
            object.__setattr__(self, "seed", int(self.seed))  # np.int64(3) is stored (and written) as 3
        if self.name is not None and (
            not isinstance(self.name, str) or any(not c.isprintable() for c in self.name)
        ):  # it is a column of the CSV and a cell of report.md
            raise ValueError(f"Scenario.name = {self.name!r}: must be a printable string (one line) or None")

    # -- views ---------------------------------------------------------------------------------------
    @property
    def setpoint_profile(self) -> Profile:
        """The set-point as ``((t_s, rpm), ...)`` whether it was given as a number or a profile."""
        return _as_profile(self.setpoint_rpm)

    @property
    def load_profile(self) -> Profile:
        return _as_profile(self.load_torque_nm)

    def grid(self, plant: PlantConfig) -> tuple[int, int]:
        """``(n_steps, n_substeps)``: control intervals and simulation steps of this scenario on
        ``plant``'s ``control_dt_s`` and ``dt_s``. A duration that is not a whole number of control
        intervals, or a change between two simulation steps, is refused (never silently shifted)."""
        if not _on_grid(self.duration_s, plant.control_dt_s):
            raise ValueError(
                f"Scenario.duration_s = {self.duration_s!r}: must be a whole number of the plant's"
                f" control_dt_s = {plant.control_dt_s!r} s"
            )
        for name, prof in (("setpoint_rpm", self.setpoint_profile), ("load_torque_nm", self.load_profile)):
            for t, _ in prof:
                if not _on_grid(t, plant.dt_s):
                    raise ValueError(
                        f"Scenario.{name}: change at t = {t!r} s is not on the plant's"
                        f" dt_s = {plant.dt_s!r} s grid"
                    )
        n_steps = round(self.duration_s / plant.control_dt_s)
        return n_steps, n_steps * plant.substeps_per_control

    @property
    def n_steps(self) -> int:
        """Number of control intervals on the paper's grid (0.01 s); other plants: ``grid(plant)``."""
        return self.grid(_PAPER_GRID)[0]

    @property
    def n_substeps(self) -> int:
        """Number of simulation steps on the paper's grid (1e-4 s); other plants: ``grid(plant)``."""
        return self.grid(_PAPER_GRID)[1]

    @property
    def is_step(self) -> bool:
        """A single set-point (one metrics segment)."""
        return len(self.setpoint_profile) == 1

    def setpoint_at(self, t_s: float) -> float:
        return _value_at(self.setpoint_profile, t_s)

    def load_at(self, t_s: float) -> float:
        return _value_at(self.load_profile, t_s)

    # -- construction ---------------------------------------------------------------------------------
    @classmethod
    def trial(cls, n: int | str, seed: int | None = None) -> Scenario:
        """The paper's trials: 1 (low speed), 2 (high speed), 3 (variable speed and load, seeded loads).

        Trial 3 draws its five loads from ``np.random.default_rng(seed)`` (seed 0 when None).
        """
        key = str(n).removeprefix("trial")
        if seed is not None and key in ("1", "2"):  # it would be silently ignored
            raise ValueError(f"seed = {seed!r}: only Trial 3 has a seed (its loads); trial {key} has none")
        if key == "1":
            return cls(500.0, 1500.0, 0.2, 1.5, name="trial1")
        if key == "2":
            return cls(1000.0, 2000.0, 0.05, 1.5, name="trial2")
        if key == "3":
            s = 0 if seed is None else seed
            if isinstance(s, bool) or not isinstance(s, (int, np.integer)) or s < 0:
                raise ValueError(f"seed = {seed!r}: must be a non-negative int or None")
            loads = np.random.default_rng(int(s)).uniform(
                *TRIAL3_LOAD_RANGE_NM, size=len(TRIAL3_SETPOINTS_RPM)
            )
            sp = tuple((float(k), x) for k, x in enumerate(TRIAL3_SETPOINTS_RPM))
            tl = tuple((float(k), float(x)) for k, x in enumerate(loads))
            return cls(500.0, sp, tl, 5.0, name="trial3", seed=int(s))
        raise ValueError(f"trial = {n!r}: must be 1, 2, 3 or 'trial1' | 'trial2' | 'trial3'")

    @classmethod
    def sample(
        cls,
        rng: np.random.Generator,
        duration_s: float = DEFAULT_DURATION_S,
        setpoint_range_rpm: tuple[float, float] = SETPOINT_RANGE_RPM,
    ) -> Scenario:
        """A random condition from the paper's ranges (omega0, then set-point, then load); the set-point
        from ``setpoint_range_rpm`` (``check_setpoint_range``) instead when given."""
        lo, hi = check_setpoint_range(setpoint_range_rpm)
        w0 = float(rng.uniform(*OMEGA0_RANGE_RPM))
        sp = float(rng.uniform(lo, hi))
        tl = float(rng.uniform(*LOAD_RANGE_NM))
        return cls(w0, sp, tl, duration_s)

    @classmethod
    def heldout(
        cls, n: int, seed: int, setpoint_range_rpm: tuple[float, float] = SETPOINT_RANGE_RPM
    ) -> list[Scenario]:
        """``n`` random conditions; condition i depends only on (seed, i), not on n. With a
        ``setpoint_range_rpm`` inside the paper's, the set-points are drawn from it (the same draws of
        omega0 and load)."""
        if n < 0:
            raise ValueError(f"n = {n!r}: must be >= 0")
        check_setpoint_range(setpoint_range_rpm)
        root = np.random.SeedSequence(seed)
        return [
            cls.sample(np.random.default_rng(s), setpoint_range_rpm=setpoint_range_rpm) for s in root.spawn(n)
        ]

    @classmethod
    def from_dict(cls, d: Mapping[str, Any], rng: np.random.Generator | None = None) -> Scenario:
        """Parse the JSON form. Keys missing from an explicit condition are drawn from ``rng`` (paper ranges);
        without ``rng`` they are an error (``duration_s`` defaults to 1.5)."""
        if not isinstance(d, Mapping):
            raise ValueError(f"scenario must be a mapping, got {type(d).__name__}")
        if "scenario" in d:
            v.reject_unknown("scenario", d, NAMED_KEYS)
            try:
                return cls.trial(d["scenario"], seed=d.get("seed"))
            except ValueError as e:  # name the key the user wrote ("trial = x" -> "scenario = x")
                raise ValueError(f"scenario: {e}") from None
        v.reject_unknown("scenario", d, KEYS | {"name", "seed"})
        missing = [k for k in ("omega0_rpm", "setpoint_rpm", "load_torque_nm") if k not in d]
        if "seed" in d and missing:
            # it records where a named trial came from; it draws nothing (reset(seed=...) seeds the draws)
            raise ValueError(
                f"scenario: seed = {d['seed']!r} draws nothing here: the missing key(s) {missing} are drawn"
                " from the env's generator (reset(seed=...)); a seed is for {'scenario': 'trial3', 'seed': S}"
            )
        if missing:
            if rng is None:
                raise ValueError(f"scenario: missing key(s) {missing}")
            drawn = cls.sample(rng).to_dict()
            d = {**{k: drawn[k] for k in missing}, **d}
        return cls(
            d["omega0_rpm"],
            d["setpoint_rpm"],
            d["load_torque_nm"],
            d.get("duration_s", DEFAULT_DURATION_S),
            name=d.get("name"),
            seed=d.get("seed"),
        )

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready form: numbers for constants, ``[[t, value], ...]`` for profiles."""

        def enc(v: ProfileLike) -> float | list[list[float]]:
            return [[t, x] for t, x in v] if isinstance(v, tuple) else float(v)  # type: ignore[arg-type]

        out: dict[str, Any] = {
            "omega0_rpm": self.omega0_rpm,
            "setpoint_rpm": enc(self.setpoint_rpm),
            "load_torque_nm": enc(self.load_torque_nm),
            "duration_s": self.duration_s,
        }
        if self.name is not None:
            out["name"] = self.name
        if self.seed is not None:
            out["seed"] = int(self.seed)
        return out


def _as_profile(v: ProfileLike) -> Profile:
    if isinstance(v, tuple):
        return v
    return ((0.0, float(v)),)  # type: ignore[arg-type]


def _value_at(p: Profile, t_s: float) -> float:
    val = p[0][1]
    for t, x in p:
        if t <= t_s + 1e-12:
            val = x
    return val


def as_scenario(s: Scenario | Mapping[str, Any] | str | int) -> Scenario:
    """Accept a Scenario, its dict form, or a trial name/number."""
    if isinstance(s, Scenario):
        return s
    if isinstance(s, Mapping):
        return Scenario.from_dict(s)
    if isinstance(s, (str, int)) and not isinstance(s, bool):
        return Scenario.trial(s)
    raise ValueError(f"scenario = {s!r}: must be a Scenario, a dict or a trial name")


def random_profiles(
    n: int, seed: int, segments: int = 3, segment_s: float = 0.5, change_rpm: float = 0.0
) -> list[Scenario]:
    """``n`` random profiles over the paper's ranges: omega0, then ``segments`` set-points held
    ``segment_s`` each, the load redrawn at every change (as in Trial 3). ``change_rpm = 0``: every
    set-point drawn over the whole range; ``> 0``: the first so, each next one the last plus a uniform
    change in ``±change_rpm``, reflected back into the range."""
    rng = np.random.default_rng(np.random.SeedSequence([seed, 11]))
    lo, hi = SETPOINT_RANGE_RPM
    out = []
    for _ in range(n):
        w0 = float(rng.uniform(*OMEGA0_RANGE_RPM))
        if change_rpm > 0:
            sp = [float(rng.uniform(lo, hi))]
            for d in rng.uniform(-change_rpm, change_rpm, segments - 1):
                v = sp[-1] + float(d)
                v = 2 * lo - v if v < lo else 2 * hi - v if v > hi else v
                sp.append(min(max(v, lo), hi))
        else:
            sp = [float(v) for v in rng.uniform(lo, hi, segments)]
        tl = rng.uniform(*LOAD_RANGE_NM, segments)
        t = [round(k * segment_s, 6) for k in range(segments)]
        out.append(
            Scenario(
                w0,
                [[tk, v] for tk, v in zip(t, sp, strict=True)],
                [[tk, float(v)] for tk, v in zip(t, tl, strict=True)],
                segments * segment_s,
            )
        )
    return out


def load_steps(
    n: int, seed: int, duration_s: float = 1.5, window_s: tuple[float, float] = (0.4, 1.1)
) -> list[Scenario]:
    """``n`` random set-point steps with a load step: omega0, set-point and the first load over the paper's
    ranges, then at a time uniform in ``window_s`` (on the 1e-4 s grid) the load jumps to a second draw.
    A drive must reject the disturbance with the set-point unchanged (the robustness suite's load step
    is one such scenario)."""
    lo, hi = window_s
    if not 0.0 < lo < hi < duration_s:
        raise ValueError(f"window_s = {window_s!r}: must satisfy 0 < lo < hi < duration_s ({duration_s})")
    rng = np.random.default_rng(np.random.SeedSequence([seed, 13]))
    out = []
    for _ in range(n):
        w0 = float(rng.uniform(*OMEGA0_RANGE_RPM))
        sp = float(rng.uniform(*SETPOINT_RANGE_RPM))
        tl0, tl1 = (float(v) for v in rng.uniform(*LOAD_RANGE_NM, 2))
        t_d = round(float(rng.uniform(lo, hi)), 4)
        out.append(Scenario(w0, sp, [[0.0, tl0], [t_d, tl1]], duration_s))
    return out


__all__ = ["Scenario", "as_scenario", "load_steps", "random_profiles"]
