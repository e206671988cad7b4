"""Command-line flags generated from frozen config dataclasses: one source for each default and its help.

:class:`DataclassArgs` turns the fields of a dataclass into argparse options and the parsed namespace
back into an instance. For each field:

- the flag is ``--`` + ``prefix`` + the field name with ``-`` for ``_`` (``rename`` gives another);
- its default is the field's (or the attribute of ``base``, an instance whose values are the defaults,
  e.g. ``LabelConfig.ga``'s ``LABELLER``); a field without a default is a required flag;
- its help is the field's doc: ``field(metadata={"help": ...})``, else the ``#:`` comment above the field
  in the class's source (``help`` overrides it, for classes whose source is not ours to document), with
  the other flagged fields it names written as their flags (:meth:`DataclassArgs.cli_text`);
- its type follows the annotation: ``int``, ``float``, ``str`` (``X | None`` alike, default None);
  ``bool`` with default False is a ``store_true`` switch, with default True ``--X/--no-X``;
  a ``tuple`` of numbers is one comma-separated value (``128,64``), parsed when the config is built so
  that a bad value is a ``ValueError`` naming the flag (the CLI's one-line error, exit 2);
- ``field(metadata=...)`` may also give ``choices``, ``metavar``, ``nargs`` and ``parse`` (a function of
  the raw value and the flag that returns the field's value).

Nothing is read from a field but its name, annotation, default and metadata; validation stays in the
dataclass's ``__post_init__``.
"""

from __future__ import annotations

import argparse
import dataclasses
import inspect
import re
import sys
import types
import typing
from collections.abc import Callable, Iterable, Mapping
from functools import cache
from typing import Any

#: the namespace attribute of a flag whose value is left to the dataclass's default
_UNSET = None


@cache
def field_docs(cls: type) -> dict[str, str]:
    """The ``#:`` comment above each field of ``cls`` (and of its dataclass bases), joined into one line."""
    docs: dict[str, str] = {}
    for klass in reversed(cls.__mro__):
        if not dataclasses.is_dataclass(klass) or klass is object:
            continue
        try:
            src = inspect.getsource(klass)
        except (OSError, TypeError):
            continue
        pending: list[str] = []
        for line in src.splitlines():
            s = line.strip()
            if s.startswith("#:"):
                pending.append(s[2:].strip())
                continue
            m = re.match(r"^([A-Za-z_]\w*)\s*:", s)
            if m and pending:
                docs[m.group(1)] = " ".join(pending)
            pending = []
    return docs


def field_help(cls: type, name: str) -> str:
    """The help of field ``name``: its ``metadata["help"]``, else its ``#:`` doc (without reST's ``)."""
    f = {f.name: f for f in dataclasses.fields(cls)}[name]
    text = f.metadata.get("help") or field_docs(cls).get(name, "")
    return text.replace("``", "")


def field_default(cls: type, name: str) -> Any:
    """The default of field ``name`` (its factory's value), or ``dataclasses.MISSING``."""
    f = {f.name: f for f in dataclasses.fields(cls)}[name]
    if f.default is not dataclasses.MISSING:
        return f.default
    if f.default_factory is not dataclasses.MISSING:
        return f.default_factory()
    return dataclasses.MISSING


def _unoptional(tp: Any) -> tuple[Any, bool]:
    """``X | None`` -> (X, True); anything else -> (tp, False)."""
    if typing.get_origin(tp) in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        if len(args) == 1 and len(typing.get_args(tp)) == 2:
            return args[0], True
    return tp, False


def _tuple_items(tp: Any) -> tuple[type, int | None] | None:
    """``tuple[int, ...]`` -> (int, None), ``tuple[float, float]`` -> (float, 2); else None."""
    if typing.get_origin(tp) is not tuple:
        return None
    args = typing.get_args(tp)
    if len(args) == 2 and args[1] is Ellipsis:
        return args[0], None
    if args and all(a is args[0] for a in args) and args[0] in (int, float):
        return args[0], len(args)
    return None


def format_value(v: Any) -> str:
    """A default as it is typed on the command line (tuples comma-separated)."""
    if isinstance(v, tuple):
        return ",".join(f"{x:g}" if isinstance(x, float) else str(x) for x in v)
    return str(v)


@dataclasses.dataclass(frozen=True)
class Flag:
    """One generated option: the field it sets, its flag, its namespace attribute, default and help."""

    field: str
    flag: str
    dest: str
    default: Any
    help: str
    required: bool
    parse: Callable[[Any, str], Any] | None  # raw value, flag -> field value (None: argparse's own)


class DataclassArgs:
    """The flags of dataclass ``cls``'s fields (``only`` those, in that order, or all but ``exclude``).

    ``prefix``: put before every flag name (``"closed-loop-"``); ``rename``: field -> flag name (without
    ``--``); ``help``: field -> help, overriding the field's doc; ``required``: fields whose flag is
    required although they have a default; ``base``: an instance whose values are the defaults (the
    config is then ``dataclasses.replace(base, ...)``); ``metadata``: field -> entries that extend the
    field's own metadata (``choices``, ``metavar``, ``nargs``, ``parse``, ``hint``: the rule's example in
    a tuple's error), for classes whose source is not ours to annotate."""

    def __init__(
        self,
        cls: type,
        *,
        only: Iterable[str] | None = None,
        exclude: Iterable[str] = (),
        prefix: str = "",
        rename: Mapping[str, str] | None = None,
        help: Mapping[str, str] | None = None,  # argparse's word
        required: Iterable[str] = (),
        base: Any = None,
        metadata: Mapping[str, Mapping[str, Any]] | None = None,
    ) -> None:
        if not dataclasses.is_dataclass(cls):
            raise TypeError(f"{cls!r} is not a dataclass")
        self.cls: Any = cls
        self.base = base
        names = [f.name for f in dataclasses.fields(cls)]
        chosen = list(only) if only is not None else [n for n in names if n not in set(exclude)]
        unknown = [n for n in [*chosen, *(rename or {}), *(help or {}), *required] if n not in names]
        if unknown:
            raise ValueError(f"{cls.__name__}: no field {unknown[0]!r}")
        self._prefix = prefix
        self._rename = dict(rename or {})
        self._help = dict(help or {})
        self._required = set(required)
        self._names = chosen
        self._meta = {
            f.name: {**f.metadata, **(metadata or {}).get(f.name, {})} for f in dataclasses.fields(cls)
        }

    def flag_of(self, name: str) -> str:
        """The flag of field ``name``."""
        return "--" + self._rename.get(name, self._prefix + name.replace("_", "-"))

    def cli_text(self, doc: str, default: Any) -> str:
        """A field's doc as its flag's help: the other fields it names by identifier (``extra_data``: a
        name with an underscore, not a word) as their flags, and a leading "(None: X)" of a field whose
        default is None as "(default: X)" (None is a flag not given)."""
        for other in self._names:
            if "_" in other:
                doc = re.sub(rf"(?<![\w-]){re.escape(other)}(?![\w-])", self.flag_of(other), doc)
        if default is None:
            doc = doc.replace("(None: ", "(default: ")
        return doc

    def default(self, name: str) -> Any:
        """The default of field ``name``: ``base``'s value, else the field's."""
        if self.base is not None:
            return getattr(self.base, name)
        return field_default(self.cls, name)

    @property
    def flags(self) -> list[Flag]:
        hints = typing.get_type_hints(self.cls, vars(sys.modules[self.cls.__module__]))
        meta = self._meta
        out = []
        for name in self._names:
            flag = self.flag_of(name)
            default = self.default(name)
            tp, _ = _unoptional(hints[name])
            parse = meta[name].get("parse")
            items = _tuple_items(tp)
            if parse is None and items is not None:
                parse = _tuple_parser(*items, example=default, hint=meta[name].get("hint"))
            text = self._help.get(name) or self.cli_text(field_help(self.cls, name), default)
            out.append(
                Flag(
                    field=name,
                    flag=flag,
                    dest=flag[2:].replace("-", "_"),
                    default=default,
                    help=text,
                    required=default is dataclasses.MISSING or name in self._required,
                    parse=parse,
                )
            )
        return out

    def add(self, parser: argparse.ArgumentParser | Any) -> None:
        """Add the flags to ``parser`` (or an argument group)."""
        hints = typing.get_type_hints(self.cls, vars(sys.modules[self.cls.__module__]))
        meta = self._meta
        for fl in self.flags:
            tp, _ = _unoptional(hints[fl.field])
            m = meta[fl.field]
            text = fl.help.replace("%", "%%")
            kw: dict[str, Any] = {"dest": fl.dest}
            if fl.required:
                kw["required"] = True
            if tp is bool and not fl.required:
                kw["action"] = argparse.BooleanOptionalAction if fl.default else "store_true"
                kw["default"] = fl.default
            elif fl.parse is not None:
                # parsed when the config is built; None (not given) leaves the field's default
                kw["default"] = _UNSET
                if not fl.required and fl.default not in (None, (), dataclasses.MISSING):
                    text += f" (default: {format_value(fl.default)})"
            else:
                if tp in (int, float, str):
                    kw["type"] = tp
                if not fl.required:
                    kw["default"] = fl.default
            for key in ("choices", "metavar", "nargs"):
                if key in m:
                    kw[key] = list(m[key]) if key == "choices" else m[key]
            kw["help"] = text
            parser.add_argument(fl.flag, **kw)

    def values(self, ns: argparse.Namespace) -> dict[str, Any]:
        """Field -> value of every flag given or defaulted in ``ns``; a value to parse that was not given
        is left out (the field keeps its default). A bad value is a ValueError naming the flag."""
        out: dict[str, Any] = {}
        for fl in self.flags:
            raw = getattr(ns, fl.dest)
            if fl.parse is not None:
                if raw is _UNSET:
                    continue
                out[fl.field] = fl.parse(raw, fl.flag)
            else:
                out[fl.field] = raw
        return out

    def build(self, ns: argparse.Namespace, **extra: Any) -> Any:
        """The config of ``ns``'s flags (and ``extra`` fields): ``replace(base, ...)`` or ``cls(...)``."""
        kw = {**self.values(ns), **extra}
        if self.base is not None:
            return dataclasses.replace(self.base, **kw)
        return self.cls(**kw)


def _tuple_parser(
    item: type, n: int | None, *, example: Any, hint: str | None
) -> Callable[[Any, str], tuple[Any, ...]]:
    """A comma-separated value -> tuple of ``item`` (the dataclass checks how many)."""
    if item is int:
        ex = f", e.g. {format_value(example)}" if isinstance(example, tuple) and example else ""
        rule = f"must be comma-separated integers{ex}"
    else:
        count = {2: "two"}.get(n, str(n)) if n else "some"
        rule = f"must be {count} comma-separated numbers" + (f" ({hint})" if hint else "")

    def parse(raw: Any, flag: str) -> tuple[Any, ...]:
        try:
            return tuple(item(x) for x in str(raw).split(","))
        except ValueError:
            raise ValueError(f"{flag} {raw!r}: {rule}") from None

    return parse


def signature_default(fn: Callable[..., Any], name: str) -> Any:
    """The default of parameter ``name`` of ``fn``: a run option's one source (``train``'s ``progress``)."""
    d = inspect.signature(fn).parameters[name].default
    if d is inspect.Parameter.empty:
        raise ValueError(f"{fn.__qualname__}: parameter {name!r} has no default")
    return d


__all__ = ["DataclassArgs", "Flag", "field_default", "field_docs", "field_help", "signature_default"]
