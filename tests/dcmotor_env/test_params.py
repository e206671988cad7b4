from __future__ import annotations

import numpy as np
import pytest

from dcmotor_env import PRESETS, GainBounds, MotorParams, PlantConfig, get_preset


def test_paper_defaults() -> None:
    m = MotorParams()
    assert (m.ra, m.la, m.ke, m.kt, m.j, m.b) == (0.027, 0.002, 0.0382, 0.0382, 5e-5, 5e-3)
    p = PRESETS["paper"]
    assert p.voltage_limit_v is None and not p.anti_windup and p.derivative_filter_tau_s == 0.0
    assert p.dt_s == 1e-4 and p.substeps_per_control == 100
    r = PRESETS["realistic"]
    assert r.voltage_limit_v == 24.0 and r.anti_windup


@pytest.mark.parametrize(
    ("kwargs", "needle"),
    [
        ({"ra": -1.0}, "MotorParams.ra = -1.0: must be > 0"),
        ({"j": float("nan")}, "MotorParams.j"),
        ({"b": -0.1}, "MotorParams.b = -0.1: must be >= 0"),
        ({"la": "x"}, "MotorParams.la = 'x'"),
    ],
)
def test_motor_validation_names_field_value_rule(kwargs: dict, needle: str) -> None:
    with pytest.raises(ValueError, match=needle.replace("(", r"\(").replace(")", r"\)")):
        MotorParams(**kwargs)


def test_unknown_keyword_is_an_error() -> None:
    with pytest.raises(TypeError):
        MotorParams(rr=1.0)  # type: ignore[call-arg]
    with pytest.raises(ValueError, match="unknown key"):
        PlantConfig.from_dict({"name": "x", "volts": 3})


def test_plant_validation() -> None:
    with pytest.raises(ValueError, match="anti_windup"):
        PlantConfig(anti_windup=True)
    with pytest.raises(ValueError, match="control_dt_s"):
        PlantConfig(control_dt_s=0.00015)
    with pytest.raises(ValueError, match="voltage_limit_v = 0"):
        PlantConfig(voltage_limit_v=0)
    with pytest.raises(ValueError, match="preset"):
        get_preset("fast")
    # the drive features name the field, the value and the rule
    with pytest.raises(ValueError, match=r"current_limit_a = -1.*> 0"):
        PlantConfig(current_limit_a=-1)
    with pytest.raises(ValueError, match=r"derivative_on = 'setpoint'.*'measurement'"):
        PlantConfig(derivative_on="setpoint")
    with pytest.raises(ValueError, match=r"bumpless_start = 1: must be a bool"):
        PlantConfig(bumpless_start=1)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match=r"encoder_counts_per_rev = 1.5"):
        PlantConfig(encoder_counts_per_rev=1.5)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match=r"ess_window_s = 1e-05.*>= dt_s"):
        PlantConfig(ess_window_s=1e-5)
    # anti-windup needs a limit to act on: a current limit alone is one
    assert PlantConfig(current_limit_a=30.0, anti_windup=True).anti_windup


def test_paper_preset_has_every_drive_feature_off_and_realistic_has_them_on() -> None:
    p, r = PRESETS["paper"], PRESETS["realistic"]
    assert (p.voltage_limit_v, p.current_limit_a, p.derivative_on, p.bumpless_start) == (
        None,
        None,
        "error",
        False,
    )
    assert p.encoder_counts_per_rev == 0 and p.speed_noise_std_rpm == 0.0 and p.ess_window_s == 0.0
    assert (r.voltage_limit_v, r.current_limit_a, r.derivative_on, r.bumpless_start) == (
        24.0,
        80.0,
        "measurement",
        True,
    )
    assert r.encoder_counts_per_rev == 2**20 and r.derivative_filter_tau_s == 1e-3 and r.ess_window_s == 0.05
    # the current limit leaves headroom over the largest holding current of the operating range
    assert r.current_limit_a > 1.4 * r.motor.steady_current_a(3000.0 * np.pi / 30, 0.5)


def test_plant_round_trip() -> None:
    r = PRESETS["realistic"].replace(derivative_filter_tau_s=1e-3)
    assert PlantConfig.from_dict(r.to_dict()) == r
    assert r.derivative_alpha == pytest.approx(1e-3 / (1e-3 + 1e-4))


def test_gain_bounds() -> None:
    assert GainBounds().high == (10.0, 10.0, 10.0)
    with pytest.raises(ValueError, match=r"GainBounds.high\[kd\]"):
        GainBounds((0, 0, 1), (1, 1, 1))
    with pytest.raises(ValueError, match="3 numbers"):
        GainBounds((0, 0), (1, 1))


def test_scaled_params() -> None:
    m = MotorParams().scaled(j=1.2, ra=0.8)
    assert m.j == pytest.approx(6e-5) and m.ra == pytest.approx(0.0216)
    with pytest.raises(ValueError, match="unknown"):
        MotorParams().scaled(q=2)
