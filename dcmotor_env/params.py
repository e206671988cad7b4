"""Motor constants, plant presets and gain bounds.

Everything here is a frozen dataclass validated at construction: a bad value raises ``ValueError`` naming
the field, the value and the rule. Presets are plain instances, so an artifact can record exactly the
configuration it used (``PlantConfig.to_dict``) and a loader can compare it.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar

from dcmotor_env import validate as v

#: rad/s -> rpm
RPM_PER_RAD_S = 60.0 / (2.0 * math.pi)
#: rpm -> rad/s
RAD_S_PER_RPM = 2.0 * math.pi / 60.0

SIM_DT_S = 1e-4
CONTROL_DT_S = 0.01
#: The documented fixed PID (the ``fixed`` controller; the centre of the ``"residual"`` action map): a GA
#: run (pop 50 x 50, eq. 21, unit weights) on Trial 1, paper preset: rise 8.7 ms, settling 16.7 ms.
NOMINAL_GAINS = (2.05, 10.0, 0.009)
#: ``PlantConfig.derivative_on``: what the PID's derivative acts on.
DERIVATIVE_ON = ("error", "measurement")


@dataclass(frozen=True)
class MotorParams:
    """Linear DC motor (paper Section V.A-B): ``La di/dt = V - Ra i - Ke w``; ``J dw/dt = Kt i - T_L - b w``.

    Units: Ra in ohm, La in H, Ke in V s/rad, Kt in N m/A, J in kg m^2, b in N m s/rad.
    """

    #: the plant type (``MOTOR_KINDS``); a DC motor's ``to_dict`` records none (the one type before others)
    kind: ClassVar[str] = "dc"

    ra: float = 0.027
    la: float = 0.002
    ke: float = 0.0382
    kt: float = 0.0382
    j: float = 5e-5
    b: float = 5e-3

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if f.name == "b":
                object.__setattr__(self, f.name, v.non_negative("MotorParams", f.name, value))
            else:
                object.__setattr__(self, f.name, v.positive("MotorParams", f.name, value))

    def scaled(self, **factors: float) -> MotorParams:
        """A copy with some constants multiplied, e.g. ``p.scaled(j=1.2, ra=0.8)`` (robustness studies)."""
        v.reject_unknown("MotorParams.scaled", factors, {f.name for f in dataclasses.fields(self)})
        return dataclasses.replace(
            self, **{k: getattr(self, k) * v.positive("MotorParams.scaled", k, x) for k, x in factors.items()}
        )

    def steady_current_a(self, omega_rad_s: float, load_nm: float) -> float:
        """Armature current holding ``omega`` against ``load`` (dw/dt = 0)."""
        return (load_nm + self.b * omega_rad_s) / self.kt

    def steady_voltage_v(self, omega_rad_s: float, load_nm: float) -> float:
        return self.ra * self.steady_current_a(omega_rad_s, load_nm) + self.ke * omega_rad_s

    def steady_speed_rad_s(self, voltage_v: float, load_nm: float) -> float:
        """Closed-form steady state ``w = (Kt V - Ra T_L) / (Ra b + Kt Ke)``."""
        return (self.kt * voltage_v - self.ra * load_nm) / (self.ra * self.b + self.kt * self.ke)


@dataclass(frozen=True)
class GainBounds:
    """Box of admissible (Kp, Ki, Kd); the paper's GA searches (0, 10) for each gain."""

    low: tuple[float, float, float] = (0.0, 0.0, 0.0)
    high: tuple[float, float, float] = (10.0, 10.0, 10.0)

    def __post_init__(self) -> None:
        for name in ("low", "high"):
            val = getattr(self, name)
            try:
                vals = v.triple("GainBounds", name, val)
            except ValueError as e:
                raise ValueError(f"{e} (Kp, Ki, Kd)") from None
            for g, x in zip(("kp", "ki", "kd"), vals, strict=True):
                if not math.isfinite(x) or x < 0:
                    raise ValueError(f"GainBounds.{name}[{g}] = {x!r}: must be finite and >= 0")
            object.__setattr__(self, name, vals)
        for g, lo, hi in zip(("kp", "ki", "kd"), self.low, self.high, strict=True):
            if not hi > lo:
                raise ValueError(f"GainBounds.high[{g}] = {hi!r}: must be > low[{g}] = {lo!r}")


#: plant types: ``PlantConfig.motor``'s ``kind`` -> the class of its parameters ("module:Class", imported
#: when first needed, so that a plant type's module may import this one)
MOTOR_KINDS: dict[str, str] = {
    "dc": "dcmotor_env.params:MotorParams",
    "two-mass": "dcmotor_env.two_mass:TwoMassParams",
}


def motor_class(kind: str) -> type:
    """The parameter class of plant type ``kind`` (``MOTOR_KINDS``)."""
    import importlib

    module, _, name = MOTOR_KINDS[kind].partition(":")
    return getattr(importlib.import_module(module), name)


def motor_classes() -> tuple[type, ...]:
    return tuple(motor_class(k) for k in MOTOR_KINDS)


@dataclass(frozen=True)
class PlantConfig:
    """Motor plus the drive around it: supply and current limits, anti-windup, PID form, speed sensor.

    Every drive feature is off by default, which is the paper's idealisation (docs/model.md, "The discrete
    PID law as implemented", gives each one's equation).

    ``voltage_limit_v`` [V]: ``None`` is the paper's ideal amplifier (no limit); a number clips V to
    +-limit. ``current_limit_a`` [A]: ``None`` = none; a number makes the drive's current regulator cap
    the voltage each substep so that the armature current at the end of the substep is within +-limit
    (exactly on it when it binds; the supply limit still wins if both cannot hold). ``anti_windup``:
    conditional integration (the integral is frozen while the unclipped V is beyond the voltage or
    current limit); requires one of them. ``derivative_on``: ``"error"`` (the paper: D acts on
    e = sp - y, so a set-point step kicks V) or ``"measurement"`` (D acts on -y: no set-point kick; the
    same as ``"error"`` while sp is constant). ``derivative_filter_tau_s`` [s]: first-order filter on
    the derivative (0 = off, the paper's law). ``bumpless_start``: the integral starts at V_ss / Ki
    (V_ss = the voltage holding omega0 under the initial load; Ki of the first gains, if > 0), so that
    at zero error the PID outputs exactly V_ss from t = 0; off: the integral starts at 0 (the paper).
    ``encoder_counts_per_rev``: 0 = the PID measures the true speed; n > 0: speed = counts of an
    n-count-per-revolution encoder (quadrature edges) counted over each substep, i.e. quantised to
    2 pi / (n dt) rad/s. ``speed_noise_std_rpm`` [rpm]: Gaussian noise added to the measured speed,
    drawn anew every substep; 0 = none. The motor and the metrics always see the true speed.
    ``omega_limit_rpm``: |w| beyond this (or a non-finite state) counts as divergence; the motor is
    frozen there and the env terminates the episode. ``ess_window_s`` [s] is how eq. 21 is scored on this
    plant: 0 = its steady-state error is |w - sp| at the last sample (the paper); tau > 0 = the mean of
    |w - sp| over each segment with weights exp(-(T - t) / tau), normalised (metric
    ``steady_state_error_window_rpm``), so that ripple an encoder or sensor noise drives is averaged rather
    than sampled once.
    """

    name: str = "paper"
    #: the plant's parameters: a ``MotorParams`` (the DC motor) or another type's (``MOTOR_KINDS``, e.g.
    #: ``dcmotor_env.two_mass.TwoMassParams``; typed Any: that module imports this one)
    motor: Any = field(default_factory=MotorParams)
    dt_s: float = SIM_DT_S
    control_dt_s: float = CONTROL_DT_S
    voltage_limit_v: float | None = None
    anti_windup: bool = False
    derivative_filter_tau_s: float = 0.0
    omega_limit_rpm: float = 60000.0
    speed_noise_std_rpm: float = 0.0
    current_limit_a: float | None = None
    derivative_on: str = "error"
    bumpless_start: bool = False
    encoder_counts_per_rev: int = 0
    ess_window_s: float = 0.0
    #: the box of admissible (Kp, Ki, Kd) for this motor: what the env's action spans and the GA, the
    #: oracle and the labeller search (``box``); None: the paper's (0, 10) each, which ``to_dict`` leaves
    #: out (so that the settings every artifact recorded before the field existed still compare equal)
    gain_bounds: GainBounds | None = None

    def __post_init__(self) -> None:
        o = "PlantConfig"
        if not isinstance(self.name, str) or not self.name:
            raise ValueError(f"{o}.name = {self.name!r}: must be a non-empty string")
        if not isinstance(self.motor, motor_classes()):
            names = ", ".join(c.__name__ for c in motor_classes())
            raise ValueError(f"{o}.motor = {self.motor!r}: must be one of {names}")
        object.__setattr__(self, "dt_s", v.positive(o, "dt_s", self.dt_s))
        object.__setattr__(self, "control_dt_s", v.positive(o, "control_dt_s", self.control_dt_s))
        ratio = self.control_dt_s / self.dt_s
        if abs(ratio - round(ratio)) > 1e-9 * ratio or round(ratio) < 1:
            raise ValueError(
                f"{o}.control_dt_s = {self.control_dt_s!r}: must be a whole multiple of dt_s = {self.dt_s!r}"
            )
        if self.voltage_limit_v is not None:
            object.__setattr__(
                self, "voltage_limit_v", v.positive(o, "voltage_limit_v", self.voltage_limit_v)
            )
        if self.current_limit_a is not None:
            object.__setattr__(
                self, "current_limit_a", v.positive(o, "current_limit_a", self.current_limit_a)
            )
        for name in ("anti_windup", "bumpless_start"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"{o}.{name} = {getattr(self, name)!r}: must be a bool")
        if self.anti_windup and self.voltage_limit_v is None and self.current_limit_a is None:
            raise ValueError(
                f"{o}.anti_windup = True: needs a voltage_limit_v or a current_limit_a (got neither)"
            )
        if self.derivative_on not in DERIVATIVE_ON:
            raise ValueError(f"{o}.derivative_on = {self.derivative_on!r}: must be one of {DERIVATIVE_ON}")
        object.__setattr__(self, "ess_window_s", v.non_negative(o, "ess_window_s", self.ess_window_s))
        if 0.0 < self.ess_window_s < self.dt_s:
            raise ValueError(
                f"{o}.ess_window_s = {self.ess_window_s!r}: must be 0 (off) or >= dt_s = {self.dt_s!r}"
            )
        if self.gain_bounds is not None and not isinstance(self.gain_bounds, GainBounds):
            raise ValueError(
                f"{o}.gain_bounds = {self.gain_bounds!r}: must be a GainBounds or None (the paper's)"
            )
        if self.gain_bounds == GainBounds():  # one spelling of the default, so that plants compare equal
            object.__setattr__(self, "gain_bounds", None)
        n = self.encoder_counts_per_rev
        if isinstance(n, bool) or not isinstance(n, int) or n < 0:
            raise ValueError(f"{o}.encoder_counts_per_rev = {n!r}: must be an int >= 0 (0 = no encoder)")
        object.__setattr__(
            self,
            "derivative_filter_tau_s",
            v.non_negative(o, "derivative_filter_tau_s", self.derivative_filter_tau_s),
        )
        object.__setattr__(self, "omega_limit_rpm", v.positive(o, "omega_limit_rpm", self.omega_limit_rpm))
        object.__setattr__(
            self, "speed_noise_std_rpm", v.non_negative(o, "speed_noise_std_rpm", self.speed_noise_std_rpm)
        )

    @property
    def substeps_per_control(self) -> int:
        return round(self.control_dt_s / self.dt_s)

    @property
    def box(self) -> GainBounds:
        """The gain box (``gain_bounds``, or the paper's (0, 10) each)."""
        return self.gain_bounds if self.gain_bounds is not None else GainBounds()

    @property
    def vmax(self) -> float:
        return math.inf if self.voltage_limit_v is None else self.voltage_limit_v

    @property
    def imax(self) -> float:
        return math.inf if self.current_limit_a is None else self.current_limit_a

    @property
    def derivative_alpha(self) -> float:
        """Weight of the previous filtered derivative (0 = unfiltered)."""
        tau = self.derivative_filter_tau_s
        return tau / (tau + self.dt_s)

    def replace(self, **changes: Any) -> PlantConfig:
        v.reject_unknown("PlantConfig", changes, {f.name for f in dataclasses.fields(self)})
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        if self.gain_bounds is None:
            del d["gain_bounds"]
        else:
            d["gain_bounds"] = {"low": list(self.gain_bounds.low), "high": list(self.gain_bounds.high)}
        if self.motor.kind != MotorParams.kind:  # a DC motor records no kind (as before other types)
            d["motor"] = {"kind": self.motor.kind, **d["motor"]}
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> PlantConfig:
        v.reject_unknown("PlantConfig", d, {f.name for f in dataclasses.fields(cls)})
        d = dict(d)
        if isinstance(d.get("motor"), dict):
            m = dict(d["motor"])
            kind = m.pop("kind", MotorParams.kind)
            if kind not in MOTOR_KINDS:
                raise ValueError(f"PlantConfig.motor.kind = {kind!r}: must be one of {sorted(MOTOR_KINDS)}")
            mcls = motor_class(kind)
            v.reject_unknown(mcls.__name__, m, {f.name for f in dataclasses.fields(mcls)})
            d["motor"] = mcls(**m)
        gb = d.get("gain_bounds")
        if isinstance(gb, dict):
            v.reject_unknown("PlantConfig.gain_bounds", gb, {"low", "high"})
            if set(gb) != {"low", "high"}:
                raise ValueError(f"PlantConfig.gain_bounds = {gb!r}: must give low and high (Kp, Ki, Kd)")
            d["gain_bounds"] = GainBounds(gb["low"], gb["high"])
        return cls(**d)

    def to_file(self, path: str | os.PathLike[str]) -> Path:
        """Write ``to_dict()`` as a plant file (strict JSON, written to a temp file then renamed): the
        ``--plant FILE`` of every command, and a template to edit for your motor."""
        from dcmotor_env.files import atomic_write_text

        return atomic_write_text(path, json.dumps(self.to_dict(), indent=1, allow_nan=False) + "\n")

    @classmethod
    def from_file(cls, path: str | os.PathLike[str]) -> PlantConfig:
        """A plant file (``to_file``; docs/guide-your-motor.md lists its fields with their units). Every
        field of ``to_dict()`` is required, so that a file never means the paper's defaults by omission; a
        bad file is a ``ValueError`` of one line naming the file, the field (``motor.ra``), the value and
        the rule."""
        from dcmotor_env.files import loads_strict

        try:
            d = loads_strict(Path(path).read_text())
        except (OSError, UnicodeDecodeError) as e:
            raise ValueError(f"--plant {path}: not readable ({getattr(e, 'strerror', None) or e})") from None
        except ValueError as e:
            raise ValueError(f"--plant {path}: not strict JSON ({e})") from None
        if not isinstance(d, dict):
            raise ValueError(
                f"--plant {path}: must hold a JSON object (PlantConfig.to_dict()), not {d!r:.40}"
            )
        need = [f.name for f in dataclasses.fields(cls) if f.name != "gain_bounds"]  # optional: the paper's
        missing = [k for k in need if k not in d]
        m = d.get("motor")
        if isinstance(m, dict):
            kind = m.get("kind", MotorParams.kind)
            if kind in MOTOR_KINDS:
                missing += [
                    f"motor.{f.name}" for f in dataclasses.fields(motor_class(kind)) if f.name not in m
                ]
        if missing:
            raise ValueError(
                f"--plant {path}: missing field(s) {missing}: a plant file holds every field of"
                " PlantConfig.to_dict() (write one with PlantConfig.to_file and edit it)"
            )
        if not isinstance(m, dict):
            raise ValueError(
                f"--plant {path}: field motor = {m!r:.40}: must be a JSON object of the motor's constants"
            )
        try:
            return cls.from_dict(d)
        except (TypeError, ValueError) as e:
            msg = str(e)
            for owner in sorted({c.__name__ for c in motor_classes()}):
                msg = msg.replace(f"{owner}.", "motor.", 1).replace(f"{owner}:", "motor:", 1)
            msg = msg.replace("PlantConfig.", "", 1).replace("PlantConfig:", "plant:", 1)
            raise ValueError(f"--plant {path}: field {msg}") from None

    def differences(self, other: PlantConfig | dict[str, Any]) -> list[tuple[str, Any, Any]]:
        """The fields in which ``other`` (a plant, or an artifact's recorded ``to_dict()``) differs from this
        plant, as (dotted path, this plant's value, the other's): every field but ``name``, which decides
        nothing about the dynamics or the objective."""
        a = self.to_dict()
        b = other.to_dict() if isinstance(other, PlantConfig) else other
        return [(k, x, y) for k, x, y in _leaf_diff(a, b, "") if k != "name"]


def _leaf_diff(a: Any, b: Any, prefix: str) -> list[tuple[str, Any, Any]]:
    if isinstance(a, dict) and isinstance(b, dict):
        out: list[tuple[str, Any, Any]] = []
        for k in sorted(set(a) | set(b), key=str):
            out += _leaf_diff(a.get(k), b.get(k), f"{prefix}{k}.")
        return out
    if isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)):
        a, b = list(a), list(b)
    return [] if a == b else [(prefix[:-1], a, b)]


def describe_differences(diffs: Sequence[tuple[str, Any, Any]], here: str, there: str) -> str:
    """``motor.ra = 0.05 here, 0.027 in the artifact; ...`` (``here`` / ``there``: what the values are)."""
    return "; ".join(f"{k} = {x!r} {here}, {y!r} {there}" for k, x, y in diffs)


PRESETS: dict[str, PlantConfig] = {
    # Exactly the paper: ideal amplifier, no limits.
    "paper": PlantConfig(name="paper"),
    # A drive: +-24 V supply (the back-EMF at 6000 rpm) and an 80 A current limit (1.5x the 54.2 A that
    # holds 3000 rpm against 0.5 N m, the top of the operating range), conditional-integration anti-windup,
    # a filtered derivative on the measurement, a bumpless start and a 20-bit encoder (2^20 counts per
    # revolution: speed quantised to 0.572 rpm per 1e-4 s sample); eq. 21 scored with a 0.05 s window
    # mean of the error, since the last sample alone is decided by encoder-driven ripple (docs/model.md).
    "realistic": PlantConfig(
        name="realistic",
        voltage_limit_v=24.0,
        current_limit_a=80.0,
        anti_windup=True,
        derivative_on="measurement",
        derivative_filter_tau_s=1e-3,
        bumpless_start=True,
        encoder_counts_per_rev=2**20,
        ess_window_s=0.05,
    ),
}


def get_preset(preset: str | PlantConfig | dict[str, Any]) -> PlantConfig:
    """Resolve a preset name (``"paper"``, ``"realistic"``), pass a ``PlantConfig`` through, or build one
    from its ``to_dict()`` (how an SB3 model's JSON ``env_kwargs`` record a plant file's plant)."""
    if isinstance(preset, PlantConfig):
        return preset
    if isinstance(preset, dict):
        try:
            return PlantConfig.from_dict(preset)
        except (TypeError, ValueError) as e:
            raise ValueError(f"preset = {preset!r:.80}: not a plant's settings ({e})") from None
    if isinstance(preset, str) and preset in PRESETS:
        return PRESETS[preset]
    raise ValueError(f"preset = {preset!r}: must be one of {sorted(PRESETS)} or a PlantConfig")


def plant_mismatch(recorded: Any, preset: str) -> str | None:
    """Why an artifact's recorded ``PlantConfig.to_dict()`` is not the current preset ``preset`` (None: it
    is): a preset redefined since training is refused. An artifact without the record predates it; that is
    accepted for ``paper`` only, the one preset whose definition never changed. An artifact of a plant that
    is no preset has nothing to be stale against (its loader compares its plant with the run's)."""
    if preset not in PRESETS:  # a user's plant (--plant FILE): no preset definition to be stale against
        return None
    if recorded is None:
        if preset == "paper":
            return None
        return (
            f"records no plant settings: made before preset {preset!r} got its current definition; retrain it"
        )
    now = get_preset(preset).to_dict()
    if not isinstance(recorded, dict):
        return f"plant = {recorded!r}: must be the preset's settings (a JSON object); retrain it"
    if recorded == now:
        return None
    diff = sorted(k for k in set(now) | set(recorded) if now.get(k) != recorded.get(k))
    return f"made for an earlier definition of preset {preset!r} (differs in {diff}); retrain it"
