"""The selection set (``studies.selection``): its parts, and ratios that are 1 by construction."""

from __future__ import annotations

import numpy as np
import pytest

from agents.closed_loop import training_profiles
from agents.registry import parse_specs
from dcmotor_env.scenario import Scenario
from studies import selection


def test_the_selection_set_is_what_the_readme_says() -> None:
    parts = selection.selection_set()
    assert parts["steps"] == Scenario.heldout(120, 31)
    assert [len(parts[k]) for k in ("steps", "uniform", "operating")] == [120, 60, 60]
    assert all(len(p.setpoint_profile) == 3 and p.duration_s == 1.5 for p in parts["uniform"])
    for p in parts["operating"]:  # Trial 3's shape: five set-points held 1 s, moving by <= 600 rpm
        sp = np.array([v for _, v in p.setpoint_profile])
        assert sp.size == 5 and p.duration_s == 5.0 and np.all(np.abs(np.diff(sp)) <= 600.0 + 1e-9)
    # none of them is a closed-loop training profile (seed 0) or a README test profile (seed 4242)
    train = {repr(s.to_dict()) for s in training_profiles(400, 0) + training_profiles(100, 4242)}
    assert not train & {repr(s.to_dict()) for s in parts["uniform"] + parts["operating"]}


def test_ratios_against_the_controller_itself_are_one(monkeypatch: pytest.MonkeyPatch) -> None:
    steps = Scenario.heldout(4, 8)
    small = {
        "steps": steps,
        "uniform": training_profiles(2, 5151),
        "operating": training_profiles(1, 5152, segments=5, segment_s=1.0, change_rpm=600.0),
    }
    monkeypatch.setattr(selection, "selection_set", lambda: small)
    res = selection.run(parse_specs("fixed,ga-oracle"))
    # profiles are scored against the fixed gains, steps against the GA oracle (seeded: the same J)
    assert res["fixed"]["uniform profiles"] == res["fixed"]["operating profiles"] == 1.0
    assert all(
        res["ga-oracle"][c] == pytest.approx(1.0, rel=1e-12) for c in ("steps", "up", "down", "worst step")
    )
    assert res["fixed"]["worst step"] > 1.0 and res["fixed"]["all"] == pytest.approx(
        res["fixed"]["steps"] ** (4 / 7), rel=1e-12
    )
    kinds = {"up" if s.setpoint_at(0.0) > s.omega0_rpm else "down" for s in steps}
    assert kinds == {"up", "down"}
    assert "| fixed |" in selection.table(res)


def test_bad_controllers_are_one_line_exit_2(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as e:
        selection.main(["--controllers", "nosuch"])
    err = capsys.readouterr().err.strip()
    assert e.value.code == 2 and "\n" not in err and "nosuch" in err, err
