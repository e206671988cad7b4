from __future__ import annotations

import csv
import json
import math
import re
from pathlib import Path

import numpy as np
import pytest

from agents.registry import ControllerSpec, parse_specs
from dcmotor_env import Scenario, simulate
from dcmotor_env.evaluation import evaluate, scenario_kind
from dcmotor_env.params import get_preset
from experiments import bench, summary
from experiments.cli import main
from experiments.records import read_records


class Constant:
    """A user's own controller that acts on one env at a time (not batched)."""

    def __init__(self, gains: str = "2.05;10;0.009") -> None:
        from dcmotor_env.actions import ActionMap

        # float64, as FixedController: the env applies these gains, not their float32 rounding
        self.action = ActionMap().to_action(np.array([float(x) for x in gains.split(";")]), np.float64)

    def reset(self, seed=None):
        pass

    def act(self, obs, info):
        return self.action.copy()


def _strict(text: str) -> object:
    def refuse(token: str) -> object:
        raise AssertionError(f"non-strict JSON token {token}")

    return json.loads(text, parse_constant=refuse)


def test_records_do_not_depend_on_company_order_or_workers() -> None:
    scs = Scenario.heldout(5, 3)
    specs = parse_specs("fixed,lstm,tests.experiments.test_bench:Constant")
    a = evaluate(specs, scs, workers=1)
    b = evaluate(specs[::-1], [scs[4], scs[1]], workers=2)
    rec_a = {(r.controller, json.dumps(r.scenario.to_dict())): r.record() for r in a}
    for r in b:
        assert r.record() == rec_a[(r.controller, json.dumps(r.scenario.to_dict()))]


def test_batched_and_single_env_paths_agree_for_fixed_gains() -> None:
    """The vector-env path (FixedController, batched) and the one-env path (a user's class) run the same
    kernel: the same constant gains give the same record, and both equal a direct ``simulate``."""
    scs = [Scenario.trial(1), Scenario.trial(3), *Scenario.heldout(3, 9)]
    runs = evaluate(parse_specs("fixed,user=tests.experiments.test_bench:Constant=2.05;10;0.009"), scs)
    batched, single = runs[: len(scs)], runs[len(scs) :]
    for x, y, sc in zip(batched, single, scs, strict=True):
        assert x.objective == y.objective and x.metrics == y.metrics
        np.testing.assert_array_equal(x.gains, y.gains)
        assert x.gains.shape == (sc.n_steps, 3)
        # the applied schedule re-simulated (what the figures draw) is the same run
        assert simulate(sc, x.gains).objective == pytest.approx(x.objective, rel=1e-12)
        np.testing.assert_allclose(x.gains, np.tile([2.05, 10.0, 0.009], (sc.n_steps, 1)), rtol=1e-6)


class Batched:
    """A user's batched controller: constant gains, or a failure at the 3rd step (``fail``)."""

    batched = True

    def __init__(self, fail: str = "") -> None:
        self.fail, self.t = fail == "fail", 0

    def reset(self, seed=None):
        self.t = 0

    def act(self, obs, info):
        from dcmotor_env.actions import ActionMap

        self.t += 1
        if self.fail and self.t == 3:
            raise RuntimeError("boom")
        return np.tile(ActionMap().to_action(np.array([2.05, 10.0, 0.009])), (len(obs), 1))


def test_batched_controllers_sharing_a_vector_env_get_the_records_they_get_alone() -> None:
    """The harness runs batched controllers side by side in one vector env (the closed-loop phase's
    candidates, bench's specs): each must get, bit for bit, the records it gets alone, also when its
    neighbours diverge, end earlier or later, or are a user's class."""
    from agents import checkpoint as ck
    from agents.closed_loop import head_vector, with_head
    from agents.fixed import FixedController
    from agents.lstm import LSTMController
    from agents.mlp import ANNController
    from dcmotor_env.evaluation import _actors, _Member

    w, meta = ck.load("agents/checkpoints/lstm")
    th = head_vector(w)
    rng = np.random.default_rng(3)
    heads = [th, th + 0.05 * rng.standard_normal(th.size), th + 3.0 * rng.standard_normal(th.size)]
    entries = [(f"h{i}", LSTMController(with_head(w, t), meta)) for i, t in enumerate(heads)]
    # lengths differ; the last makes the shipped LSTM's integral recovery fire (tests/agents/test_guard.py)
    scs = [
        Scenario.trial(3),
        *Scenario.heldout(6, 5),
        Scenario(2000, 2000, 0.0),
        Scenario(708.25, 17.17, 0.4437),
    ]
    wa, meta_a = ck.load("agents/checkpoints/ann")
    ta = head_vector(wa)
    ann = [ANNController(with_head(wa, ta + s * rng.standard_normal(ta.size)), meta_a) for s in (0.0, 0.3)]
    entries += [("fixed", FixedController()), ("user", Batched()), ("a0", ann[0]), ("a1", ann[1])]
    # the neighbouring LSTMs, and the ANNs, act as one stack: the same actions as each alone
    stacks = [m.ctrl for m, _ in _actors([_Member(lab, "", c, False) for lab, c in entries])]
    assert [type(c).__name__ for c in stacks].count("StackedGainControllers") == 2
    together = evaluate(entries, scs, trace_keys=("features",))
    assert any(r.diverged for r in together) and not all(r.diverged for r in together)
    for e in entries:
        alone = evaluate([e], scs, trace_keys=("features",))
        mine = [r for r in together if r.controller == e[0]]
        for x, y in zip(alone, mine, strict=True):
            assert x.record() == y.record()
            np.testing.assert_array_equal(x.gains, y.gains)
            np.testing.assert_array_equal(x.trace["features"], y.trace["features"])


class Flagged(Batched):
    """A user's batched class with an unrelated class attribute named ``stacked``."""

    stacked = True


class PerInstance:
    """Batched or not per instance (``single``: one env at a time), though the class says batched."""

    def __init__(self, arg: str = "") -> None:
        self._b = arg != "single"

    @property
    def batched(self) -> bool:
        return self._b

    def reset(self, seed=None):
        pass

    def act(self, obs, info):
        return np.zeros((len(obs), 3)) if np.ndim(obs) == 2 else np.zeros(3)


class Schedule:
    """A stateful batched controller: its gains follow its own step count."""

    batched = True

    def reset(self, seed=None):
        self.t = 0

    def act(self, obs, info):
        self.t += 1
        return np.full((len(obs), 3), -1.0 + min(self.t, 100) / 100.0)


def test_company_cannot_change_a_controller_in_the_ways_a_review_found() -> None:
    """Found in review of the shared vector env: a subclass's own act was replaced by the stack's; a
    user's attribute named ``stacked`` was called; one instance that says it is not batched sent its
    batched neighbours one env at a time (float32 rounding changed the LSTM's J); one instance given
    twice acted twice per step."""
    from agents.lstm import LSTMController

    class Capped(LSTMController):
        def act(self, obs, info):  # a user's LSTM that caps Kp at 1
            g = self.action_map.to_gains(super().act(obs, info))
            g[..., 0] = np.minimum(g[..., 0], 1.0)
            return self.action_map.to_action(g)

    scs = [Scenario.trial(1), *Scenario.heldout(2, 4)]

    def same(a: list, b: list) -> bool:
        return all(
            x.record() == y.record() and np.array_equal(x.gains, y.gains) for x, y in zip(a, b, strict=True)
        )

    one, two = Capped.load(), Capped.load()
    alone = evaluate([("c1", one)], scs)
    together = evaluate([("c1", one), ("c2", two)], scs)
    assert same(alone, together[:3]) and max(r.gains[:, 0].max() for r in together) <= 1.0 + 1e-6
    flagged = "a=tests.experiments.test_bench:Flagged,b=tests.experiments.test_bench:Flagged"
    assert len(evaluate(parse_specs(flagged), scs)) == 6
    lstm = evaluate(parse_specs("lstm"), scs)
    beside = evaluate(parse_specs("lstm,x=tests.experiments.test_bench:PerInstance=single"), scs)
    assert same(lstm, beside[:3])
    s = Schedule()
    assert same(evaluate([("a", s)], scs), evaluate([("a", s), ("b", s)], scs)[:3])


@pytest.mark.parametrize(
    "spec", ["tests.experiments.test_bench:Batched=fail", "tests.experiments.test_bench:Constant"]
)
def test_a_users_controller_error_names_it_also_beside_others(spec: str) -> None:
    from dcmotor_env.evaluation import ControllerError

    specs = parse_specs(f"fixed,lstm,mine={spec}")
    if spec.endswith("Constant"):  # a bad action from a one-env class
        specs[2] = ControllerSpec("mine", "tests.experiments.test_bench:Constant", "nan;1;1")
    with pytest.raises(ControllerError, match="controller 'mine'"):
        evaluate(specs, Scenario.heldout(2, 1))


def test_ga_oracle_same_record_in_bench_and_reproduce_seed_policy() -> None:
    # the issue's reproducer: Trial 2's oracle was 0.0103 in reproduce and 0.0266 in bench
    alone = evaluate(parse_specs("ga-oracle"), [Scenario.trial(2)])[0]
    among = evaluate(parse_specs("ga-oracle"), [Scenario.trial(k) for k in (1, 2)], workers=2)[1]
    assert alone.record() == among.record()
    assert alone.objective == pytest.approx(0.0103, rel=0.02)


def test_labels_are_distinct_and_settable() -> None:
    specs = parse_specs(["lstm,lstm=agents/checkpoints/lstm", "mine=lstm=agents/checkpoints/lstm"])
    assert [s.label for s in specs] == ["lstm", "lstm[lstm]", "mine"]
    assert ControllerSpec.parse("mine=sac=x/y") == ControllerSpec("mine", "sac", "x/y")
    # a label that names another controller would fake it (e.g. the reference): refused
    with pytest.raises(ValueError, match="name of another controller"):
        ControllerSpec.parse("ga-oracle=fixed")
    with pytest.raises(ValueError, match="used by"):
        parse_specs("lstm,lstm")
    with pytest.raises(ValueError, match="used by"):
        parse_specs(["fixed", "fixed"])
    f = parse_specs("fixed=2.05,10,0.009,ga-oracle")
    assert f[0] == ControllerSpec("fixed[2.05,10,0.009]", "fixed", "2.05,10,0.009")
    np.testing.assert_allclose(f[0].build().gains, [2.05, 10, 0.009])
    assert f[1].name == "ga-oracle"
    with pytest.raises(ValueError, match="three numbers"):
        parse_specs("fixed=1,2")
    with pytest.raises(ValueError, match="not a controller name"):
        parse_specs("a=b")


def test_sb3_artifact_under_another_algorithm_name_is_refused() -> None:
    from agents.sb3 import SB3LoadError

    with pytest.raises(SB3LoadError, match="records algorithm 'ppo'"):
        ControllerSpec.parse("sac=agents/checkpoints/ppo").build()


def test_summary_ratios_on_known_values() -> None:
    from dcmotor_env.evaluation import Run

    scs = [Scenario(500, 1500, 0.1), Scenario(2000, 1000, 0.1), Scenario(1000, 2000, 0.2)]
    ref = np.array([0.01, 1.0, 0.02])
    j = np.array([0.02, 1.05, 0.02])  # ratios 2, 1.05, 1
    runs = [
        Run("c", "c", sc, 0, {"settling_time_s": 0.1, "diverged": False}, float(x), np.zeros((1, 3)))
        for sc, x in zip(scs, j, strict=True)
    ]
    s = summary.summarize(runs, ref)["c"]
    assert s["all"]["geomean_ratio"] == pytest.approx((2 * 1.05 * 1) ** (1 / 3))
    assert s["all"]["within_1.1"] == pytest.approx(2 / 3)
    assert s["all"]["worst_ratio"] == pytest.approx(2.0) and s["all"]["worst_scenario"].startswith("#0")
    assert s["up"]["n"] == 2 and s["down"]["n"] == 1 and "profile" not in s
    assert s["down"]["geomean_ratio"] == pytest.approx(1.05)
    assert [scenario_kind(x) for x in scs] == ["up", "down", "up"]
    assert scenario_kind(Scenario.trial(3)) == "profile"


def test_a_reference_of_zero_does_not_zero_every_geometric_mean() -> None:
    # J = 0 (a 0 -> 0 rpm scenario met exactly) once made J / J_ref 0 for every controller on it, and
    # the geometric mean 0 for a controller 42.6x behind on the other scenario (red-team)
    j_ref = np.array([0.0, 0.1])
    s = summary.ratio_stats(np.array([0.0, 4.26]), j_ref, ["#0", "#1"])
    assert s["geomean_ratio"] == pytest.approx(42.6**0.5) and s["worst_ratio"] == pytest.approx(42.6)
    assert summary.ratio_stats(np.array([1e-3, 0.1]), j_ref, ["#0", "#1"])["worst_scenario"] == "#0"
    assert summary.ratios([0.0, 2.0], [0.0, 1.0]).tolist() == [1.0, 2.0]
    # one J_ref was broadcast over every J, and a NaN reference named #0 the worst (third red-team)
    for j, ref in (([1.0, 2.0, 3.0], [1.0]), ([1.0, 2.0], [1.0, 2.0, 3.0]), ([[1.0, 2.0]], [[1.0, 2.0]])):
        with pytest.raises(ValueError, match="one per scenario"):
            summary.ratios(j, ref)
    for j, ref in (([1.0, 2.0], [np.nan, 1.0]), ([-1.0, 2.0], [1.0, 1.0])):
        with pytest.raises(ValueError, match="NaN or a negative"):
            summary.ratios(j, ref)


def test_steps_inside_the_band_count_alike_for_every_controller() -> None:
    """A step that starts inside the 2 % band: the GA's do-nothing gains score J ~ 1e-6, a PID that
    moves the motor at all ~1e-4; the ratio was 100-10,000x and made the worst case of every controller.
    Both J are floored at RATIO_FLOOR (1e-3) now."""
    from agents.fixed import FixedController
    from dcmotor_env.metrics import RATIO_FLOOR

    plant = get_preset("realistic")
    sc = Scenario(2847.0, 2836.0, 0.295)
    idle = simulate(sc, (0.0, 0.4764, 0.0), preset=plant, record="none").objective
    pid = evaluate([("f", FixedController((0.236, 9.09, 0.00084)))], [sc], plant)[0].objective
    assert idle < 1e-5 and pid / idle > 100  # the raw ratio
    assert summary.ratios([pid], [idle]).tolist() == [pytest.approx(max(pid, RATIO_FLOOR) / RATIO_FLOOR)]
    assert summary.ratios([pid], [idle])[0] < 1.1
    assert summary.ratios([0.02], [idle]).tolist() == [pytest.approx(0.02 / RATIO_FLOOR)]


def test_bench_cli_writes_strict_files_ratios_and_profile(tmp_path: Path) -> None:
    out = tmp_path / "b"
    argv = ["bench", "--controllers", "fixed=2.05,10,0.009", "--controllers", "ga-oracle,lstm"]
    argv += ["--scenarios", "heldout:4:1", "--out", str(out), "--workers", "1", "--no-progress"]
    assert main(argv) == 0
    text = (out / "results.json").read_text()
    recs = _strict(text)
    assert isinstance(recs, list) and len(recs) == 12
    assert {"controller", "spec", "scenario", "seed", "kind", "metrics", "objective"} <= set(recs[0])
    assert any(v is None for r in recs for v in r["metrics"].values())  # never-settled / down time: null
    back = read_records(out / "results.json")
    assert any(math.isinf(v) for r in back for v in r["metrics"].values() if isinstance(v, float))
    rows = list(csv.DictReader((out / "results.csv").open()))
    assert len(rows) == 12 and rows[0]["omega0_rpm"] and "setpoint_rpm" in rows[0]
    assert float(rows[0]["omega0_rpm"]) == recs[0]["scenario"]["omega0_rpm"]
    report = (out / "report.md").read_text()
    for needle in ("geomean J/J_ref", "within 1.1x", "worst J/J_ref", "profile.png", "sha256", "preset"):
        assert needle in report
    assert (out / "profile.png").stat().st_size > 1000
    assert _strict((out / "summary.json").read_text())


def test_bench_scenario_file_with_reference_objective(tmp_path: Path) -> None:
    f = tmp_path / "s.json"
    sc = {"omega0_rpm": 800, "setpoint_rpm": 1200, "load_torque_nm": 0.1, "duration_s": 0.5}
    f.write_text(json.dumps([{**sc, "reference_objective": 0.01}]))
    sset = bench.parse_scenarios(str(f))
    assert sset.reference == [0.01] and len(sset.scenarios) == 1
    runs = bench.run(["fixed"], sset, "paper", tmp_path / "o", workers=1, progress=False)
    s = json.loads((tmp_path / "o" / "summary.json").read_text())
    assert s["controllers"]["fixed"]["all"]["geomean_ratio"] == pytest.approx(runs[0].objective / 0.01)
    f.write_text(json.dumps([{**sc, "reference_objective": -1}]))
    with pytest.raises(ValueError, match="reference_objective"):
        bench.parse_scenarios(str(f))


def test_report_tables_keep_their_columns_and_a_reused_out_keeps_no_stale_figures(tmp_path: Path) -> None:
    """A '|' in a scenario's name split report.md's rows into extra columns, and a second run on fewer
    scenarios left the first run's figures beside a report that no longer showed them."""
    out = tmp_path / "o"
    scs = [
        Scenario(0.0, 100.0, 0.1, duration_s=0.1, name="a|b [x]"),
        Scenario(50.0, 20.0, 0.0, duration_s=0.1),
    ]
    bench.run(["fixed", "ga-oracle"], scs, "paper", out, workers=1, progress=False)
    figs = {"scenario-000-a-b-x.png", "scenario-001-step-50-20rpm.png"}  # bench.figure_name
    assert {p.name for p in out.glob("scenario*.png")} == figs
    (out / "scenario-007-step-1-2rpm.png").write_bytes(b"an earlier run's")  # the names bench writes
    (out / "scenario7.png").write_bytes(b"an earlier version's")  # the names bench wrote before #33
    (out / "scenario-notes.png").write_bytes(b"a user's")
    (out / "scenario\u00b2.png").write_bytes(b"a user's")  # isdigit() but not an int
    (out / "scenario8.png").mkdir()  # not a file bench wrote
    report = (out / "report.md").read_text()
    for table in report.split("\n\n"):
        rows = [r for r in table.splitlines() if r.startswith("|")]
        if rows:  # every row of a table has the columns of its header
            widths = {len(re.split(r"(?<!\\)\|", r)) for r in rows}
            assert len(widths) == 1, table
    assert "a\\|b" in report and "![#0 a\\|b (x)](scenario-000-a-b-x.png)" in report
    # GFM reads only \| as an escape inside backticks: a label's backslash must stay single there
    assert summary.md_cell("C:\\r|p", code=True) == "C:\\r\\|p" and summary.md_cell("a\\b") == "a\\\\b"
    bench.run(["fixed"], scs[1:], "paper", out, workers=1, progress=False)
    kept = {"scenario-000-step-50-20rpm.png", "scenario-notes.png", "scenario\u00b2.png", "scenario8.png"}
    assert {p.name for p in out.glob("scenario*.png")} == kept
    fresh = tmp_path / "fresh"  # a folder that never held a report: its files are not ours
    fresh.mkdir()
    (fresh / "scenario-003-step-1-2rpm.png").write_bytes(b"a user's")
    bench.run(["fixed"], scs[1:], "paper", fresh, workers=1, progress=False)
    assert (fresh / "scenario-003-step-1-2rpm.png").read_bytes() == b"a user's"


@pytest.mark.parametrize(
    "controllers,scenarios",
    [
        ("nope", "trials"),
        ("lstm,lstm", "trials"),
        ("sac=agents/checkpoints/ppo", "trials"),
        ("fixed", "heldout:3"),
        ("fixed", "heldout:3:1:60-0"),
        ("fixed", "heldout:3:1:0-x"),
        ("fixed", "heldout:3:1:0-60:9"),
        ("fixed", "no-such-file.json"),
        ("fixed", "profiles:3"),
        ("fixed", "profiles:0:1"),
        ("fixed", "profiles:3:x"),
        ("fixed", "load-steps:3"),
        ("fixed", "load-steps:0:1"),
    ],
)
def test_bench_cli_bad_input_is_one_line_exit_2(
    controllers: str, scenarios: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    argv = ["bench", "--controllers", controllers, "--scenarios", scenarios, "--out", str(tmp_path)]
    assert main([*argv, "--no-progress"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("dcmotor bench:") and "\n" not in err


def test_profiles_spec_is_the_closed_loop_phases_profile_draw() -> None:
    from agents.closed_loop import training_profiles

    sset = bench.parse_scenarios("profiles:7:4242")
    assert sset.scenarios == training_profiles(7, seed=4242)
    assert all(len(s.setpoint_profile) == 3 and s.duration_s == 1.5 for s in sset.scenarios)


def test_load_steps_hold_the_set_point_and_step_the_load_once() -> None:
    from dcmotor_env.scenario import load_steps

    sset = bench.parse_scenarios("load-steps:50:4242")
    assert sset.scenarios == load_steps(50, 4242) and sset.scenarios != load_steps(50, 0)
    for s in sset.scenarios:
        assert s.is_step and s.duration_s == 1.5
        (t0, tl0), (t1, tl1) = s.load_profile
        assert t0 == 0.0 and 0.4 <= t1 <= 1.1 and round(t1, 4) == t1 and 0.0 <= min(tl0, tl1) <= 0.5
    with pytest.raises(ValueError, match=r"window_s = \(0.5, 2.0\): must satisfy 0 < lo < hi < duration_s"):
        load_steps(3, 0, window_s=(0.5, 2.0))


def test_bench_references_schedule_and_time_optimal(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """J / J_schedule and J / J_time-optimal beside J / J_oracle. The schedule oracle starts from the
    run's ga-oracle gains, so no oracle ratio to it is below 1; the time-optimal transfer is undefined on
    the paper preset's ideal amplifier; a bad name is one line and exit 2."""
    out = tmp_path / "r"
    argv = ["bench", "--preset", "realistic", "--controllers", "fixed,ga-oracle", "--scenarios"]
    argv += ["heldout:3:5", "--references", "schedule,time-optimal", "--out", str(out), "--no-progress"]
    assert main([*argv, "--workers", "1"]) == 0
    summ = _strict((out / "summary.json").read_text())
    assert isinstance(summ, dict)
    refs = summ["references"]
    assert set(refs) == {"schedule", "time-optimal"} and refs["time-optimal"]["n_defined"] == 3
    ga = refs["schedule"]["controllers"]["ga-oracle"]["all"]
    assert ga["geomean_ratio"] >= 1.0 and ga["median_ratio"] >= 1.0
    fixed = refs["time-optimal"]["controllers"]["fixed"]["all"]
    assert fixed["geomean_ratio"] > 1.0  # the documented fixed PID is slower than the minimum-time transfer
    report = (out / "report.md").read_text()
    assert "## Against the schedule oracle" in report and "## Against the time-optimal transfer" in report
    assert "against the schedule reference (3 of 3" in capsys.readouterr().out
    j = bench.extra_references(["time-optimal"], [], Scenario.heldout(2, 5), get_preset("paper"), 0)
    assert np.all(np.isnan(j["time-optimal"]))
    with pytest.raises(SystemExit) as e:
        main([*argv[:-3], "--references", "schedule,bogus", "--out", str(tmp_path / "x")])
    assert e.value.code == 2
    err = capsys.readouterr().err.strip()
    assert "--references: bogus: must be among schedule, time-optimal" in err and "\n" not in err


def test_heldout_spec_with_a_setpoint_range() -> None:
    sset = bench.parse_scenarios("heldout:20:4:0-60")
    assert sset.scenarios == Scenario.heldout(20, 4, (0.0, 60.0))
    assert sset.source == "heldout:20:4:0-60 (Scenario.heldout(20, 4, setpoint_range_rpm=(0.0, 60.0)))"
    # exponents and a sign read as numbers; the rule, not the syntax, refuses a negative set-point
    assert bench.parse_scenarios("heldout:3:4:1e-1-6e1").scenarios == Scenario.heldout(3, 4, (0.1, 60.0))
    with pytest.raises(ValueError, match="0 <= lo"):
        bench.parse_scenarios("heldout:3:4:-5-60")
    precise = bench.parse_scenarios("heldout:3:4:2999.9999999-3000").source  # reproducible from the report
    assert precise.endswith("setpoint_range_rpm=(2999.9999999, 3000.0)))")
    assert bench.parse_scenarios("heldout:20:4").scenarios == Scenario.heldout(20, 4)
    with pytest.raises(ValueError, match="lo < hi"):
        bench.parse_scenarios("heldout:20:4:60-0")


def test_shipped_checkpoints_refused_for_another_preset(tmp_path: Path) -> None:
    # `lstm` alone means the preset's own shipped model; the paper preset's, named, is refused
    for spec in (
        "lstm=agents/checkpoints/lstm",
        "ppo=agents/checkpoints/ppo",
        "gain-table=agents/checkpoints/gain-table",
    ):
        argv = ["bench", "--controllers", spec, "--scenarios", "trials", "--preset", "realistic"]
        assert main([*argv, "--out", str(tmp_path / "y"), "--no-progress"]) == 2, spec


def test_robustness_table(tmp_path: Path) -> None:
    from experiments import robustness

    table = robustness.main(["--controllers", "fixed", "--out", str(tmp_path)])
    assert "inertia J +20%" in table and "load step" in table and (tmp_path / "robustness.md").exists()
    # the table reuses the noise sweep's nominal and 10 rpm runs: the same figures as evaluating them
    from agents.fixed import FixedController

    pairs = [("fixed", FixedController())]
    assert robustness.tables(pairs)[0] == robustness.table(pairs)


def test_reproduce_full_pipeline_small(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from experiments import reproduce
    from experiments.reproduce import full

    scale = {
        "n": 8,
        "population": 8,
        "generations": 2,
        "epochs": 2,
        "closed_loop": 1,
        "table": 2,
        "ppo": 600,
        "sac": 200,
    }
    trials_calls: list[tuple] = []
    real_run = reproduce.run

    def trials_run(*args, **kwargs):  # the trials on the artifacts made (recorded, then run)
        trials_calls.append((args, kwargs))
        # without the robustness tables (13 of the test's 38 s alone; the main job's tests check them)
        return real_run(*args, **{**kwargs, "robustness": False})

    monkeypatch.setattr(reproduce, "run", trials_run)
    recs = full(tmp_path, scale=scale)
    assert len(trials_calls) == 1
    names = {r["controller"] for r in recs}
    assert names == {"fixed", "gain-table", "ga-oracle", "lstm", "ann", "ppo", "sac"} and len(recs) == 21
    assert (tmp_path / "results" / "report.md").exists() and (tmp_path / "data" / "labels.csv").exists()
    from agents.guard import IntegralGuard
    from agents.lstm import LSTMController
    from agents.mlp import ANNController

    # as shipped (SHIPPED_GUARD): the LSTM with integral recovery, the ANN without
    assert LSTMController.load(tmp_path / "lstm").guard == IntegralGuard()
    assert ANNController.load(tmp_path / "ann").guard is None
    before = (tmp_path / "lstm" / "model.safetensors").stat().st_mtime_ns
    # every step's output exists: nothing is retrained. No step that makes an artifact may be called (each
    # refuses), and the trials are asked for on the same artifacts as before; their evaluation (the
    # first call's) is not repeated: its result was checked above
    from agents import guard
    from experiments import gain_table, train, train_sb3

    def refuse(*args, **kwargs):
        raise AssertionError("a step whose output exists ran again")

    for module, name in ((train, "train"), (train_sb3, "train_sb3"), (gain_table, "run"), (guard, "attach")):
        monkeypatch.setattr(module, name, refuse)

    def trials_again(*args, **kwargs):
        trials_calls.append((args, kwargs))
        return recs

    monkeypatch.setattr(reproduce, "run", trials_again)
    assert full(tmp_path, scale=scale) == recs
    assert len(trials_calls) == 2 and trials_calls[1] == trials_calls[0]
    assert (tmp_path / "lstm" / "model.safetensors").stat().st_mtime_ns == before


def test_reproduce_full_trains_with_the_shipped_closed_loop_settings() -> None:
    """`reproduce --full` must remake what is shipped: its closed-loop settings are those recorded in the
    shipped LSTM's and ANN's checkpoints (it once used 800 generations, then 1,200 for a 1,800 LSTM)."""
    from agents import checkpoint as ck
    from agents.guard import IntegralGuard
    from experiments.reproduce import SHIPPED_CLOSED_LOOP, SHIPPED_GUARD

    root = Path(__file__).resolve().parents[2] / "agents" / "checkpoints"
    for preset, kinds in SHIPPED_CLOSED_LOOP.items():
        for kind, want in kinds.items():
            _, meta = ck.load(root / kind if preset == "paper" else root / preset / kind)
            rec = meta["results"]["closed_loop"]["config"]
            cl = {k: v for k, v in want.items() if k != "gain_bounds"}
            assert {k: rec[k] for k in cl} == cl, (preset, kind)
            # the action head's box (TrainConfig.gain_bounds; the env's (0, 10)^3 when not given)
            box = meta["train_config"].get("gain_bounds", {"low": [0.0] * 3, "high": [10.0] * 3})
            low, high = want.get("gain_bounds", ((0.0,) * 3, (10.0,) * 3))
            assert (list(box["low"]), list(box["high"])) == (list(low), list(high)), (preset, kind)
            # integral recovery where it is shipped, with the defaults `reproduce --full` attaches
            guard = meta["target_space"].get("guard")
            assert guard == (IntegralGuard().to_dict() if kind in SHIPPED_GUARD[preset] else None), (
                preset,
                kind,
            )


def test_reproduce_full_trains_the_rl_models_with_their_shipped_recipes() -> None:
    """`reproduce --full` remakes the shipped PPO and SAC of each preset: hyperparameter file plus
    SHIPPED_RECIPE give exactly what each shipped model.json records (env options, residual base, number
    of envs, hyperparameters, steps, evaluation)."""
    import json

    from experiments.reproduce import SHIPPED_RL_STEPS
    from experiments.train_sb3 import SHIPPED_RECIPE, load_conf

    root = Path(__file__).resolve().parents[2] / "agents" / "checkpoints"
    for preset, algos in SHIPPED_RECIPE.items():
        for algo, recipe in algos.items():
            meta = json.loads(
                (root / algo if preset == "paper" else root / preset / algo)
                .joinpath("model.json")
                .read_text()
            )
            conf = load_conf(algo, recipe.get("conf_file"))
            assert meta["env_kwargs"] == {"preset": preset, **recipe["env_kwargs"]}, (preset, algo)
            assert meta.get("residual_base", {}).get("controller") == recipe.get("residual_base"), (
                preset,
                algo,
            )
            assert meta["n_envs"] == recipe.get("n_envs", conf["n_envs"]), (preset, algo)
            assert meta["hyperparameters"] == {**conf["hyperparams"], **recipe.get("hyperparams", {})}, (
                preset,
                algo,
            )
            steps = SHIPPED_RL_STEPS[preset][algo] or conf["n_timesteps"]
            assert meta["timesteps_requested"] == steps, (preset, algo)
            assert meta["eval"]["scenarios"] == f"Scenario.heldout({recipe.get('n_eval', 10)}, 10000)", (
                preset,
                algo,
            )


def test_the_drive_table_takes_each_runs_peak_and_the_realistic_drives_limits() -> None:
    from dcmotor_env.evaluation import Run
    from experiments.summary import drive_table

    def run(label: str, segs: list[tuple[float, float]]) -> Run:
        seg = [{"peak_voltage_v": v, "peak_current_a": i} for v, i in segs]
        metrics: dict = {"peak_voltage_v": float(np.mean([v for v, _ in segs])), "segments": seg}
        return Run(label, label, Scenario.trial(1), 0, metrics, 0.0, np.zeros((1, 3)))

    # a profile's peak is its largest segment's (its own metrics hold the mean); 24 V exactly is the limit
    runs = [run("a", [(10.0, 5.0), (30.0, 90.0)]), run("a", [(24.0, 80.0)]), run("b", [(5.0, 1.0)])]
    rows = [r for r in drive_table(runs).splitlines() if r.startswith("| `")]
    assert rows[0] == "| `a` | 2 | 27 | 30 | 85 | 90 | 50% | 50% |"
    assert rows[1] == "| `b` | 1 | 5 | 5 | 1 | 1 | 0% | 0% |"


def test_no_run_on_the_realistic_drive_goes_beyond_its_limits() -> None:
    from dcmotor_env.evaluation import evaluate
    from experiments.summary import drive_table, run_peak

    runs = evaluate(parse_specs("fixed,lstm"), [Scenario.trial(k) for k in (1, 2, 3)], "realistic")
    assert max(run_peak(r.metrics, "peak_voltage_v") for r in runs) <= 24.0 * (1 + 1e-9)
    assert max(run_peak(r.metrics, "peak_current_a") for r in runs) <= 80.0 * (1 + 1e-9)
    assert all(r.endswith("| 0% | 0% |") for r in drive_table(runs).splitlines() if r.startswith("| `"))
