from __future__ import annotations

import numpy as np
import pytest

from agents.fixed import FixedController
from agents.registry import default_label, make_controller


class Constant:
    """A user's own controller, as `module:Class`."""

    def reset(self, seed=None):
        pass

    def act(self, obs, info):
        return np.array([0.0, 1.0, -0.5], dtype=np.float32)


def test_names_paths_and_user_classes() -> None:
    assert isinstance(make_controller("fixed"), FixedController)
    f = make_controller("fixed=1.5,10,0.003")
    np.testing.assert_allclose(f.gains, [1.5, 10, 0.003])
    c = make_controller("tests.agents.test_registry:Constant")
    assert isinstance(c, Constant)
    assert default_label("lstm", "runs/x") == "lstm[x]" and default_label("ppo", "a/b/model.zip") == "ppo[b]"
    with pytest.raises(ValueError, match="must be one of"):
        make_controller("pid2000")
    with pytest.raises(ValueError, match="cannot import"):
        make_controller("no_such_module:Thing")


def test_each_preset_has_its_own_shipped_artifacts_and_stale_ones_are_refused(tmp_path) -> None:
    import json

    from agents.artifacts import SHIPPED_ROOT, shipped_artifact
    from agents.gain_table import GainTableError, load_table
    from dcmotor_env.params import PRESETS

    assert shipped_artifact("lstm", "paper") is None  # the loaders' own default
    assert shipped_artifact("ppo", "realistic") == str(SHIPPED_ROOT / "realistic" / "ppo")
    # an artifact records the preset's full settings; one made under an earlier definition is refused
    d = json.loads((SHIPPED_ROOT / "gain-table" / "table.json").read_text())
    d["meta"]["plant"] = PRESETS["paper"].replace(current_limit_a=50.0).to_dict()
    p = tmp_path / "table.json"
    p.write_text(json.dumps(d))
    with pytest.raises(GainTableError, match=r"earlier definition of preset 'paper'.*current_limit_a"):
        load_table(p)
    d["meta"]["plant"] = PRESETS["paper"].to_dict()
    p.write_text(json.dumps(d))
    assert load_table(p)[0].preset == "paper"


def test_an_artifact_without_plant_settings_is_refused_except_for_paper() -> None:
    from dcmotor_env.params import plant_mismatch

    assert plant_mismatch(None, "paper") is None  # shipped paper artifacts predate the record
    assert "records no plant settings" in str(plant_mismatch(None, "realistic"))


def test_loaders_pick_the_presets_own_artifact_without_a_path() -> None:
    # Regression: the per-preset default was chosen in make_controller only, so a loader called directly
    # with preset="realistic" loaded the paper preset's artifact and refused it.
    from agents.artifacts import SHIPPED_ROOT
    from agents.gain_table import GainTableController
    from agents.lstm import LSTMController
    from agents.sb3 import SB3Controller

    assert LSTMController.load(preset="realistic").path == SHIPPED_ROOT / "realistic" / "lstm"
    assert (
        SB3Controller.load(algo="ppo", preset="realistic").path
        == SHIPPED_ROOT / "realistic" / "ppo" / "model.zip"
    )
    assert GainTableController.load(preset="realistic").table.preset == "realistic"


@pytest.mark.parametrize("kind", ["lstm", "ppo", "gain-table"])
def test_every_loader_refuses_a_stale_artifact_even_when_no_preset_is_named(kind, monkeypatch) -> None:
    # the LSTM and SB3 loaders checked the recorded plant only when the caller named a preset; the
    # gain table always did. Now all three check it against the preset the artifact records.
    import dcmotor_env.params as params
    from agents.artifacts import SHIPPED_ROOT
    from agents.gain_table import GainTableError, load_table
    from agents.lstm import LSTMController
    from agents.sb3 import SB3Controller

    real = params.get_preset
    monkeypatch.setattr(
        params,
        "get_preset",
        lambda name: real(name).replace(current_limit_a=50.0) if name == "realistic" else real(name),
    )
    path = SHIPPED_ROOT / "realistic" / kind
    load = {"lstm": LSTMController.load, "ppo": SB3Controller.load, "gain-table": load_table}[kind]
    with pytest.raises(
        (GainTableError, ValueError, RuntimeError), match=r"earlier definition of preset 'realistic'"
    ):
        load(path)
    monkeypatch.setattr(params, "get_preset", real)
    load(path)  # the current definition loads
