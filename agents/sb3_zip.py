"""The size limits of an SB3 model zip, checked before anything in it is inflated or allocated (issue #33):
the zip's directory, the entries ``agents.sb3`` reads (``data``, ``policy.pth``), the torch archive inside
``policy.pth``, and the parameters of the recorded architecture (``policy_parameters``), counted without
building it."""

from __future__ import annotations

import io
import itertools
import struct
import zipfile
import zlib
from typing import Any, BinaryIO


class SB3LoadError(RuntimeError):
    """A zip that is not a verified dcmotor-pid SB3 model."""


# Limits read from the zip's directory before anything is inflated or allocated. The shipped zips: 3.1 MB
# at most, 8 entries, ``data`` 32 KB (256 envs), ``policy.pth`` 1.4 MB (SAC's 256 x 256 nets and their
# targets, 0.35 M parameters, 38 records). Each limit leaves a margin of 40x or more.
#: bytes of the zip file itself (policy, optimizer states, ``data``), checked before it is hashed
MAX_ZIP_BYTES = 256 << 20
#: entries of the zip and bytes of its central directory (SB3 writes 6-8 entries, under 1 KB)
MAX_ENTRIES = 64
MAX_DIRECTORY_BYTES = 64 << 10
#: inflated size of the ``data`` entry (JSON; it grows with the number of envs: 32 KB for 256)
MAX_DATA_BYTES = 4 << 20
#: inflated size of ``policy.pth``, and of the records of the torch archive inside it
MAX_POLICY_BYTES = 64 << 20
#: records of that torch archive (one per tensor, and 6 more) and bytes of its directory and pickle
MAX_TORCH_RECORDS = 4096
MAX_TORCH_DIRECTORY_BYTES = 1 << 20
MAX_TORCH_PICKLE_BYTES = 1 << 20
#: parameters of the recorded architecture (``policy_parameters``): as many float32 as MAX_POLICY_BYTES
MAX_PARAMS = MAX_POLICY_BYTES // 4
#: layers of each network in ``net_arch`` (SB3's defaults have 2)
MAX_NET_LAYERS = 64
#: ``policy.pth`` holds every float32 parameter: an architecture needing more than this many times its
#: bytes is not the one the weights were saved from
PARAM_BYTES_SLACK = 2

# the zip's end of central directory record, and zip64's record and locator (torch.save writes them)
_EOCD = struct.Struct("<4s4H2LH")
_EOCD64 = struct.Struct("<4sQ2H2L4Q")
_LOCATOR = struct.Struct("<4sLQL")
_EOCD_SIG, _EOCD64_SIG, _LOCATOR_SIG = b"PK\x05\x06", b"PK\x06\x06", b"PK\x06\x07"


def _zip_directory(f: BinaryIO, size: int) -> tuple[int, int]:
    """(entries, central directory bytes) of the zip in ``f`` (``size`` bytes) from its end records,
    found where ``zipfile`` looks for them, before ``zipfile`` parses (and allocates) its directory.
    ValueError for an archive that readers could see differently: torch's reader (miniz) finds the
    zip64 record by the locator's offset and ``zipfile`` just before the locator, so they must agree,
    and the directory must end where the end records start (no data prepended, whose offsets
    ``zipfile`` would shift)."""
    tail_len = min(size, _LOCATOR.size + _EOCD64.size + _EOCD.size + 0xFFFF)
    base = size - tail_len
    f.seek(base)
    tail = f.read(tail_len)
    at = len(tail) - _EOCD.size
    if at < 0 or tail[at : at + 4] != _EOCD_SIG or tail[-2:] != b"\0\0":
        at = tail.rfind(_EOCD_SIG)  # the record is followed by a comment
    if at < 0 or len(tail) - at < _EOCD.size or (base > 0 and at < _LOCATOR.size + _EOCD64.size):
        raise ValueError("no end of central directory record")
    _, _, _, _, entries, cd_bytes, cd_offset, _ = _EOCD.unpack_from(tail, at)
    end = base + at
    loc = at - _LOCATOR.size
    if loc >= 0 and tail[loc : loc + 4] == _LOCATOR_SIG:
        _, _, rel, _ = _LOCATOR.unpack_from(tail, loc)
        rec = loc - _EOCD64.size
        if rec < 0 or tail[rec : rec + 4] != _EOCD64_SIG or rel != base + rec:
            raise ValueError("a zip64 end record that zip readers would find in different places")
        *_, entries, cd_bytes, cd_offset = _EOCD64.unpack_from(tail, rec)
        end = base + rec
    if cd_offset + cd_bytes != end:
        raise ValueError("its central directory does not end where its end record starts")
    return entries, cd_bytes


def open_zip(
    f: BinaryIO,
    size: int,
    where: str,
    what: str,
    max_entries: tuple[str, int],
    max_dir: tuple[str, int],
) -> zipfile.ZipFile:
    """``zipfile.ZipFile(f)`` (``what``: "an SB3 model zip", ...) once its end record states at most
    ``max_entries`` entries in at most ``max_dir`` directory bytes (each a limit's name and value)."""
    try:
        entries, cd_bytes = _zip_directory(f, size)
    except ValueError as e:
        raise SB3LoadError(f"{where}: not {what} ({e})") from None
    if entries > max_entries[1]:
        raise SB3LoadError(
            f"{where}: {entries} entries in its directory; the limit is {max_entries[1]} ({max_entries[0]})"
        )
    if cd_bytes > max_dir[1]:
        raise SB3LoadError(
            f"{where}: a central directory of {cd_bytes} bytes; the limit is {max_dir[1]} ({max_dir[0]})"
        )
    f.seek(0)
    try:
        z = zipfile.ZipFile(f)
    except (zipfile.BadZipFile, ValueError, OSError) as e:
        raise SB3LoadError(f"{where}: not {what} ({e})") from None
    if len(z.infolist()) > max_entries[1]:  # (the directory parsed is the end record's)
        raise SB3LoadError(
            f"{where}: {len(z.infolist())} entries; the limit is {max_entries[1]} ({max_entries[0]})"
        )
    return z


def read_entry(z: zipfile.ZipFile, name: str, where: str, limit: int, limit_name: str) -> bytes:
    """Entry ``name`` of ``z``, once its directory size is within ``limit``; never more bytes than that
    are inflated, whatever the entry's stream holds."""
    try:
        info = z.getinfo(name)
    except KeyError:
        raise SB3LoadError(f"{where}: no {name} entry; not an SB3 model zip") from None
    if info.file_size > limit:
        raise SB3LoadError(
            f"{where}: entry {name} inflates to {info.file_size} bytes; the limit is {limit} ({limit_name})"
        )
    try:
        with z.open(info) as f:
            blob = f.read(limit + 1)
    except (zipfile.BadZipFile, zlib.error, NotImplementedError, ValueError, OSError, EOFError) as e:
        raise SB3LoadError(f"{where}: entry {name} is unreadable ({type(e).__name__}: {e})") from None
    if len(blob) > limit:
        raise SB3LoadError(f"{where}: entry {name} inflates past {limit} bytes ({limit_name})")
    return blob


def check_torch_archive(weights: bytes, where: str) -> None:
    """``policy.pth`` is a torch archive whose records ``torch.load`` can read without inflating anything:
    stored (``torch.save`` writes them so; torch would inflate a deflated one whatever its size), within
    ``MAX_TORCH_RECORDS`` and a pickle of at most ``MAX_TORCH_PICKLE_BYTES``."""
    inner = open_zip(
        io.BytesIO(weights),
        len(weights),
        where,
        "a torch archive (torch.save's zip format)",
        ("MAX_TORCH_RECORDS", MAX_TORCH_RECORDS),
        ("MAX_TORCH_DIRECTORY_BYTES", MAX_TORCH_DIRECTORY_BYTES),
    )
    for info in inner.infolist():
        if info.compress_type != zipfile.ZIP_STORED or info.file_size != info.compress_size:
            raise SB3LoadError(
                f"{where}: record {info.filename} is compressed ({info.compress_size} bytes inflating to"
                f" {info.file_size}); torch.save stores its records, and only stored ones are read"
            )
        if info.filename.endswith("/data.pkl") and info.file_size > MAX_TORCH_PICKLE_BYTES:
            raise SB3LoadError(
                f"{where}: record {info.filename} holds {info.file_size} bytes; the limit is"
                f" {MAX_TORCH_PICKLE_BYTES} (MAX_TORCH_PICKLE_BYTES)"
            )


def _layers(value: object, field: str) -> list[int]:
    if not isinstance(value, list) or not all(
        isinstance(x, int) and not isinstance(x, bool) and x >= 1 for x in value
    ):
        raise SB3LoadError(f"policy_kwargs {field} = {value!r:.80}: must be a list of ints >= 1")
    if len(value) > MAX_NET_LAYERS:  # (each layer is a torch module: 100,000 of them take a minute)
        raise SB3LoadError(
            f"policy_kwargs {field}: {len(value)} layers; the limit is {MAX_NET_LAYERS} (MAX_NET_LAYERS)"
        )
    return value


def _count(kwargs: dict[str, Any], key: str, default: int) -> int:
    v = kwargs.get(key, default)
    if isinstance(v, bool) or not isinstance(v, int) or v < 1:
        raise SB3LoadError(f"policy_kwargs {key} = {v!r:.80}: must be an int >= 1")
    return v


def _mlp(sizes: list[int]) -> int:
    """Parameters of the linear layers (weights and biases) between consecutive ``sizes``."""
    return sum(a * b + b for a, b in itertools.pairwise(sizes))


def policy_parameters(algo: str, kwargs: dict[str, Any], n_obs: int, n_act: int) -> int:
    """How many parameters the policy of ``algo`` (``POLICY``) built with ``policy_kwargs`` ``kwargs`` on
    ``n_obs`` observations and ``n_act`` actions has, counted from the architecture without building it:
    ``net_arch`` (a list, or a dict of ``pi`` and ``vf`` / ``qf`` lists; SB3's defaults), ``n_critics`` and
    the target networks of SAC and TD3, ``lstm_hidden_size``, ``n_lstm_layers``, ``shared_lstm`` and
    ``enable_critic_lstm`` of RecurrentPPO, ``use_sde``'s noise matrix. Exact for these (the test builds
    them); SB3LoadError for a value of the wrong type."""
    arch = kwargs.get("net_arch")
    if isinstance(arch, list) and len(arch) == 1 and isinstance(arch[0], dict):
        arch = arch[0]  # SB3 1.x's [dict(pi=..., vf=...)], which SB3 still reads
    critic_key = "qf" if algo in ("sac", "td3") else "vf"
    if algo in ("sac", "td3"):
        default: list[int] = [256, 256] if algo == "sac" else [400, 300]
    else:
        default = [64, 64]
    if arch is None:
        pi, vf = default, default
    elif isinstance(arch, dict):
        pi = _layers(arch.get("pi", []), "net_arch.pi")
        vf = _layers(arch.get(critic_key, []), f"net_arch.{critic_key}")
    else:
        pi = vf = _layers(arch, "net_arch")
    sde = kwargs.get("use_sde", False) is True
    if algo in ("sac", "td3"):
        critics = _count(kwargs, "n_critics", 2) * _mlp([n_obs + n_act, *vf, 1])
        last = pi[-1] if pi else n_obs
        if algo == "td3":
            return 2 * (_mlp([n_obs, *pi, n_act]) + critics)  # the actor and critics, and their targets
        # SAC: mu and log_std heads (gSDE: mu and the noise matrix), critics and their targets
        head = last * n_act + n_act + (last * n_act if sde else last * n_act + n_act)
        return _mlp([n_obs, *pi]) + head + 2 * critics
    features = n_obs
    lstm = 0
    if algo == "recurrentppo":
        h = _count(kwargs, "lstm_hidden_size", 256)
        layers = _count(kwargs, "n_lstm_layers", 1)
        one = sum(4 * h * ((n_obs if i == 0 else h) + h) + 8 * h for i in range(layers))
        if kwargs.get("shared_lstm", False) is True:
            lstm = one
        elif kwargs.get("enable_critic_lstm", True) is True:
            lstm = 2 * one
        else:
            lstm = one + n_obs * h + h  # the critic's linear layer in place of its LSTM
        features = h
    latent_pi = pi[-1] if pi else features
    latent_vf = vf[-1] if vf else features
    log_std = latent_pi * n_act if sde else n_act
    heads = latent_pi * n_act + n_act + latent_vf + 1 + log_std  # action net, value net, log std
    return lstm + _mlp([features, *pi]) + _mlp([features, *vf]) + heads


#: the ``policy_kwargs`` that size the policy (``policy_parameters``), quoted when it is refused
ARCH_KEYS = (
    "net_arch",
    "n_critics",
    "lstm_hidden_size",
    "n_lstm_layers",
    "shared_lstm",
    "enable_critic_lstm",
)
