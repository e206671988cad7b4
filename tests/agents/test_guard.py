"""Integral recovery (agents/guard.py): its rule on synthetic decisions, its checkpoint field, and the
closed-loop failure it was made for (docs/results/guard.md)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from agents import checkpoint as ck
from agents.guard import GuardState, IntegralGuard, attach
from agents.lstm import LSTMController
from dcmotor_env.evaluation import evaluate
from dcmotor_env.params import RAD_S_PER_RPM
from dcmotor_env.scenario import Scenario
from experiments.cli import main as cli

SHIPPED = Path("agents/checkpoints/lstm")
#: heldout:1000:99 #395: a step down to 17 rpm under 0.44 N m, where the shipped network's P loop (Ki about
#: 1e-4 after braking) stays just outside the 2 % band until the end
FRAGILE = Scenario(708.2531215908396, 17.170724675650728, 0.4436895642027444)


def info(err: float, rate: float, sp_rpm: float = 100.0, rows: int = 1) -> dict:
    f = np.tile([err, 0.0, rate], (rows, 1))
    return {"features": f, "setpoint_rpm": np.full(rows, sp_rpm)}


BAND = 0.02 * 100.0 * RAD_S_PER_RPM  # rad/s, at the 100 rpm set-point of ``info``


def test_guard_fires_after_persist_stuck_decisions_and_holds_until_the_setpoint_changes() -> None:
    g = IntegralGuard(persist=3)
    st = GuardState(g)
    net = np.array([[9.0, 1e-4, 0.03]])
    out = [st.apply(net, info(1.5 * BAND, 0.0)) for _ in range(4)]
    np.testing.assert_array_equal(out[0], net)
    np.testing.assert_array_equal(out[1], net)
    np.testing.assert_array_equal(out[2], [[g.kp, g.ki, 0.03]])  # the third stuck decision
    # latched: it stays on once the error is back in the band and the network raises Ki itself
    np.testing.assert_array_equal(
        st.apply(np.array([[9.0, 0.5, 0.03]]), info(0.0, 0.0)), [[g.kp, 10.0, 0.03]]
    )
    # the network's own gains are kept where they already satisfy the rule
    np.testing.assert_array_equal(
        st.apply(np.array([[1.0, 10.0, 0.01]]), info(0.0, 0.0)), [[1.0, 10.0, 0.01]]
    )
    # a new set-point releases it, and the count starts again
    np.testing.assert_array_equal(st.apply(net, info(1.5 * BAND, 0.0, sp_rpm=200.0)), net)


@pytest.mark.parametrize(
    ("why", "err", "rate", "ki"),
    [
        ("inside the band", 0.9 * BAND, 0.0, 1e-4),
        ("still in the transient (beyond width bands)", 11 * BAND, 0.0, 1e-4),
        ("closing on the band within the horizon", 1.5 * BAND, 0.6 * BAND / 0.1, 1e-4),
        ("the network's integral is on", 1.5 * BAND, 0.0, 0.2),
    ],
)
def test_guard_does_not_fire(why: str, err: float, rate: float, ki: float) -> None:
    st = GuardState(IntegralGuard(persist=2))
    net = np.array([[9.0, ki, 0.03]])
    for _ in range(20):
        np.testing.assert_array_equal(st.apply(net, info(err, rate)), net, err_msg=why)


def test_guard_rows_are_independent_and_a_stuck_run_must_be_unbroken() -> None:
    st = GuardState(IntegralGuard(persist=2))
    net = np.array([[9.0, 1e-4, 0.03]] * 2)
    f = {
        "features": np.array([[1.5 * BAND, 0, 0], [1.5 * BAND, 0, 0]]),
        "setpoint_rpm": np.array([100.0, 100.0]),
    }
    st.apply(net, f)
    f["features"] = np.array([[1.5 * BAND, 0, 0], [0.5 * BAND, 0, 0]])  # row 1 breaks its run
    out = st.apply(net, f)
    assert out[0, 1] == 10.0 and out[1, 1] == 1e-4
    f["features"] = np.array([[1.5 * BAND, 0, 0], [1.5 * BAND, 0, 0]])
    assert st.apply(net, f)[1, 1] == 1e-4  # one stuck decision again, not two
    st.reset()
    assert st.apply(net, f)[0, 1] == 1e-4  # a reset forgets the latch


@pytest.mark.parametrize(
    ("field", "value", "rule"),
    [
        ("kp", 0.0, "> 0"),
        ("ki", float("nan"), "finite"),
        ("width", 1.0, "> 1"),
        ("persist", 0, "int >= 1"),
        ("persist", 2.5, "int >= 1"),
        ("horizon_s", "0.1", "real number"),
    ],
)
def test_guard_config_errors_name_field_value_and_rule(field: str, value: object, rule: str) -> None:
    with pytest.raises(ValueError, match=f"IntegralGuard.{field} = .*{rule}"):
        IntegralGuard(**{field: value})  # type: ignore[arg-type]


def test_guard_dict_round_trip_and_unknown_keys() -> None:
    g = IntegralGuard(kp=2.5, persist=7)
    assert IntegralGuard.from_dict(g.to_dict()) == g
    with pytest.raises(ValueError, match=r"unknown key\(s\) \['kd'\]"):
        IntegralGuard.from_dict({**g.to_dict(), "kd": 1.0})


def test_the_shipped_lstm_settles_the_fragile_step_only_with_its_guard() -> None:
    """The failure the guard was made for: without it the shipped weights never settle on FRAGILE (J is
    the 1e3 penalty); with it they do, at 3.63x the GA oracle's J there (18.6 against 5.13: the oracle's
    constant gains land in the band by a hair)."""
    shipped = LSTMController.load()
    assert shipped.guard == IntegralGuard()
    w, meta = ck.load(SHIPPED)
    bare = {**meta, "target_space": {k: v for k, v in meta["target_space"].items() if k != "guard"}}
    runs = evaluate([("guarded", shipped), ("bare", LSTMController(w, bare))], [FRAGILE])
    j = {r.controller: r.objective for r in runs}
    assert j["bare"] > 1e3
    assert j["guarded"] < 4 * 5.13
    g = runs[0].gains
    assert g[0, 1] < 1.0 and np.all(g[-50:, 1] == 10.0) and np.all(g[-50:, 0] <= 3.0)
    # the single env (info entries as scalars and 1-D features) gives the vector env's run, twice
    from tests.agents.test_controllers import run_episode

    options = {k: v for k, v in FRAGILE.to_dict().items() if v is not None}
    for _ in range(2):
        assert run_episode(shipped, options)["objective"] == pytest.approx(j["guarded"], rel=1e-4)
    # the harness stacks learned controllers only when they decide alike: the guard is part of that
    assert LSTMController.stacked([shipped, LSTMController(w, meta)]) is not None
    assert LSTMController.stacked([shipped, LSTMController(w, bare)]) is None
    # and the report's provenance tells them apart (their weights' sha256 is the same)
    from experiments.bench import artifact

    assert artifact(shipped)["guard"] == IntegralGuard().to_dict()
    assert "guard" not in artifact(LSTMController(w, bare))


def test_attach_writes_a_hashed_field_and_refuses_edits(tmp_path: Path) -> None:
    src = tmp_path / "src"
    shutil.copytree(SHIPPED, src)
    out = attach(src, tmp_path / "out", IntegralGuard(kp=2.0))
    assert LSTMController.load(out).guard == IntegralGuard(kp=2.0)
    assert (out / "model.safetensors").read_bytes() == (src / "model.safetensors").read_bytes()
    meta = json.loads((out / "checkpoint.json").read_text())
    meta["target_space"]["guard"]["kp"] = 9.0
    (out / "checkpoint.json").write_text(json.dumps(meta))
    with pytest.raises(ck.CheckpointError, match=r"target_space\.guard\.kp = 9\.0 was edited"):
        LSTMController.load(out)
    assert LSTMController.load(attach(src, tmp_path / "bare", None)).guard is None
    # --remove ignores the rule's settings
    assert (
        cli(["guard", "--checkpoint", str(src), "--out", str(tmp_path / "b2"), "--remove", "--persist", "0"])
        == 0
    )
    assert LSTMController.load(tmp_path / "b2").guard is None


def test_guard_cli_bad_input_is_one_line_and_exit_2(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert cli(["guard", "--checkpoint", str(SHIPPED), "--out", str(tmp_path / "x"), "--persist", "0"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "IntegralGuard.persist = 0" in err
    assert cli(["guard", "--checkpoint", "agents/checkpoints/gain-table", "--out", str(tmp_path / "y")]) == 2
    assert "checkpoint.json: missing" in capsys.readouterr().err
    assert not (tmp_path / "x").exists() and not (tmp_path / "y").exists()
    (tmp_path / "file").write_text("")
    other = tmp_path / "other"
    shutil.copytree("agents/checkpoints/ann", other)
    before = (other / "checkpoint.json").read_bytes()
    for out, says in (
        ("", "must name a folder"),
        (tmp_path / "file", "a file is in the way"),
        (other, "holds another checkpoint"),
    ):
        assert cli(["guard", "--checkpoint", str(SHIPPED), "--out", str(out)]) == 2
        err = capsys.readouterr().err.strip()
        assert err.count("\n") == 0 and says in err, err
    assert (other / "checkpoint.json").read_bytes() == before
