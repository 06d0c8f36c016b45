"""Reading scene files and presets: TOML text -> a checked ``Scene``; every problem one ``SceneError`` line.

How a file becomes a Scene:

1. ``tomllib`` parses the text (a TOML error names line and column).
2. Pydantic models generated from the declarations check the file's shape in one pass: unknown tables and keys
   (with a suggestion for typos), TOML types (strict: no str -> int, ints accepted where numbers are expected, no
   inf or nan), a lone number where an array is expected, text forms such as ``resolution = "300x125"``; every
   problem is counted.
3. The tables are built from the keys the file gives, the declarations' defaults filling in the rest (``[map] seed``
   and ``[mapping] seed`` take the ``[scene] seed``). Each construction checks its keys and rules, and ``Scene``
   checks the rules across tables. Problems arrive as ``ParameterError``s carrying table, key, value and what is
   allowed; no message is parsed.
4. The picture of an image map is read the way the run will read it.
"""

from __future__ import annotations

import difflib
import functools
import importlib.resources
import math
import os
import re
import tomllib
from pathlib import Path
from typing import Annotated, Any

from pydantic import BaseModel, BeforeValidator, ConfigDict, Field, PlainValidator, ValidationError, create_model

from cumuliform import noise
from cumuliform.declare import Key, keys_of, table_doc
from cumuliform.scene._toml import short, toml_key, toml_value
from cumuliform.scene.schema import TABLES, Scene, table_classes
from cumuliform.validation import ParameterError

__all__ = ["SceneError", "list_presets", "load_scene", "parse_scene", "preset_names", "preset_path", "preset_text"]


class SceneError(ValueError):
    """A problem with a scene file, in one line: ``FILE: [TABLE] KEY = VALUE: expected ...``.

    ``table``, ``key``, ``value`` (as the file wrote it, None if not given) and ``expected`` say it as data where
    the problem is one key's.
    """

    def __init__(self, file: str, problem: str, *, table: str | None = None, key: str | None = None,
                 value: Any = None, expected: str | None = None) -> None:
        self.file = file
        self.table = table
        self.key = key
        self.value = value
        self.expected = expected
        self.problem = " ".join(str(problem).split())
        super().__init__(f"{file}: {self.problem}")

    def __reduce__(self) -> tuple:  # pickles whole (e.g. back from a Dask worker)
        return _rebuild_scene_error, (self.file, self.problem, self.table, self.key, self.value, self.expected)


def _rebuild_scene_error(file: str, problem: str, table: str | None, key: str | None, value: Any,
                         expected: str | None) -> SceneError:
    return SceneError(file, problem, table=table, key=key, value=value, expected=expected)


# --- the file's shape: pydantic models generated from the declarations -----------------------------------------


class _Shape(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True, allow_inf_nan=False, frozen=True)


def _one_or_many(value: Any) -> Any:
    """A single value where an array is expected means a one-item array: ``selection_ratio = 0.3``,
    ``species = "mediocris"``."""
    if isinstance(value, (int, float, str)) and not isinstance(value, bool):
        return [value]
    return value


_PYTHON_TYPES: dict[str, type] = {"int": int, "float": float, "str": str, "bool": bool, "choice": str}


def _file_type(k: Key) -> Any:
    if k.parse is not None:
        return Annotated[Any, PlainValidator(k.parse)]
    if k.kind in ("ints", "floats", "choices", "pair"):
        return Annotated[list[_PYTHON_TYPES[k.item_kind]], BeforeValidator(_one_or_many)]  # type: ignore[misc]
    return _PYTHON_TYPES[k.kind]


@functools.cache
def _table_model(cls: type) -> type[_Shape]:
    fields: dict[str, Any] = {name: (_file_type(k), Field(default=None, description=k.doc))
                              for name, k in keys_of(cls).items()}
    model = create_model(f"{cls.__name__}Table", __base__=_Shape, **fields)
    model.__doc__ = table_doc(cls)
    return model


@functools.cache
def _file_model() -> type[_Shape]:
    tables: dict[str, Any] = {name: (_table_model(cls), None) for name, cls in table_classes().items()}
    return create_model("SceneFile", __base__=_Shape, **tables)


# --- errors --------------------------------------------------------------------------------------------------


def _suggest(word: str, choices: list[str]) -> str | None:
    def norm(text: str) -> str:
        return text.lower().replace("_", "").replace("-", "")

    for choice in choices:
        if norm(choice) == norm(word):
            return choice
    by_lower = {choice.lower(): choice for choice in choices}
    close = difflib.get_close_matches(word.lower(), list(by_lower), n=1, cutoff=0.6)
    return by_lower[close[0]] if close else None


def _keys(table: str) -> dict[str, Key]:
    return keys_of(table_classes()[table])


def _unknown_key(file: str, table: str, key: str) -> SceneError:
    allowed = list(_keys(table))
    suggestion = _suggest(key, allowed)
    if suggestion is not None:
        hint = f"did you mean {suggestion!r}?"
    else:
        others = [name for name in TABLES if name != table]
        elsewhere = [(name, key) for name in others if key in _keys(name)]
        elsewhere += [(name, close) for name in others if (close := _suggest(key, list(_keys(name)))) is not None]
        hint = (f"did you mean [{elsewhere[0][0]}] {elsewhere[0][1]}?" if elsewhere
                else f"keys of [{table}]: {', '.join(allowed)}")
    return SceneError(file, f"[{table}] unknown key {key!r} ({hint})", table=table, key=key)


def _unknown_table(file: str, name: str, value: Any) -> SceneError:
    if not isinstance(value, dict):
        tables = [table for table in TABLES if name in _keys(table)]
        hint = f"did you mean [{tables[0]}] {name}?" if tables else "keys belong in a table such as [scene]"
        return SceneError(file, f"unknown top-level key {name!r} ({hint})", key=name, value=value)
    suggestion = _suggest(name, list(TABLES))
    hint = f"did you mean [{suggestion}]?" if suggestion else "tables: " + ", ".join(f"[{t}]" for t in TABLES)
    return SceneError(file, f"unknown table [{name}] ({hint})", table=name)


def _and_more(error: SceneError, more: int) -> SceneError:
    if not more:
        return error
    return SceneError(error.file, f"{error.problem} (and {more} more problem{'s' if more > 1 else ''})",
                      table=error.table, key=error.key, value=error.value, expected=error.expected)


def _shape_error(file: str, data: dict[str, Any], exc: ValidationError) -> SceneError:
    """The first problem pydantic found in the file's shape, from its structured error (type, location, input)."""
    errors = exc.errors()
    first = errors[0]
    loc, kind = first["loc"], first["type"]
    table = str(loc[0])
    if len(loc) == 1:
        if kind == "extra_forbidden":
            error = _unknown_table(file, table, data.get(table))
        else:
            error = SceneError(file, f"{toml_key(table)} = {short(toml_value(data.get(table)))}: expected a table "
                                     f"[{table}]", table=table, value=data.get(table))
    else:
        name = str(loc[1])
        if kind == "extra_forbidden":
            error = _unknown_key(file, table, name)
        else:
            k = _keys(table)[name]
            raw = data[table][name]
            item = len(loc) > 2 and isinstance(loc[2], int)
            if kind == "finite_number":
                expected = "a finite number"
            elif kind == "value_error":
                expected = str(first["ctx"]["error"]).removeprefix("expected ")
            elif k.kind == "choice":
                expected = k.allowed()
            else:
                expected = k.type_text(item=item)
            where = f"item {int(loc[2]) + 1}: " if item else ""
            error = SceneError(file, f"[{table}] {name} = {short(toml_value(raw))}: {where}expected {expected}",
                               table=table, key=name, value=raw, expected=expected)
    return _and_more(error, len(errors) - 1)


def _parameter_error(file: str, data: dict[str, Any], error: ParameterError, more: int = 0) -> SceneError:
    """A table's ParameterError as ``FILE: [TABLE] KEY = VALUE: expected ...``, the value as the file wrote it."""
    raw_table = data.get(error.table)
    given = raw_table if isinstance(raw_table, dict) else {}
    if error.key in given:
        value = given[error.key]
        shown = f"{error.key} = {short(toml_value(value))}"
    elif error.value is None:
        value, shown = None, f"{error.key} (not set)"
    else:
        k = _keys(error.table).get(error.key) if error.table in TABLES else None
        value = k.file_value(error.value) if k is not None else error.value
        shown = f"{error.key} = {short(toml_value(value))}"
    problem = f"[{error.table}] {shown}: expected {error.expected}"
    return _and_more(SceneError(file, problem, table=error.table, key=error.key, value=value,
                                expected=error.expected), more)


# --- reading -------------------------------------------------------------------------------------------------


# tomllib's errors carry their position only in the message before Python 3.14 (which adds lineno and colno).
_TOML_POSITION = re.compile(r"^(?P<what>.*?)\s*\(at line (?P<line>\d+), column (?P<column>\d+)\)$")


def _parse_toml(file: str, text: str) -> dict[str, Any]:
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        message = str(exc)
        match = _TOML_POSITION.match(message)
        if match:
            what = match["what"][:1].lower() + match["what"][1:]
            raise SceneError(file, f"line {match['line']}: invalid TOML ({what} at column {match['column']})") \
                from None
        what = message[:1].lower() + message[1:]
        raise SceneError(file, f"invalid TOML ({what})") from None


def _given(table: BaseModel | None) -> dict[str, Any]:
    """The keys a table of the file gives, as checked by its shape model."""
    if table is None:
        return {}
    return {name: getattr(table, name) for name in table.model_fields_set}


def _check_picture(file: str, scene: Scene) -> None:
    """Read an image map's picture as the run will, so that a missing, unreadable or flat one fails now."""
    path = scene.image_path()
    if path is None:
        return
    shown = f"[map] image = {toml_value(scene.map.image)}"
    if not path.is_file():
        raise SceneError(file, f"{shown}: no such picture (looked for {path})", table="map", key="image",
                         value=scene.map.image)
    try:
        noise.map_from_image(path, scene.map.shape)
    except ValueError as exc:
        raise SceneError(file, f"{shown}: {exc}", table="map", key="image", value=scene.map.image) from None


def parse_scene(text: str, *, file: str = "<scene>", name: str = "scene", source: str | os.PathLike[str] | None = None
                ) -> Scene:
    """Build a Scene from the text of a scene file; ``file`` names it in errors, ``name`` is the default name,
    ``source`` is the file it came from (relative image paths start at its folder; None: the working directory)."""
    data = _parse_toml(file, text)
    try:
        shape = _file_model().model_validate(data)
    except ValidationError as exc:
        raise _shape_error(file, data, exc) from None

    classes = table_classes()
    problems: list[ParameterError] = []
    scene_values = {"name": name, **_given(getattr(shape, Scene.TABLE))}
    for key_name, value in scene_values.items():
        expected = keys_of(Scene)[key_name].check(value)[1]
        if expected is not None:
            problems.append(ParameterError(Scene.TABLE, key_name, value, expected))
    bad = {error.key for error in problems}
    inherited = {name: value for name, value in scene_values.items() if name not in bad}
    tables: dict[str, Any] = {}
    for table, cls in classes.items():
        if cls is Scene:
            continue
        values = _given(getattr(shape, table))
        for k in keys_of(cls).values():
            if k.inherit is not None and k.name not in values:
                values[k.name] = inherited.get(k.inherit, keys_of(Scene)[k.inherit].default)
        try:
            tables[table] = cls(**values)
        except ParameterError as error:
            problems += [error, *error.others]
    if problems:
        raise _parameter_error(file, data, problems[0], len(problems) - 1)
    try:
        scene = Scene(**scene_values, **tables, source=None if source is None else Path(source))
    except ParameterError as error:
        raise _parameter_error(file, data, error) from None
    _check_picture(file, scene)
    return scene


def _read_text(path: Path, file: str) -> str:
    if path.is_dir():
        raise SceneError(file, "is a directory, expected a scene file (.toml)")
    try:
        raw = path.read_bytes()
    except FileNotFoundError:
        raise SceneError(file, "no such scene file") from None
    except OSError as exc:
        raise SceneError(file, f"cannot read ({exc.strerror or exc})") from None
    try:
        return raw.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        raise SceneError(file, f"not UTF-8 text (byte 0x{raw[exc.start]:02x} at offset {exc.start}); "
                               "scene files are TOML, which is UTF-8") from None


# --- presets -------------------------------------------------------------------------------------------------


def _presets_dir() -> Any:
    return importlib.resources.files("cumuliform") / "presets"


def preset_names() -> list[str]:
    """Names of the presets shipped with cumuliform ("fig1", "fig5", ...), in alphabetical order."""
    folder = _presets_dir()
    if not folder.is_dir():
        return []
    return sorted(entry.name[: -len(".toml")] for entry in folder.iterdir() if entry.name.endswith(".toml"))


def _unknown_preset(name: str) -> SceneError:
    names = preset_names()
    close = difflib.get_close_matches(name, names, n=1, cutoff=0.6)
    hint = f"did you mean {close[0]!r}? " if close else ""
    return SceneError(name, f"no such preset or scene file ({hint}presets: {', '.join(names)}; "
                            "or give the path of a .toml file)")


def preset_path(name: str) -> Path:
    """The file of a preset (raises SceneError for an unknown name)."""
    if name not in preset_names():
        raise _unknown_preset(name)
    return Path(str(_presets_dir() / f"{name}.toml"))


def preset_text(name: str) -> str:
    """The text of a preset's file, comments included: a starting point for a scene of your own."""
    if name not in preset_names():
        raise _unknown_preset(name)
    return (_presets_dir() / f"{name}.toml").read_text(encoding="utf-8")


def load_scene(preset_or_path: str | os.PathLike[str]) -> Scene:
    """A preset by name ("fig6") or a scene file by path; raises SceneError, one line, for any problem.

    A string that names a preset is the preset (write ``./fig6`` for a file called fig6); anything else is a path.
    """
    if isinstance(preset_or_path, str) and preset_or_path in preset_names():
        name = preset_or_path
        return parse_scene(preset_text(name), file=f"{name}.toml", name=name, source=preset_path(name))
    path = Path(preset_or_path)
    text = os.fspath(preset_or_path)
    if (isinstance(preset_or_path, str) and not path.suffix and os.sep not in text and "/" not in text
            and not path.exists()):
        raise _unknown_preset(text)
    return parse_scene(_read_text(path, text), file=text, name=path.stem or "scene", source=path.absolute())


def list_presets() -> list[Scene]:
    """Every preset, loaded, sorted by the paper's figure number (then name)."""
    scenes = [load_scene(name) for name in preset_names()]
    return sorted(scenes, key=lambda scene: (scene.figure if scene.figure is not None else math.inf, scene.name))
