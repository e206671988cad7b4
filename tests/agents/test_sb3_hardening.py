"""Issue #33: model.json is sealed; zip bombs and huge architectures are refused before any allocation;
the batched VecEnv takes make_vec_env's ``env_kwargs=``."""

from __future__ import annotations

import io
import json
import shutil
import time
import tracemalloc
import zipfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest

pytest.importorskip("stable_baselines3")

import agents.sb3 as sb3
from agents.checkpoint import seal
from agents.sb3 import SEAL_FIELDS, SEALED, SB3Controller, SB3LoadError
from agents.sb3_vec import DCMotorSB3VecEnv
from dcmotor_env.files import sha256_file

SHIPPED = Path(__file__).resolve().parents[2] / "agents" / "checkpoints"
OBS = np.random.default_rng(33).uniform(-3, 3, (8, 5)).astype(np.float32)


def _copy(tmp_path: Path, name: str = "ppo") -> Path:
    """A copy of the shipped model ``name`` (paper preset): its zip and its sealed model.json."""
    d = tmp_path / name.replace("/", "-")
    d.mkdir()
    for f in ("model.zip", "model.json"):
        shutil.copy(SHIPPED / name / f, d / f)
    return d


def _meta(d: Path) -> dict[str, Any]:
    meta: dict[str, Any] = json.loads((d / "model.json").read_text())
    return meta


def _write(d: Path, meta: dict[str, Any]) -> None:
    (d / "model.json").write_text(json.dumps(meta, indent=1))


def _resealed(meta: dict[str, Any]) -> dict[str, Any]:
    """``meta`` sealed again as train-sb3 would have written it (what someone holding both files can do:
    the seal detects edits, it is no signature)."""
    body = {k: v for k, v in meta.items() if k not in SEAL_FIELDS}
    return {**body, **seal(body, SEALED)}


def _rezip(
    src: Path,
    dst: Path,
    replace: dict[str, bytes | Callable[[zipfile.ZipFile], None]] | None = None,
    extra: int = 0,
    compression: int = zipfile.ZIP_STORED,
) -> None:
    """``dst``: the entries of ``src``, those in ``replace`` replaced by bytes or written by a function
    (streamed), ``extra`` empty entries more, then ``dst``'s model.json resealed with its new sha256."""
    replace = replace or {}
    with zipfile.ZipFile(src / "model.zip") as z, zipfile.ZipFile(dst / "model.zip", "w", compression) as out:
        for name in z.namelist():
            new = replace.get(name, z.read(name))
            if callable(new):
                new(out)
            else:
                out.writestr(name, new)
        for i in range(extra):
            out.writestr(f"extra{i}", b"")
    _write(dst, _resealed({**_meta(src), "sha256": sha256_file(dst / "model.zip")}))


def _raw(ctrl: SB3Controller) -> np.ndarray:
    """The policy's deterministic actions for ``OBS`` (before any residual base)."""
    return np.asarray(ctrl.model.predict(OBS, deterministic=True)[0])


def _no_policy_built(monkeypatch: pytest.MonkeyPatch) -> None:
    """Building any SB3 policy fails the test: the refusal must come before the allocation."""
    from stable_baselines3.common.policies import BasePolicy

    def built(self: Any, *args: Any, **kwargs: Any) -> None:
        raise AssertionError("the policy was built (its parameters allocated) before the refusal")

    monkeypatch.setattr(BasePolicy, "__init__", built)


# -- 1. model.json is sealed -------------------------------------------------------------------------


def test_every_shipped_model_is_sealed_and_loads() -> None:
    for algo in ("ppo", "sac"):
        for preset in ("paper", "realistic"):
            ctrl = SB3Controller.load(algo=algo, preset=preset)
            assert set(SEAL_FIELDS) <= set(ctrl.meta) and _raw(ctrl).shape == (8, 3)
    # the PPO learnt a residual around the gain table; the SAC acts on the residual map without one (the
    # documented fixed PID is its action 0): a legitimate configuration, which the seal keeps as it is
    assert SB3Controller.load(algo="ppo").base is not None
    sac = SB3Controller.load(algo="sac")
    assert sac.base is None and sac.own_map.kind == "residual"


@pytest.mark.parametrize(
    ("edit", "match"),
    [
        # the residual base removed: the policy acted around the fixed PID instead of the gain table
        (lambda m: m.pop("residual_base"), r"field residual_base\.controller was removed"),
        (lambda m: m["env_kwargs"].update(action_decades=[2, 2, 2]),
         r"env_kwargs\.action_decades = \[2, 2, 2\] was edited"),
        (lambda m: m["env_kwargs"].update(weights=[1, 1, 1, 2]), r"env_kwargs\.weights = .* was added"),
        (lambda m: m["policy_kwargs"].update(log_std_init=0), r"policy_kwargs\.log_std_init = 0 was edited"),
        (lambda m: m.update(vec_env="DummyVecEnv"), r"field vec_env = 'DummyVecEnv' was edited"),
        (lambda m: m.update(seed=1), r"field seed = 1 was edited"),
        (lambda m: m.update(notes="x"), r"field 'notes' is not a model.json field"),
    ],
)  # fmt: skip
def test_an_edited_added_or_removed_field_is_refused_naming_it(
    tmp_path: Path, edit: Callable[[dict[str, Any]], Any], match: str
) -> None:
    d = _copy(tmp_path)
    meta = _meta(d)
    edit(meta)
    _write(d, meta)
    with pytest.raises(SB3LoadError, match=match) as e:
        SB3Controller.load(d)
    assert "\n" not in str(e.value)


def test_a_field_removed_with_its_hash_and_an_unsealed_file_are_refused(tmp_path: Path) -> None:
    d = _copy(tmp_path)
    meta = _meta(d)
    del meta["residual_base"]
    for k in [k for k in meta["fields_sha256"] if k.startswith("residual_base.")]:
        del meta["fields_sha256"][k]
    _write(d, meta)
    with pytest.raises(SB3LoadError, match="removed together with its fields_sha256 entry"):
        SB3Controller.load(d)
    _write(d, {k: v for k, v in _meta(SHIPPED / "ppo").items() if k not in SEAL_FIELDS})
    with pytest.raises(SB3LoadError, match=r"not sealed .* python -m agents\.sb3 --seal .*model\.zip"):
        SB3Controller.load(d)


def test_annotations_may_change(tmp_path: Path) -> None:
    d = _copy(tmp_path)
    meta = _meta(d)
    meta["eval"]["objective_geomean"] = 99.0
    meta["train_seconds"], meta["package_version"] = 1.0, "9.9"
    _write(d, meta)
    np.testing.assert_array_equal(_raw(SB3Controller.load(d)), _raw(SB3Controller.load(algo="ppo")))


def test_seal_command_seals_only_a_verified_model(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    d = _copy(tmp_path)
    zip_bytes = (d / "model.zip").read_bytes()
    sealed = _meta(d)
    old = {k: v for k, v in sealed.items() if k not in SEAL_FIELDS}  # as written before the seal
    _write(d, {**old, "sha256": "0" * 64})  # a zip that is not the one recorded
    before = (d / "model.json").read_text()
    assert sb3.main(["--seal", str(d / "model.zip")]) == 2
    assert "does not match" in capsys.readouterr().err and (d / "model.json").read_text() == before
    _write(d, {**old, "residual_base": {**old["residual_base"], "sha256": "1" * 64}})
    assert sb3.main(["--seal", str(d)]) == 2  # the whole load runs first: here the base is another table
    assert "trained around" in capsys.readouterr().err
    _write(d, old)
    assert sb3.main(["--seal", str(d / "model.zip")]) == 0
    assert _meta(d) == sealed and (d / "model.zip").read_bytes() == zip_bytes
    assert sb3.main(["--seal", str(d)]) == 0 and "already sealed" in capsys.readouterr().out
    meta = _meta(d)
    meta["env_kwargs"]["action_decades"] = [2, 2, 2]
    _write(d, meta)
    assert sb3.main(["--seal", str(d)]) == 2  # never re-seals an edit
    assert "action_decades" in capsys.readouterr().err


def test_train_sb3_writes_a_sealed_strict_model_json(tmp_path: Path) -> None:
    from experiments.train_sb3 import train_sb3

    meta = train_sb3(
        "a2c", 20, tmp_path, seed=0, n_eval=1, eval_freq=20, n_envs=1, hyperparams={"n_steps": 10}
    )
    on_disk = _meta(tmp_path)
    assert on_disk == meta and set(SEAL_FIELDS) <= set(on_disk)
    assert on_disk["fields_sha256"]["sha256"] and _raw(SB3Controller.load(tmp_path)).shape == (8, 3)
    on_disk["n_envs"] = 2
    _write(tmp_path, on_disk)
    with pytest.raises(SB3LoadError, match="field n_envs = 2 was edited"):
        SB3Controller.load(tmp_path)
    with pytest.raises(ValueError, match=r"field eval\.history\.0\.1 = inf: must be finite"):
        sb3.write_metadata(tmp_path / "x.json", {**meta, "eval": {"history": [[1, float("inf")]]}})
    with pytest.raises(ValueError, match="'notes'"):
        sb3.write_metadata(tmp_path / "x.json", {**meta, "notes": ""})
    assert not (tmp_path / "x.json").exists()


# -- 2. zip bombs and huge architectures -------------------------------------------------------------


def _refusal(d: Path) -> tuple[str, float, float]:
    """The load's refusal of ``d``, its seconds and its peak of traced memory in MB."""
    tracemalloc.start()
    t = time.perf_counter()
    try:
        with pytest.raises(SB3LoadError) as e:
            SB3Controller.load(d)
        return str(e.value), time.perf_counter() - t, tracemalloc.get_traced_memory()[1] / 1e6
    finally:
        tracemalloc.stop()


def test_a_data_entry_bomb_is_refused_from_the_zip_directory(tmp_path: Path) -> None:
    src, d = _copy(tmp_path), tmp_path / "bomb"
    d.mkdir()

    def zeros(out: zipfile.ZipFile) -> None:  # 64 MiB of zeros, 65 KB deflated
        with out.open("data", "w") as f:
            chunk = bytes(1 << 20)
            for _ in range(64):
                f.write(chunk)

    _rezip(src, d, {"data": zeros}, compression=zipfile.ZIP_DEFLATED)
    assert (d / "model.zip").stat().st_size < 1 << 20
    msg, seconds, peak_mb = _refusal(d)
    assert (
        f"entry data inflates to {64 << 20} bytes; the limit is {sb3.MAX_DATA_BYTES} (MAX_DATA_BYTES)" in msg
    )
    assert seconds < 1.0 and peak_mb < 50, (seconds, peak_mb)


def test_policy_pth_and_directory_limits(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    src = _copy(tmp_path)
    many = tmp_path / "many"
    many.mkdir()
    _rezip(src, many, extra=sb3.MAX_ENTRIES)
    assert f"the limit is {sb3.MAX_ENTRIES} (MAX_ENTRIES)" in _refusal(many)[0]
    # a deflated record inside policy.pth: torch inflates it whatever its size
    with zipfile.ZipFile(src / "model.zip") as z:
        torch_zip = zipfile.ZipFile(io.BytesIO(z.read("policy.pth")))
    deflated = io.BytesIO()
    with zipfile.ZipFile(deflated, "w", zipfile.ZIP_DEFLATED) as out:
        for name in torch_zip.namelist():
            out.writestr(name, torch_zip.read(name))
    inner = tmp_path / "inner"
    inner.mkdir()
    _rezip(src, inner, {"policy.pth": deflated.getvalue()})
    assert "policy.pth: record archive/data.pkl is compressed" in _refusal(inner)[0]
    monkeypatch.setattr(sb3, "MAX_POLICY_BYTES", 16 << 10)
    assert (
        "entry policy.pth inflates to 42492 bytes; the limit is 16384 (MAX_POLICY_BYTES)" in _refusal(src)[0]
    )


@pytest.mark.parametrize(
    ("net_arch", "match"),
    [
        # pi and vf: 2 x 3.6e9 parameters, 28.8 GB
        ([60000, 60000],
         r"net_arch': \[60000, 60000\]\} make a policy of 7201080007 parameters; the limit is 16777216"
         r" \(MAX_PARAMS\)"),
        ([600, 600],
         r"make a policy of 730807 float32 parameters \(2923228 bytes\), but policy\.pth holds 42492 bytes"),
        ({"pi": [64, 0]}, r"net_arch\.pi = \[64, 0\]: must be a list of ints >= 1"),
    ],
)  # fmt: skip
def test_an_architecture_too_big_for_its_weights_is_refused_before_it_is_built(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, net_arch: Any, match: str
) -> None:
    src, d = _copy(tmp_path), tmp_path / "arch"
    d.mkdir()
    with zipfile.ZipFile(src / "model.zip") as z:
        data = json.loads(z.read("data"))
    data["policy_kwargs"] = {**data["policy_kwargs"], "net_arch": net_arch}
    _rezip(src, d, {"data": json.dumps(data).encode()})
    _no_policy_built(monkeypatch)
    msg, seconds, _ = _refusal(d)
    assert seconds < 1.0
    assert __import__("re").search(match, msg), msg


@pytest.mark.parametrize(
    ("algo", "kwargs"),
    [
        ("ppo", {}),
        ("ppo", {"net_arch": {"pi": [16, 8], "vf": [4]}, "use_sde": True}),
        pytest.param(
            "ppo",
            {"net_arch": [{"pi": [6], "vf": [7, 3]}]},  # SB3 1.x's form, which SB3 reads with a warning
            marks=pytest.mark.filterwarnings("ignore:As shared layers"),
        ),
        ("a2c", {"net_arch": []}),
        ("sac", {"net_arch": {"pi": [16], "qf": [8, 8]}, "n_critics": 3}),
        ("td3", {"net_arch": [20, 10]}),
        ("recurrentppo", {"lstm_hidden_size": 16, "n_lstm_layers": 2}),
        ("recurrentppo", {"lstm_hidden_size": 8, "shared_lstm": True, "enable_critic_lstm": False}),
        ("recurrentppo", {"lstm_hidden_size": 8, "enable_critic_lstm": False, "net_arch": [5]}),
    ],
)
def test_the_parameter_count_is_that_of_the_policy_sb3_builds(algo: str, kwargs: dict[str, Any]) -> None:
    import gymnasium as gym

    import dcmotor_env  # noqa: F401

    env = gym.make("DCMotorPID-v0")
    policy = sb3.algo_class(algo).policy_aliases[sb3.POLICY[algo]](
        env.observation_space, env.action_space, lambda _: 0.0, **kwargs
    )
    assert sb3.policy_parameters(algo, kwargs, 5, 3) == sum(t.numel() for t in policy.state_dict().values())


# -- 3. the batched VecEnv takes env_kwargs= ---------------------------------------------------------

RL: dict[str, Any] = {"action_map": "residual", "action_decades": [1, 1, 1], "reward_j_scale": 1e-3}


def test_the_vec_env_takes_env_kwargs_as_make_vec_env_does() -> None:
    a = DCMotorSB3VecEnv(3, env_kwargs=RL)
    b = DCMotorSB3VecEnv(3, **RL)
    c = DCMotorSB3VecEnv(
        3, env_kwargs={"action_map": "residual"}, action_decades=[1, 1, 1], reward_j_scale=1e-3
    )
    assert a.venv.config == b.venv.config == c.venv.config and a.policy_map.kind == "residual"
    act = np.full((3, 3), 0.3, dtype=np.float32)
    for v in (a, b, c):
        v.seed(5)
    first = [v.reset() for v in (a, b, c)]
    steps = [v.step(act) for v in (a, b, c)]
    np.testing.assert_array_equal(first[0], first[1])
    np.testing.assert_array_equal(first[0], first[2])
    np.testing.assert_array_equal(steps[0][1], steps[1][1])
    np.testing.assert_array_equal(steps[0][1], steps[2][1])
    assert DCMotorSB3VecEnv(2, residual_base="gain-table", env_kwargs=RL).base is not None


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"env_kwargs": {"preset": "paper"}, "preset": "realistic"},
         "'preset' given both in env_kwargs and as a keyword"),
        ({"presett": "paper"}, r"keyword 'presett' is not an option of DCMotorPID-v0; its options: preset, "),
        ({"env_kwargs": {"presett": "paper"}}, "env_kwargs key 'presett' is not an option"),
        ({"env_kwargs": {"n_envs": 4}}, "'n_envs' is not an option .* num_envs"),
        ({"env_kwargs": {"residual_base": "gain-table"}}, "pass residual_base= to DCMotorSB3VecEnv itself"),
        ({"env_kwargs": ["paper"]}, r"env_kwargs = \['paper'\]: must be a dict"),
    ],
)  # fmt: skip
def test_vec_env_keywords_are_refused_naming_them(kwargs: dict[str, Any], match: str) -> None:
    with pytest.raises(TypeError, match=match):
        DCMotorSB3VecEnv(2, **kwargs)
