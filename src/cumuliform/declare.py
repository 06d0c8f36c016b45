"""Declared parameter tables: one frozen dataclass per table, whose fields say what they mean and what they allow.

A table is declared once::

    @dataclass(frozen=True)
    class MappingParams(Declared, table="mapping"):
        \"\"\"Every constant of equations (10)-(16).\"\"\"      # first paragraph: the table's text in the docs

        max_level: int = key(4, "The deepest recursion level Lmax.", low=1, high=16)
        selection_ratio: tuple[float, ...] = key((0.3,), "M[L] of eq. (13), level 1 first.", low=0, high=1,
                                                 min_items=1, noun="ratios")

        @rule("selection_ratio", "M[1] > 0: without level-1 copies a scene has no clouds.")
        def _level_one(self) -> str | None:
            return None if self.selection_ratio[0] > 0 else "M[1] > 0 (no level-1 copies, no clouds)"

Everything else comes from that declaration:

* the check, run by ``__post_init__`` on every construction (in code, from a scene file, by
  ``dataclasses.replace``): each key's type (from its annotation: ``int``, ``float``, ``str``, ``bool``, a
  ``Literal`` of choices, ``tuple[int, ...]`` / ``tuple[float, ...]`` arrays, the ``tuple[int, int]`` pair, any of
  them ``| None``), range and array length; then, if every key is fine, the rules in declaration order. Values come
  out normalised (``operator.index`` ints as ``int``, finite reals as ``float``, arrays as tuples), so a table made
  from a file equals one made in code;
* the error: a ``ParameterError`` (a ``ValueError``) carrying table, key, value and the allowed values, whose text
  is generated from the same constraints (``"an integer in [1, 16]"``), with every other bad key of the table in
  ``others``;
* what the scene package reads (``keys_of``, ``rules_of``, ``tables_of``, ``table_doc``): the description and unit
  of each key, written once, for docs/scenes.md and the comments of a written scene file; the allowed values and the
  rules for the docs' list of limits; the file-only details (``parse``/``format`` of a key written differently in
  TOML, ``inherit`` for a key whose file default is another table's key); and the types from which
  ``cumuliform.scene.reading`` generates the pydantic models of a file's shape.

Why plain frozen dataclasses with metadata, not pydantic dataclasses: the stage modules (atmosphere, mapping,
render, primitive) stay free of pydantic and of the scene, so imports flow one way and a Dask worker unpickling a
table pays nothing; the check must accept what the rest of the code passes (numpy scalars, ints for floats) with the
project's wording and one structured error, which pydantic's strict mode refuses and its lax mode coerces
(``"3"`` -> 3); and ``dataclasses.replace``, equality and pickling stay those of a plain dataclass. Pydantic keeps
the job it does best, the shape of a file (unknown keys, TOML types, every problem at once), in models generated
from these declarations.

Adding a table: one ``Declared`` dataclass, and one ``table(...)`` field on ``cumuliform.scene.Scene``.
"""

from __future__ import annotations

import dataclasses
import functools
import inspect
import math
import types
import typing
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, ClassVar, Literal

import numpy as np

from cumuliform.validation import ParameterError, as_float, as_index

__all__ = ["Declared", "Key", "Rule", "key", "keys_of", "rule", "rules_of", "table", "table_doc", "tables_of"]

_KEY = "cumuliform.declare.key"
_TABLE = "cumuliform.declare.table"

Kind = Literal["int", "float", "str", "bool", "choice", "ints", "floats", "choices", "pair"]
_ITEM_KIND: dict[str, str] = {"ints": "int", "floats": "float", "choices": "choice", "pair": "int"}
_TYPE_TEXT = {"int": "an integer", "float": "a number", "str": "a string", "bool": "true or false",
              "choice": "a string", "ints": "an array of integers", "floats": "an array of numbers",
              "choices": "an array of strings",
              "pair": "two integers"}


def _number(value: float) -> str:
    """A bound as people write it: 16384, 0.001, 2.8e-05."""
    if isinstance(value, int):
        return str(value)
    short = f"{value:g}"
    return short if float(short) == value else repr(value)


@dataclass(frozen=True)
class Key:
    """One key of a table: its meaning and unit, what it allows, and how a scene file writes it."""

    name: str
    kind: Kind
    default: Any
    doc: str
    unit: str = ""
    low: float | None = None
    high: float | None = None
    low_open: bool = False
    high_open: bool = False
    choices: tuple[Any, ...] = ()
    nullable: bool = False
    min_items: int = 0
    noun: str | None = None
    nonempty: bool = False
    default_doc: str | None = None
    """How the docs state the default, where the value alone would mislead (e.g. "the [scene] seed")."""
    toml_type: str | None = None
    """How the docs name the TOML type, where the kind alone would mislead."""
    inherit: str | None = None
    """In a scene file, a key left out takes the [scene] key of this name (the dataclass default is for code)."""
    parse: Callable[[Any], Any] | None = None
    """Turns the file's value into the dataclass's; raises ValueError("expected ...") for a bad one."""
    format: Callable[[Any], Any] | None = None
    """Turns the dataclass's value into the file's (the inverse of ``parse``)."""

    @property
    def item_kind(self) -> str:
        return _ITEM_KIND.get(self.kind, self.kind)

    def type_text(self, item: bool = False) -> str:
        """The TOML type in words, for a value of the wrong type: "an integer", "an array of numbers"."""
        return _TYPE_TEXT[self.item_kind if item else self.kind]

    def range_text(self) -> str:
        low, high = self.low, self.high
        if low is not None and high is not None:
            return f"in {'(' if self.low_open else '['}{_number(low)}, {_number(high)}{')' if self.high_open else ']'}"
        if low is not None:
            return f"{'>' if self.low_open else '>='} {_number(low)}"
        if high is not None:
            return f"{'<' if self.high_open else '<='} {_number(high)}"
        return ""

    def allowed(self) -> str:
        """What the key allows, in words: "an integer in [1, 16]", "one or more ratios in [0, 1]"."""
        if self.kind == "choice":
            quoted = [f'"{c}"' for c in self.choices]
            return quoted[0] if len(quoted) == 1 else ", ".join(quoted[:-1]) + " or " + quoted[-1]
        if self.kind == "bool":
            return "true or false"
        if self.kind == "str":
            return "a non-empty string" if self.nonempty else "a string"
        unit = self.unit if self.range_text() and self.noun is None else ""  # a noun names its own unit
        bounds = " ".join(part for part in (self.range_text(), unit) if part)
        if self.kind == "pair":
            noun = f"(nx, ny) with sides {bounds}" if bounds else "(nx, ny), two integers"
            return noun
        if self.kind == "choices":
            count = "one or more" if self.min_items == 1 else "an array"
            return f"{count} of " + ", ".join(f'"{c}"' for c in self.choices)
        if self.kind in ("ints", "floats"):
            noun = self.noun or ("integers" if self.kind == "ints" else "numbers")
            count = "one or more" if self.min_items == 1 else (
                f"at least {self.min_items}" if self.min_items else "an array of")
            return f"{count} {noun} {bounds}".rstrip()
        noun = self.noun or _TYPE_TEXT[self.kind]
        return f"{noun} {bounds}".rstrip()

    def _scalar(self, value: Any) -> Any:
        """The value as the item kind wants it, or None if it is not of that kind (or not in range)."""
        kind = self.item_kind
        if kind == "int":
            number: Any = as_index(value)
        elif kind == "float":
            number = as_float(value)
            if number is not None and not math.isfinite(number):
                number = None
        elif kind == "bool":
            return bool(value) if isinstance(value, (bool, np.bool_)) else None
        elif kind == "str":
            return value if isinstance(value, str) and (not self.nonempty or value.strip()) else None
        else:  # choice
            return value if isinstance(value, str) and value in self.choices else None
        if number is None:
            return None
        low_ok = self.low is None or (number > self.low if self.low_open else number >= self.low)
        high_ok = self.high is None or (number < self.high if self.high_open else number <= self.high)
        return number if low_ok and high_ok else None

    def check(self, value: Any) -> tuple[Any, str | None]:
        """(the normalised value, None), or (value, what is allowed) when the value is bad."""
        if value is None:
            return (None, None) if self.nullable else (value, self.allowed())
        if self.kind in ("ints", "floats", "choices", "pair"):
            if isinstance(value, (str, bytes)) or not isinstance(value, (tuple, list)):
                return value, self.allowed()
            items = tuple(self._scalar(item) for item in value)
            size_ok = len(items) == 2 if self.kind == "pair" else len(items) >= self.min_items
            if not size_ok or any(item is None for item in items):
                return value, self.allowed()
            return items, None
        normal = self._scalar(value)
        return (value, self.allowed()) if normal is None else (normal, None)

    def file_value(self, value: Any) -> Any:
        """The value as a scene file holds it (None: the key is left out)."""
        if value is None:
            return None
        if self.format is not None:
            return self.format(value)
        return list(value) if isinstance(value, tuple) else value


@dataclass(frozen=True)
class Rule:
    """A check across keys: ``check(table)`` returns None, or what the key (of ``table``, default: its own) allows."""

    key: str
    doc: str
    table: str | None
    check: Callable[[Any], str | None]


def key(default: Any, doc: str, *, unit: str = "", low: float | None = None, high: float | None = None,
        low_open: bool = False, high_open: bool = False, min_items: int = 0, noun: str | None = None,
        nonempty: bool = False, default_doc: str | None = None, toml_type: str | None = None,
        inherit: str | None = None, parse: Callable[[Any], Any] | None = None,
        format: Callable[[Any], Any] | None = None) -> Any:
    """A declared key: a dataclass field with ``default`` and the key's metadata (see ``Key``)."""
    spec = dict(doc=" ".join(doc.split()), unit=unit, low=low, high=high, low_open=low_open, high_open=high_open,
                min_items=min_items, noun=noun, nonempty=nonempty, default_doc=default_doc, toml_type=toml_type,
                inherit=inherit, parse=parse, format=format)
    return dataclasses.field(default=default, metadata={_KEY: spec})


def table(cls: type) -> Any:
    """A field holding another declared table (of a scene), its defaults by default."""
    return dataclasses.field(default_factory=cls, metadata={_TABLE: True})


def rule(key_name: str, doc: str, *, table: str | None = None) -> Callable[[Callable[[Any], str | None]], Any]:
    """Mark a method as a rule about ``key_name`` (of the sub-table ``table``, default: the class's own table).

    The method returns None when the rule holds, else what is allowed, which becomes the ParameterError's
    ``expected``. ``doc`` states the rule for docs/scenes.md.
    """
    def mark(method: Callable[[Any], str | None]) -> Any:
        method.__rule__ = Rule(key_name, " ".join(doc.split()), table, method)  # type: ignore[attr-defined]
        return method
    return mark


class Declared:
    """Base of declared tables: ``class X(Declared, table="name")`` and dataclass fields made by ``key``."""

    TABLE: ClassVar[str] = ""
    RULES: ClassVar[tuple[Rule, ...]] = ()

    def __init_subclass__(cls, table: str = "", **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        if table:
            cls.TABLE = table
        own = tuple(value.__rule__ for value in vars(cls).values() if callable(value) and hasattr(value, "__rule__"))
        cls.RULES = cls.RULES + own

    def __post_init__(self) -> None:
        validate(self)


def _kind(hint: Any) -> tuple[Kind, bool, tuple[Any, ...]]:
    """(kind, nullable, choices) of a key's annotation."""
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin in (typing.Union, types.UnionType) and type(None) in args:
        inner = [arg for arg in args if arg is not type(None)]
        kind, _, choices = _kind(inner[0])
        return kind, True, choices
    if origin is Literal:
        return "choice", False, args
    if origin is tuple:
        if args == (int, int):
            return "pair", False, ()
        if len(args) == 2 and args[1] is Ellipsis and args[0] in (int, float):
            return ("ints" if args[0] is int else "floats"), False, ()
        if len(args) == 2 and args[1] is Ellipsis and typing.get_origin(args[0]) is Literal:
            return "choices", False, typing.get_args(args[0])
    if hint in (int, float, str, bool):
        return hint.__name__, False, ()
    raise TypeError(f"a declared key cannot have the type {hint!r}: teach cumuliform.declare about it")


@functools.cache
def keys_of(cls: type) -> dict[str, Key]:
    """The declared keys of a table class, in declaration order."""
    hints = typing.get_type_hints(cls)
    keys = {}
    for f in dataclasses.fields(cls):
        spec = f.metadata.get(_KEY)
        if spec is not None:
            kind, nullable, choices = _kind(hints[f.name])
            keys[f.name] = Key(name=f.name, kind=kind, default=f.default, nullable=nullable, choices=choices, **spec)
    return keys


@functools.cache
def tables_of(cls: type) -> dict[str, type]:
    """The fields of ``cls`` that hold other declared tables: name -> table class."""
    hints = typing.get_type_hints(cls)
    return {f.name: hints[f.name] for f in dataclasses.fields(cls) if f.metadata.get(_TABLE)}


def rules_of(cls: type) -> tuple[Rule, ...]:
    return getattr(cls, "RULES", ())


def table_doc(cls: type) -> str:
    """The first paragraph of a table class's docstring, on one line."""
    return " ".join(inspect.cleandoc(cls.__doc__ or "").split("\n\n")[0].split())


def validate(obj: Any) -> None:
    """Check and normalise every key of a declared table, then its rules; raise the first ParameterError."""
    cls = type(obj)
    problems = []
    for name, k in keys_of(cls).items():
        value = getattr(obj, name)
        normal, expected = k.check(value)
        if expected is not None:
            problems.append(ParameterError(cls.TABLE, name, value, expected))
        elif normal is not value:
            object.__setattr__(obj, name, normal)
    for name, kind in tables_of(cls).items():
        value = getattr(obj, name)
        if not isinstance(value, kind):
            problems.append(ParameterError(cls.TABLE, name, value, f"a {kind.__name__}"))
    if problems:
        first = problems[0]
        raise ParameterError(first.table, first.key, first.value, first.expected, others=tuple(problems[1:]))
    for r in rules_of(cls):
        expected = r.check(obj)
        if expected is not None:
            holder = getattr(obj, r.table) if r.table else obj
            raise ParameterError(r.table or cls.TABLE, r.key, getattr(holder, r.key), expected)
