from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

import dcmotor_env
from agents.ga import GAOracleController
from agents.registry import parse_specs
from dcmotor_env.evaluation import evaluate
from dcmotor_env.scenario import Scenario
from studies.fragility import main, oracle_fragility, robust_schedule, run, scaled_load, shortened

# a 1942 rpm step down to 17.7 rpm under 0.42 N m: the load-induced error left at 1.5 s is about the
# width of the 2 % band (0.35 rpm), so J is ~2-50 inside the band and ~1e3 outside (docs/metrics.md)
CLIFF = Scenario(1960.0, 17.7, 0.42, 1.5)
ORDINARY = Scenario(500.0, 1500.0, 0.2, 1.5)
# down to 6.4 rpm: the oracle overshoots by 150 % and enters the band at the last sample (1.4999 s), so
# the load changed by 1 % keeps its J, but one decision less costs the never-settled penalty
LATE = Scenario(2106.8199099110384, 6.422844146779836, 0.17646126855936478, 1.5)


def test_scaled_load_scales_constant_and_profile_loads_only() -> None:
    s = scaled_load(CLIFF, 1.01)
    assert s.load_torque_nm == pytest.approx(0.42 * 1.01)
    assert (s.omega0_rpm, s.setpoint_rpm, s.duration_s) == (CLIFF.omega0_rpm, CLIFF.setpoint_rpm, 1.5)
    prof = Scenario.trial(3)
    p = scaled_load(prof, 0.5).to_dict()
    want = [[t, v * 0.5] for t, v in prof.to_dict()["load_torque_nm"]]
    np.testing.assert_allclose(p["load_torque_nm"], want, rtol=1e-15)
    assert p["setpoint_rpm"] == prof.to_dict()["setpoint_rpm"]


def test_shortened_is_one_decision_less() -> None:
    s = shortened(ORDINARY)
    assert s is not None and s.duration_s == pytest.approx(1.49) and s.setpoint_rpm == ORDINARY.setpoint_rpm
    assert shortened(Scenario(500.0, 1500.0, 0.2, 0.01)) is None
    t3 = shortened(Scenario.trial(3))
    assert t3 is not None and t3.duration_s == pytest.approx(4.99)


def test_the_oracle_is_the_benchmarks_and_a_cliff_condition_is_fragile() -> None:
    scs = [CLIFF, ORDINARY, LATE, Scenario(2500.0, 1000.0, 0.3, 0.5)]  # durations differ: tuned apart
    f = oracle_fragility(scs)
    # J_oracle is the bench's ga-oracle (same labeller, same seeds), run through the harness
    bench = np.array([r.objective for r in evaluate([("ga-oracle", GAOracleController())], scs)])
    np.testing.assert_allclose(f["objective"], bench, rtol=1e-12)
    # the perturbed objective: the oracle's gains on the scaled loads and the shorter horizon, the worst
    js = {}
    for i, sc in enumerate(scs):
        moved = [scaled_load(sc, 0.99), scaled_load(sc, 1.01), shortened(sc)]
        js[i] = [dcmotor_env.simulate(m, f["gains"][i], record="none").objective for m in moved]
        assert f["perturbed"][i] == pytest.approx(max(js[i]), rel=1e-9)
    assert f["fragile"].tolist() == [True, False, True, False]
    assert max(js[2][:2]) < 1.1 * f["objective"][2] < 1e3 < js[2][2]  # only the horizon finds LATE
    assert f["perturbed"][0] > 1e3 > 10 * f["objective"][0]  # the penalty of a run that never settles
    assert f["perturbed"][1] < 1.1 * f["objective"][1]


def test_the_oracle_is_the_benchmarks_on_the_drive_too() -> None:
    # the drive's encoder makes J sensitive to the gains' last bits: the bench acts through float32
    scs = Scenario.heldout(2, 5)
    f = oracle_fragility(scs, "realistic")
    bench = [r.objective for r in evaluate([("ga-oracle", GAOracleController())], scs, "realistic")]
    np.testing.assert_allclose(f["objective"], bench, rtol=1e-12)


def test_a_gain_schedule_clears_the_cliff_that_constant_gains_stand_on() -> None:
    f = oracle_fragility([CLIFF])
    np.random.seed(123)  # noqa: NPY002 (the search must leave numpy's global generator alone)
    before = np.random.get_state()[1].copy()  # noqa: NPY002
    r = robust_schedule(CLIFF, f["gains"][0], generations=20)
    np.testing.assert_array_equal(np.random.get_state()[1], before)  # noqa: NPY002
    sch = r["schedule"]
    assert sch.shape == (150, 3) and len(np.unique(sch, axis=0)) > 1  # time-varying, not constant
    # its figures are the simulator's: nominal, the load 5 % off both ways, 0.01 s and 0.2 s less
    assert r["runs"] == ["nominal", "load x0.95", "load x1.05", "0.01 s earlier", "0.2 s earlier"]
    d = CLIFF.to_dict()
    js = [
        dcmotor_env.simulate(CLIFF, sch, record="none").objective,
        dcmotor_env.simulate(scaled_load(CLIFF, 0.95), sch, record="none").objective,
        dcmotor_env.simulate(scaled_load(CLIFF, 1.05), sch, record="none").objective,
        dcmotor_env.simulate(shortened(CLIFF), sch[:-1], record="none").objective,
        dcmotor_env.simulate({**d, "duration_s": 1.3}, sch[:-20], record="none").objective,
    ]
    assert r["objective"] == pytest.approx(js[0], rel=1e-9)
    assert r["perturbed_objective"] == pytest.approx(max(js), rel=1e-9)
    # below the oracle's J in the worst case, where the oracle's own gains cost the never-settled penalty
    assert r["perturbed_objective"] < 0.8 * f["objective"][0] < 1e3 < f["perturbed"][0]
    again = robust_schedule(CLIFF, f["gains"][0], generations=20)
    np.testing.assert_array_equal(again["schedule"], sch)  # seeded
    for kw, what in (
        ({"generations": 0}, "generations = 0"),
        ({"seed": -1}, "seed = -1"),
        ({"popsize": 1}, "popsize = 1"),
        ({"margin_s": math.inf}, "margin_s = inf"),
        ({"gains": [1.0, math.nan, 0.01]}, "gains = "),
    ):
        args = {"gains": f["gains"][0], **kw}
        with pytest.raises(ValueError, match=what):
            robust_schedule(CLIFF, **args)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="not a step"):
        robust_schedule(Scenario.trial(3), f["gains"][0])


def test_run_splits_the_ratio_summaries_and_bad_input_is_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    scs = tmp_path / "s.json"
    scs.write_text(json.dumps([CLIFF.to_dict(), ORDINARY.to_dict()]))
    res = run(["fixed"], str(scs), out=tmp_path / "o", schedules=5)
    parts = res["controllers"]["fixed"]
    assert (parts["all"]["n"], parts["robust"]["n"], parts["fragile"]["n"]) == (2, 1, 1)
    assert res["n_fragile"] == 1 and res["fragile"] == ["#0 1960->18 rpm, 0.42 N m"]
    j = np.array([r.objective for r in evaluate(parse_specs(["fixed"]), [CLIFF, ORDINARY])])
    ref = np.array([p["oracle_objective"] for p in res["per_scenario"]])
    assert parts["robust"]["worst_ratio"] == pytest.approx(j[1] / ref[1])
    assert parts["fragile"]["worst_ratio"] == pytest.approx(j[0] / ref[0])
    # the schedule search ran on the fragile step only
    assert [r["scenario"] for r in res["schedules"]] == ["#0 1960->18 rpm, 0.42 N m"]
    sch = res["schedules"][0]
    assert sch["perturbed_objective"] <= sch["oracle_perturbed_objective"] and not sch["in_band_from_start"]
    assert res["schedules_not_searched"] == [] and res["schedule_search"]["generations"] == 5
    saved = json.loads((tmp_path / "o" / "fragility.json").read_text())  # strict JSON
    assert saved["per_scenario"][0]["fragile"] is True and saved["horizon_untested"] == []
    for argv, what in (
        (["--scenarios", "nope", "--controllers", "fixed"], "--scenarios 'nope'"),
        (["--scenarios", str(scs), "--controllers", "nosuch"], "nosuch"),
        (["--scenarios", str(scs), "--controllers", "fixed", "--load-change", "0"], "load_change = 0.0"),
        (["--scenarios", str(scs), "--controllers", "fixed", "--factor", "1"], "factor = 1.0"),
        (["--scenarios", str(scs), "--controllers", "fixed", "--factor", "inf"], "factor = inf"),
        (["--scenarios", str(scs), "--controllers", "fixed", "--load-change", "1e-300"], "load_change"),
        (["--scenarios", str(scs), "--controllers", "fixed", "--schedules", "-1"], "schedules = -1"),
    ):
        assert main(argv) == 2
        err = capsys.readouterr().err.strip()
        assert what in err and "\n" not in err
