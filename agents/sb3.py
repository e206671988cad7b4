"""Stable-Baselines3 policies as controllers, loaded without unpickling anything from the file.

An SB3 zip's ``data`` entry holds cloudpickled objects (policy class, spaces, schedules) and SB3's own
``load`` unpickles them: a crafted zip runs code. So we never call it. ``SB3Controller.load`` rebuilds
the policy from trusted parts only: the algorithm's policy class (``MlpPolicy``; RecurrentPPO's
``MlpLstmPolicy``), the observation and action spaces of ``DCMotorPID-v0`` built from the JSON
``env_kwargs`` in ``model.json``, the ``policy_kwargs`` that are plain JSON in ``data`` (else the JSON
``policy_kwargs`` of ``model.json``), and the weights in ``policy.pth`` read with
``torch.load(weights_only=True)`` (tensors only; anything else is refused). The sha256 in
``model.json`` beside the zip detects a corrupted or swapped file; it is not what keeps the load safe.

``model.json`` is sealed like a checkpoint's ``checkpoint.json`` (``agents.checkpoint.seal``): every field
in ``SEALED`` (what decides what the policy does, and the recipe it was trained with) is hashed, so that a
field edited, added or removed after training is refused naming it; ``ANNOTATIONS`` (results, timings,
versions) are not hashed, and any other field is refused. A file written before the seal is refused with
the command that seals it once its zip matches its recorded sha256 (``python -m agents.sb3 --seal``).

Before anything is inflated or allocated, the zip's sizes are read from its directory and held to the
named limits of ``agents.sb3_zip`` (the torch archive in ``policy.pth`` must hold its records
uncompressed, as ``torch.save`` writes them), and the parameters of the recorded architecture are counted
(``policy_parameters``) against ``MAX_PARAMS`` and against the bytes ``policy.pth`` holds: a zip bomb or a
``net_arch`` of billions of weights is refused in one line.
"""

from __future__ import annotations

import argparse
import io
import json
import os
import re
import sys
from dataclasses import replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from agents.artifacts import SHIPPED_ROOT, shipped_artifact
from agents.checkpoint import check_seal, seal
from agents.sb3_zip import (
    ARCH_KEYS,
    MAX_DATA_BYTES,
    MAX_DIRECTORY_BYTES,
    MAX_ENTRIES,
    MAX_PARAMS,
    MAX_POLICY_BYTES,
    MAX_ZIP_BYTES,
    PARAM_BYTES_SLACK,
    SB3LoadError,
    check_torch_archive,
    open_zip,
    policy_parameters,
    read_entry,
)
from dcmotor_env.actions import ActionMap
from dcmotor_env.files import atomic_write_text, loads_strict, non_finite, sha256_file
from dcmotor_env.params import PRESETS, get_preset, plant_mismatch

if TYPE_CHECKING:
    from agents.gain_table import GainTableController
    from dcmotor_env.controller import Task

ALGOS = ("ppo", "sac", "td3", "a2c", "recurrentppo")
#: the policy each algorithm trains here (RecurrentPPO: an LSTM policy, from sb3-contrib)
POLICY = {
    "ppo": "MlpPolicy",
    "sac": "MlpPolicy",
    "td3": "MlpPolicy",
    "a2c": "MlpPolicy",
    "recurrentppo": "MlpLstmPolicy",
}
SHIPPED = SHIPPED_ROOT
_ENV_ID = "DCMotorPID-v0"
#: controllers an SB3 policy can learn a residual around (``train-sb3 --residual-base``): the action 0 is
#: their gains, and each action coordinate moves its gain by the env's ``action_decades`` either way
RESIDUAL_BASES = ("gain-table",)


#: ``model.json`` keys the loader needs, with their JSON types
_META_TYPES: dict[str, type] = {"algo": str, "env_kwargs": dict, "sha256": str}
#: ``model.json`` fields hashed by the seal: those that decide what the policy does (algorithm, env and
#: plant, residual base, architecture, the zip itself by its sha256, the vector env and hyperparameters
#: it learnt with) and the rest of the recipe that remakes it (seed, envs, steps, hyperparameter file);
#: a field here may be absent (``residual_base``; ``plant`` in the oldest files), and adding it later is
#: refused as editing it is
SEALED = (
    "algo",
    "env_id",
    "env_kwargs",
    "plant",
    "residual_base",
    "policy_kwargs",
    "hyperparameters",
    "vec_env",
    "sha256",
    "seed",
    "n_envs",
    "timesteps",
    "timesteps_requested",
    "conf_file",
)
#: ``model.json`` fields that describe a model without deciding what it does: not hashed
ANNOTATIONS = ("eval", "train_seconds", "package_version", "sb3_version")
#: the seal's own fields (``agents.checkpoint.seal``)
SEAL_FIELDS = ("fields_sha256", "contract_sha256")


def _policy_from_zip(p: Path, meta: dict[str, Any]) -> tuple[Any, ActionMap]:
    """The SB3 policy of zip ``p``, rebuilt from trusted classes and ``weights_only`` tensors, and the
    action map of the env it was trained on. Every size is checked against its limit before it is
    inflated or allocated."""
    import gymnasium as gym
    import torch

    import dcmotor_env  # noqa: F401  (registers DCMotorPID-v0)

    try:
        f = p.open("rb")
    except OSError as e:
        raise SB3LoadError(f"{p}: not an SB3 model zip ({e})") from None
    with f:
        size = os.fstat(f.fileno()).st_size
        with open_zip(
            f,
            size,
            str(p),
            "an SB3 model zip",
            ("MAX_ENTRIES", MAX_ENTRIES),
            ("MAX_DIRECTORY_BYTES", MAX_DIRECTORY_BYTES),
        ) as z:
            blob = read_entry(z, "data", str(p), MAX_DATA_BYTES, "MAX_DATA_BYTES")
            weights = read_entry(z, "policy.pth", str(p), MAX_POLICY_BYTES, "MAX_POLICY_BYTES")
    try:
        data = json.loads(blob)
    except (ValueError, RecursionError) as e:
        raise SB3LoadError(f"{p}: not an SB3 model zip (its data entry: {str(e)[:100]})") from None
    if not isinstance(data, dict):
        raise SB3LoadError(f"{p}: its data entry is not a JSON object")
    check_torch_archive(weights, f"{p}: policy.pth")
    kwargs = data.get("policy_kwargs", {})
    if isinstance(kwargs, dict) and ":serialized:" in kwargs:
        # SB3 pickles policy_kwargs that hold classes (A2C's RMSprop optimizer); inference needs only
        # the architecture keys, which train-sb3 records as JSON in model.json (strict weight loading
        # below refuses any architecture mismatch)
        kwargs = meta.get("policy_kwargs", {})
    if not isinstance(kwargs, dict):
        raise SB3LoadError(f"{p}: policy_kwargs = {kwargs!r}: must be a JSON object")
    try:
        env = gym.make(_ENV_ID, **meta["env_kwargs"])
    except (TypeError, ValueError) as e:
        raise SB3LoadError(f"{p}: model.json env_kwargs {meta['env_kwargs']!r} are invalid ({e})") from None
    action_map: ActionMap = env.unwrapped.config.action_map  # type: ignore[attr-defined]
    try:
        n_obs = int(np.prod(env.observation_space.shape))  # type: ignore[arg-type]
        n_act = int(np.prod(env.action_space.shape))  # type: ignore[arg-type]
        try:
            n = policy_parameters(meta["algo"], kwargs, n_obs, n_act)
        except SB3LoadError as e:
            raise SB3LoadError(f"{p}: {e}") from None
        arch = {k: kwargs[k] for k in ARCH_KEYS if k in kwargs} or "SB3's default architecture"
        if n > MAX_PARAMS:
            raise SB3LoadError(
                f"{p}: policy_kwargs {arch!r:.120} make a policy of {n} parameters; the limit is"
                f" {MAX_PARAMS} (MAX_PARAMS)"
            )
        if 4 * n > PARAM_BYTES_SLACK * len(weights):
            raise SB3LoadError(
                f"{p}: policy_kwargs {arch!r:.120} make a policy of {n} float32 parameters ({4 * n} bytes),"
                f" but policy.pth holds {len(weights)} bytes (it must hold at least 1/{PARAM_BYTES_SLACK}"
                " of that): not the architecture its weights were saved from"
            )
        cls = algo_class(meta["algo"]).policy_aliases[POLICY[meta["algo"]]]
        policy = cls(env.observation_space, env.action_space, lambda _: 0.0, **kwargs)
    except (TypeError, ValueError, AssertionError) as e:  # (SB3 asserts on some malformed net_arch)
        why = " ".join(str(e).split())[:200]
        raise SB3LoadError(
            f"{p}: cannot build its policy from policy_kwargs {kwargs!r:.200} ({why})"
        ) from None
    finally:
        env.close()
    try:
        state = torch.load(io.BytesIO(weights), map_location="cpu", weights_only=True)
        policy.load_state_dict(state)
    except Exception as e:  # weights_only refuses any non-tensor object; shapes must match
        why = " ".join(str(e).split())[:200]  # (one line: torch's messages span several)
        raise SB3LoadError(f"{p}: policy.pth is not a matching set of tensors ({why})") from None
    policy.set_training_mode(False)
    return policy, action_map


_SHA256 = re.compile(r"^[0-9a-f]{64}$")


def residual_problem(name: object, map_kind: object) -> str | None:
    """Why a residual policy around the controller ``name`` with an action map of kind ``map_kind`` cannot
    work, or None: the one rule that training, the vector env and the loader each apply to their input."""
    if name not in RESIDUAL_BASES:
        return f"residual_base = {name!r}: must be one of {RESIDUAL_BASES}"
    if map_kind != "residual":
        return f"residual_base = {name!r}: needs the residual action map (the policy's), not {map_kind!r}"
    return None


def load_base(
    name: str, preset: str, sha256: str | None = None, path: str | None = None
) -> GainTableController:
    """The base controller ``name`` of a residual policy: the gain table at ``path`` (None: the shipped one
    of ``preset``), its action map the default one whatever the env's (so that training and benchmark
    envs with other maps see the same base gains). ``sha256``: refuse any other file than the one the
    policy was trained around."""
    if name not in RESIDUAL_BASES:
        raise ValueError(f"residual_base = {name!r}: must be one of {RESIDUAL_BASES}")
    from agents.gain_table import GainTableController

    base = GainTableController.load(path, preset=preset)
    if sha256 is not None and base.meta.get("sha256") != sha256:
        raise SB3LoadError(
            f"residual base {name!r} ({base.path}): sha256 {str(base.meta.get('sha256'))[:12]}... is not"
            f" the {sha256[:12]}... the policy was trained around; retrain it (train-sb3 --residual-base)"
        )
    return base


def base_task(task: Task | None) -> Task | None:
    """The task a residual policy's base controller is reset with: the env's, on the default action map."""
    return None if task is None else replace(task, action_map=ActionMap())


def residual_gains(
    base: GainTableController, own_map: ActionMap, action: np.ndarray, obs: np.ndarray, info: dict[str, Any]
) -> np.ndarray:
    """Gains of a residual policy's ``action`` (in ``own_map``, a residual map): ``own_map`` centred on the
    gains the ``base`` controller chooses for this observation and info (in the base's own action map,
    ``base_task``). The one definition, used while training (``agents.sb3_vec``) and while acting
    (``SB3Controller``)."""
    return own_map.to_gains(action, center=base.action_map.to_gains(base.act(obs, info)))


def algo_class(algo: str) -> Any:
    import stable_baselines3 as sb3

    if algo not in ALGOS:
        raise ValueError(f"algo = {algo!r}: must be one of {ALGOS}")
    if algo == "recurrentppo":
        from sb3_contrib import RecurrentPPO

        return RecurrentPPO
    return getattr(sb3, algo.upper())


def metadata_path(zip_path: Path) -> Path:
    return zip_path.with_suffix(".json")


def _model_paths(p: Path) -> tuple[Path, Path]:
    """The zip (``p`` or ``p/model.zip``) and its ``model.json``, both present."""
    if p.is_dir():
        p = p / "model.zip"
    meta_p = metadata_path(p)
    if not p.is_file():
        raise SB3LoadError(f"{p}: missing")
    if not meta_p.is_file():
        raise SB3LoadError(f"{p}: no {meta_p.name} beside it; refusing to load an unverified SB3 zip")
    return p, meta_p


def _read_meta(meta_p: Path) -> dict[str, Any]:
    try:
        meta = loads_strict(meta_p.read_text())
    except (OSError, ValueError, UnicodeDecodeError) as e:
        raise SB3LoadError(f"{meta_p}: not valid JSON ({e})") from None
    if not isinstance(meta, dict):
        raise SB3LoadError(f"{meta_p}: must hold a JSON object")
    return meta


def _unknown_fields(meta: dict[str, Any], meta_p: Path) -> None:
    for key in meta:
        if key not in SEALED and key not in ANNOTATIONS and key not in SEAL_FIELDS:
            raise SB3LoadError(
                f"{meta_p}: field {key!r} is not a model.json field (hashed: {', '.join(SEALED)};"
                f" annotations: {', '.join(ANNOTATIONS)}); remove it"
            )


def _check_meta(p: Path, meta_p: Path, meta: dict[str, Any]) -> str:
    """The checks of ``model.json`` and of the zip's sha256: known fields of the right types, the seal
    (every ``SEALED`` field as written by ``train-sb3``), algorithm, env, preset; returns the name of the
    preset the model records."""
    _unknown_fields(meta, meta_p)
    for key, typ in _META_TYPES.items():
        if not isinstance(meta.get(key), typ):
            raise SB3LoadError(f"{meta_p}: {key} = {meta.get(key)!r}: must be a JSON {typ.__name__}")
    if not any(k in meta for k in SEAL_FIELDS):
        raise SB3LoadError(
            f"{meta_p}: not sealed (no fields_sha256 / contract_sha256: written before model.json was"
            f" hashed); if {p.name} is the zip you trained, seal it: python -m agents.sb3 --seal {p}"
        )
    check_seal(meta, SEALED, meta_p, SB3LoadError)
    if meta["algo"] not in ALGOS:
        raise SB3LoadError(f"{meta_p}: algo = {meta['algo']!r}: must be one of {ALGOS}")
    env_id = meta.get("env_id", _ENV_ID)
    if env_id != _ENV_ID:
        raise SB3LoadError(f"{meta_p}: env_id = {env_id!r}: must be {_ENV_ID!r}")
    rec = meta["env_kwargs"].get("preset", "paper")
    if isinstance(rec, dict):  # a plant file's plant (train-sb3 --plant)
        try:
            recorded = get_preset(rec).name
        except (TypeError, ValueError) as e:
            raise SB3LoadError(f"{meta_p}: env_kwargs preset = {rec!r:.60}: {e}") from None
    elif rec in PRESETS:
        recorded = str(rec)
    else:
        raise SB3LoadError(
            f"{meta_p}: env_kwargs preset = {rec!r}: must be one of {sorted(PRESETS)} or a plant"
        )
    _check_zip_digest(p, meta_p, meta)
    return recorded


def _check_zip_digest(p: Path, meta_p: Path, meta: dict[str, Any]) -> None:
    size = p.stat().st_size
    if size > MAX_ZIP_BYTES:
        raise SB3LoadError(f"{p}: {size} bytes; the limit is {MAX_ZIP_BYTES} (MAX_ZIP_BYTES)")
    digest = sha256_file(p)
    if meta.get("sha256") != digest:
        raise SB3LoadError(
            f"{p}: sha256 {digest[:12]}... does not match {meta_p.name}"
            f" ({str(meta.get('sha256'))[:12]}...);"
            " SB3 zips can carry pickled code, so only zips written by `dcmotor train-sb3` are loaded"
        )


def write_metadata(meta_p: str | os.PathLike[str], meta: dict[str, Any]) -> dict[str, Any]:
    """Write ``model.json`` ``meta_p`` sealed (``SEALED`` hashed; a seal in ``meta`` is made anew): strict
    JSON (NaN or infinity is a ValueError), to a temp file then ``os.replace``d. Returns what was written
    (as it reads back)."""
    meta = {k: v for k, v in meta.items() if k not in SEAL_FIELDS}
    for key in meta:
        if key not in SEALED and key not in ANNOTATIONS:
            raise ValueError(
                f"model.json field {key!r}: must be one of SEALED or ANNOTATIONS (agents.sb3), which"
                " decides whether it is hashed"
            )
    bad = non_finite(meta)
    if bad is not None:
        raise ValueError(f"model.json field {bad[0]} = {bad[1]!r}: must be finite (strict JSON)")
    body = json.loads(json.dumps(meta, allow_nan=False))  # hashed as the loader will read it
    body = {**body, **seal(body, SEALED)}
    atomic_write_text(meta_p, json.dumps(body, indent=1, allow_nan=False) + "\n")
    return body


def seal_metadata(path: str | os.PathLike[str]) -> tuple[Path, bool]:
    """Seal the ``model.json`` of the model at ``path`` (a model.zip or its folder) written before
    model.json was hashed: only once the zip matches the sha256 the file records and the whole model
    loads with every check of ``SB3Controller.load``. A sealed file is left as it is when its seal holds,
    and refused when not (sealing again would hide the edit). Returns the model.json path and whether it
    was sealed now."""
    p, meta_p = _model_paths(Path(path))
    meta = _read_meta(meta_p)
    if any(k in meta for k in SEAL_FIELDS):
        SB3Controller._from_meta(p, meta_p, meta)  # the seal first: an edit is refused, never re-sealed
        return meta_p, False
    # the whole load (known fields, the zip's sha256, every check) on the sealed fields, before writing
    SB3Controller._from_meta(p, meta_p, {**meta, **seal(meta, SEALED)})
    write_metadata(meta_p, meta)
    return meta_p, True


class SB3Controller:
    """``act`` = the policy's deterministic action for the env's observation (single or vector env).

    ``model`` is anything with SB3's ``predict``: a loaded policy, or a live model during training.
    ``action_map``: that of the env the policy was trained on (its ``env_kwargs``); in an env with another
    map (the benchmark's default one) its actions are converted through the gains they mean."""

    #: acts on a batch of observations (the harness runs it through the vector env)
    batched = True

    def __init__(
        self,
        model: Any,
        meta: dict[str, Any],
        path: Path | None = None,
        action_map: ActionMap | None = None,
        base: GainTableController | None = None,
    ) -> None:
        self.model = model
        self.meta = meta
        self.path = path
        self.own_map = action_map or ActionMap()
        self.env_map = ActionMap()
        self.base = base  # a residual policy's base controller (``RESIDUAL_BASES``), else None
        self._state: Any = None  # a recurrent policy's LSTM state (None: an episode starts)

    @classmethod
    def load(
        cls, path: str | os.PathLike[str] | None = None, *, algo: str | None = None, preset: str | None = None
    ) -> SB3Controller:
        """``path``: a model.zip (or its folder); None: the shipped model of ``algo``. ``algo``: refuse a
        model whose metadata records another algorithm (None: take the recorded one)."""
        if path is None and algo is None:
            raise ValueError("SB3Controller.load: give a path or the algo of a shipped model")
        p = Path(
            path
            if path is not None
            else shipped_artifact(str(algo), preset) or SHIPPED / str(algo) / "model.zip"
        )
        p, meta_p = _model_paths(p)
        return cls._from_meta(p, meta_p, _read_meta(meta_p), algo=algo, preset=preset, given=path)

    @classmethod
    def _from_meta(
        cls,
        p: Path,
        meta_p: Path,
        meta: dict[str, Any],
        *,
        algo: str | None = None,
        preset: str | None = None,
        given: object = None,
    ) -> SB3Controller:
        """The controller of zip ``p`` with the metadata ``meta`` (read from ``meta_p``): every check of
        ``load``, the seal first. ``given``: the path the caller named (quoted when ``algo`` differs)."""
        recorded = _check_meta(p, meta_p, meta)
        if algo is not None and meta.get("algo") != algo:
            raise SB3LoadError(
                f"{p}: {meta_p.name} records algorithm {meta.get('algo')!r}, but it was loaded as {algo!r};"
                f" use {meta.get('algo')}={given if given is not None else p}"
            )
        if preset is not None and recorded != preset:
            raise SB3LoadError(f"{p}: trained for preset {recorded!r}, not {preset!r}")
        # checked against the preset the model records, whether or not the caller named one (as every loader)
        stale = plant_mismatch(meta.get("plant"), recorded)
        if stale:
            raise SB3LoadError(f"{p}: {stale}")
        policy, action_map = _policy_from_zip(p, meta)
        rb = meta.get("residual_base")
        base = None
        if rb is not None:
            ok = isinstance(rb, dict) and isinstance(rb.get("controller"), str)
            if not ok or not isinstance(rb.get("sha256"), str) or not _SHA256.match(rb["sha256"]):
                raise SB3LoadError(
                    f"{meta_p}: residual_base = {rb!r}:"
                    " must be {'controller': name, 'sha256': 64 hex digits}"
                )
            if not isinstance(rb.get("path"), (str, type(None))):
                raise SB3LoadError(f"{meta_p}: residual_base path = {rb.get('path')!r}: must be a string")
            problem = residual_problem(rb["controller"], action_map.kind)
            if problem:
                raise SB3LoadError(f"{meta_p}: {problem}")
            try:
                base = load_base(rb["controller"], recorded, rb["sha256"], rb.get("path"))
            except (ValueError, SB3LoadError) as e:
                raise SB3LoadError(f"{meta_p}: {e}") from None
        return cls(policy, meta, p, action_map, base)

    def reset(self, seed: int | None = None, task: Any = None) -> None:
        if task is not None:
            self.env_map = task.action_map
        if self.base is not None:
            self.base.reset(seed, base_task(task))
        self._state = None

    def act(self, obs: np.ndarray, info: dict[str, Any]) -> np.ndarray:
        o = np.asarray(obs, dtype=np.float32)
        start = np.full(o.shape[0] if o.ndim == 2 else 1, self._state is None)
        action, self._state = self.model.predict(
            o, state=self._state, episode_start=start, deterministic=True
        )
        a = np.asarray(action, dtype=np.float32)
        if self.base is not None:
            return self.env_map.to_action(residual_gains(self.base, self.own_map, a, obs, info))
        if self.own_map == self.env_map:  # (no round trip: SAC moves 100x on a 1e-7 change of its action)
            return a
        return self.env_map.to_action(self.own_map.to_gains(a))


def main(argv: list[str] | None = None) -> int:
    """``python -m agents.sb3 --seal PATH ...``: seal the model.json of models written before it was
    hashed (``seal_metadata``)."""
    ap = argparse.ArgumentParser(prog="python -m agents.sb3", description=main.__doc__)
    ap.add_argument("--seal", nargs="+", metavar="PATH", required=True, help="model.zip files or folders")
    args = ap.parse_args(argv)
    for path in args.seal:
        try:
            meta_p, now = seal_metadata(path)
            print(f"{'sealed' if now else 'already sealed'} {meta_p}")
            if now:  # nothing recorded what the fields were: sealing trusts them
                print(
                    f"note: {meta_p}'s fields were sealed as they stand (an unsealed file records no"
                    " hash of them): seal only a model.json you trained",
                    file=sys.stderr,
                )
        except SB3LoadError as e:
            print(f"python -m agents.sb3: {e}", file=sys.stderr)
            return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
