"""Declarative schemas of the TOML input files, and their validation.

Every input file (needle, tissue, robot, scenario, sweep) is read as TOML data
only -- nothing in it is ever executed or unpickled -- and checked against a
:class:`Table` of :class:`Field` s before any of it is used:

* unknown keys, at any level, are errors listing the keys that exist;
* types are strict: booleans are not numbers, strings are not numbers, an
  integer is accepted where a float is expected (and converted), and NaN or
  infinity is rejected everywhere;
* a value outside its range is an error naming the file, the dotted path of
  the field (``tissue.layers[1].thickness_m``) and the allowed range with its
  unit.

Errors are :class:`mpc_needle.errors.ParameterError`.  Cross-field rules (an
inner diameter below the outer one, say) stay in the dataclasses'
``__post_init__`` checks, the second line of defence.
"""

from __future__ import annotations

import json
import math
import re
import tomllib
from dataclasses import dataclass
from numbers import Integral, Real
from pathlib import Path
from typing import Any, Union

from ..errors import ParameterError

#: Largest input file read, bytes (parameter files are a few hundred bytes).
MAX_FILE_BYTES = 1_000_000

KINDS = ("float", "int", "str", "bool", "array")
_KIND_TEXT = {"float": "a finite number", "int": "an integer", "str": "a string", "bool": "true or false"}
_INDEX = re.compile(r"\[\d+\]")
_KIND_NAME = {"float": "number", "int": "integer", "str": "string", "bool": "boolean"}


@dataclass(frozen=True)
class Field:
    """One key of a table holding a scalar or an array of scalars.

    Attributes
    ----------
    name : str
        Key as spelled in the file.
    kind : {"float", "int", "str", "bool", "array"}
        Value type; an ``"array"`` holds values of kind ``item``.
    required : bool
        The key must be present.
    minimum, maximum : float or None
        Bounds of a number (of every item of an array), in ``unit``.
    exclusive_minimum, exclusive_maximum : bool
        The bound itself is not allowed.
    choices : tuple
        The only values allowed (of every item of an array).
    alternatives : tuple of str
        Strings accepted in place of a number (e.g. ``"drawn"``).
    unit : str
        SI unit of a number, e.g. ``"m"``, ``"N/m²"``.
    doc : str
        One-line description (rendered by :func:`to_markdown`).
    item : str
        Kind of the items of an array (``"float"``, ``"int"``, ``"str"`` or ``"bool"``).
    length : int or None
        Exact number of items of an array.
    min_length : int
        Fewest items of an array.
    unique : bool
        No item of the array may repeat.
    """

    name: str
    kind: str
    required: bool = False
    minimum: float | None = None
    maximum: float | None = None
    exclusive_minimum: bool = False
    exclusive_maximum: bool = False
    choices: tuple = ()
    alternatives: tuple[str, ...] = ()
    unit: str = ""
    doc: str = ""
    item: str = ""
    length: int | None = None
    min_length: int = 0
    unique: bool = False

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise ValueError(f"schema field {self.name!r}: kind {self.kind!r} is not one of {KINDS}")
        if (self.kind == "array") != (self.item in KINDS[:4]):
            raise ValueError(f"schema field {self.name!r}: an array needs an item kind, a scalar none")


@dataclass(frozen=True)
class Table:
    """A TOML table (``[name]``) or array of tables (``[[name]]``) and the keys it may hold.

    Attributes
    ----------
    name : str
        Key of the table in its parent; ``""`` for the file's root.
    fields : tuple of Field or Table
        Every key allowed in the table, in documentation order.
    required : bool
        The table must be present.
    array : bool
        An array of tables, each validated against ``fields``.
    min_length : int
        Fewest tables of an array.
    doc : str
        One-line description.
    """

    name: str
    fields: tuple[Union[Field, "Table"], ...]
    required: bool = False
    array: bool = False
    min_length: int = 0
    doc: str = ""

    def field(self, name: str) -> Union[Field, "Table"]:
        """The field or sub-table called ``name``."""
        for f in self.fields:
            if f.name == name:
                return f
        raise KeyError(name)


Schema = Union[Field, Table]


# ---------------------------------------------------------------------------
# reading files


def toml_file(field: str, path: str | Path, source: str | None = None) -> Path:
    """Check that ``path`` names an existing ``.toml`` file, and return it.

    Raises :class:`ParameterError` naming ``field`` for anything else (a
    directory, ``/etc/passwd``, a pickle, a Python script, a missing file).
    """
    p = Path(path)
    if p.suffix != ".toml":
        raise ParameterError(field, str(path), "a path to a .toml file (only TOML data is read)", source)
    if not p.is_file():
        raise ParameterError(field, str(path), "an existing .toml file", source)
    return p


def read_toml(path: str | Path) -> dict[str, Any]:
    """Parse a TOML file as data (nothing in it is executed or unpickled).

    Unreadable, oversized (> :data:`MAX_FILE_BYTES`), non-UTF-8 or malformed
    files are a :class:`ParameterError` naming the file.
    """
    src = str(path)
    try:
        with Path(path).open("rb") as fh:
            raw = fh.read(MAX_FILE_BYTES + 1)
    except OSError as exc:
        raise ParameterError("file", src, f"a readable TOML file ({exc.strerror or exc})", src) from None
    if len(raw) > MAX_FILE_BYTES:
        raise ParameterError("file", src, f"a TOML file of at most {MAX_FILE_BYTES} bytes", src)
    try:
        return tomllib.loads(raw.decode("utf-8"))
    except UnicodeDecodeError:
        raise ParameterError("file", src, "a UTF-8 text TOML file (this one holds binary data)", src) from None
    except tomllib.TOMLDecodeError as exc:
        raise ParameterError("file", src, f"a valid TOML file ({exc})", src) from None
    except RecursionError:
        raise ParameterError("file", src, "a TOML file of parameter tables (this one nests arrays or tables "
                             "too deeply to parse)", src) from None


def load_toml(path: str | Path, schema: Table) -> dict[str, Any]:
    """Read a TOML file and :func:`validate` it against ``schema``; the validated data."""
    data = read_toml(path)
    try:
        return validate(data, schema, str(path))
    except RecursionError:
        raise ParameterError("file", str(path), "parameter tables (this file nests arrays too deeply)",
                             str(path)) from None


# ---------------------------------------------------------------------------
# validation


def validate(data: Any, schema: Table, source: str | None) -> dict[str, Any]:
    """Check parsed TOML ``data`` against the root table ``schema``.

    Parameters
    ----------
    data : dict
        Output of :func:`read_toml` (or any nested dict of TOML values).
    schema : Table
        The root table (``name=""``).
    source : str or None
        File name, reported in errors.

    Returns
    -------
    dict
        A new nested dict of the keys present, in the file's order, with
        integers converted to floats where a float is expected.  Defaults
        are not filled in: they belong to the dataclasses the data is for.

    Raises
    ------
    ParameterError
        For an unknown or missing key, a wrong type, a non-finite number or a
        value out of range; naming ``source``, the dotted field path and the
        allowed values.
    """
    return _table(data, schema, schema.name, source)


def _join(path: str, name: str) -> str:
    return f"{path}.{name}" if path else name


def _header(table: Table, path: str) -> str:
    return f"[[{path}]]" if table.array else f"[{path}]"


def _keys_text(table: Table, path: str) -> str:
    keys = [f.name for f in table.fields if isinstance(f, Field)]
    tables = [_header(f, _join(path, f.name)) for f in table.fields if isinstance(f, Table)]
    listing = ", ".join(keys + tables) or "no keys"
    if not path:
        what = "" if keys else ("the table " if len(tables) == 1 else "the tables ")
        return f"only known keys; the file has {what}{listing}"
    header = _header(table, _INDEX.sub("", path))  # [[tissue.layers]] for tissue.layers[1]
    return f"only known keys; {header} has {listing}"


def _table(data: Any, table: Table, path: str, source: str | None) -> dict[str, Any]:
    if not isinstance(data, dict):
        what = f"a table of the array [[{_INDEX.sub('', path)}]]" if table.array else f"a table [{path}]"
        raise ParameterError(path or "file", data, what, source)
    by_name = {f.name: f for f in table.fields}
    for key, value in data.items():
        if key not in by_name:
            raise ParameterError(_join(path, key), value, _keys_text(table, path), source)
    for f in table.fields:
        if f.required and f.name not in data:
            sub = _join(path, f.name)
            raise ParameterError(sub, "missing", f"required: {describe(f, sub)}", source)
    return {key: _value(value, by_name[key], _join(path, key), source) for key, value in data.items()}


def _value(value: Any, f: Schema, path: str, source: str | None) -> Any:
    if isinstance(f, Table):
        if not f.array:
            return _table(value, f, path, source)
        if not isinstance(value, list) or len(value) < f.min_length:
            raise ParameterError(path, value, describe(f, path), source)
        return [_table(v, f, f"{path}[{i}]", source) for i, v in enumerate(value)]
    if f.kind != "array":
        return _scalar(value, f, f.kind, path, source)
    if (not isinstance(value, list) or len(value) < f.min_length
            or (f.length is not None and len(value) != f.length)):
        raise ParameterError(path, value, describe(f, path), source)
    items = [_scalar(v, f, f.item, f"{path}[{i}]", source) for i, v in enumerate(value)]
    if f.unique and len({repr(v) for v in items}) != len(items):
        raise ParameterError(path, value, describe(f, path), source)
    return items


def _scalar(value: Any, f: Field, kind: str, path: str, source: str | None) -> Any:
    def bad() -> ParameterError:
        return ParameterError(path, value, _scalar_text(f, kind), source)

    if isinstance(value, str) and value in f.alternatives:
        return value
    if kind == "bool":
        ok = isinstance(value, bool)
    elif kind == "str":
        ok = isinstance(value, str)
    elif kind == "int":
        ok = isinstance(value, Integral) and not isinstance(value, bool)
    else:
        try:  # float() of a huge TOML integer overflows: it is not a finite float either
            ok = isinstance(value, Real) and not isinstance(value, bool) and math.isfinite(float(value))
        except OverflowError:
            ok = False
        value = float(value) if ok else value
    if not ok or (f.choices and value not in f.choices):
        raise bad()
    if kind in ("int", "float"):
        lo, hi = f.minimum, f.maximum
        if lo is not None and (value < lo or (f.exclusive_minimum and value == lo)):
            raise bad()
        if hi is not None and (value > hi or (f.exclusive_maximum and value == hi)):
            raise bad()
    return value


def check_value(field: Field, value: Any, source: str | None = None) -> Any:
    """Check one value against a scalar (or array) :class:`Field` outside any file; the checked value.

    The settings dataclasses validate their own attributes with the same
    :class:`Field` declarations that the scenario and sweep schemas use, so that
    every range is declared once.  ``None`` is accepted for a field that is not
    ``required`` (an optional setting left unset).
    """
    if value is None and not field.required:
        return None
    if field.kind == "array" and isinstance(value, tuple):
        value = list(value)
    return _value(value, field, field.name, source)


def check_fields(obj: Any, fields: tuple[Field, ...], source: str | None = None) -> None:
    """Check the attributes of ``obj`` named by ``fields`` (see :func:`check_value`)."""
    for f in fields:
        check_value(f, getattr(obj, f.name), source)


# ---------------------------------------------------------------------------
# descriptions (error messages and documentation)


def _number(x: float, kind: str) -> str:
    return str(int(x)) if kind == "int" else f"{x:g}"


def _literal(x: object) -> str:
    return json.dumps(x)


def bounds_text(f: Field, kind: str = "float") -> str:
    """The range of a number as text, e.g. ``"> 0 and <= 0.5"`` (``""`` when unbounded)."""
    parts = []
    if f.minimum is not None:
        parts.append(("> " if f.exclusive_minimum else ">= ") + _number(f.minimum, kind))
    if f.maximum is not None:
        parts.append(("< " if f.exclusive_maximum else "<= ") + _number(f.maximum, kind))
    return " and ".join(parts)


def _scalar_text(f: Field, kind: str) -> str:
    if f.choices:
        text = "one of " + ", ".join(_literal(c) for c in f.choices)
    else:
        text = _KIND_TEXT[kind]
        bounds = bounds_text(f, kind) if kind in ("int", "float") else ""
        if bounds:
            text += " " + bounds
        if f.unit:  # "<= 0.5 m", but "a finite number (m/s)" and "> 0 (m/s for vx, ...)"
            text += f" {f.unit}" if bounds and " " not in f.unit else f" ({f.unit})"
    if f.alternatives:
        text = " or ".join(_literal(a) for a in f.alternatives) + " or " + text
    return text


def describe(f: Schema, path: str = "") -> str:
    """What a field accepts, in words, with its range and unit (used in the error messages)."""
    if isinstance(f, Table):
        header = f"[[{path or f.name}]]" if f.array else f"[{path or f.name}]"
        if not f.array:
            return f"a table {header}"
        least = f" (at least {f.min_length})" if f.min_length else ""
        return f"an array of {header} tables{least}"
    if f.kind != "array":
        return _scalar_text(f, f.kind)
    if f.length is not None:
        size = f"an array of {f.length} items"
    elif f.min_length == 1:
        size = "a non-empty array"
    elif f.min_length:
        size = f"an array of at least {f.min_length} items"
    else:
        size = "an array"
    if f.unique:
        size += " without repeats"
    return f"{size}, each {_scalar_text(f, f.item)}"


def _rows(table: Table, path: str) -> list[tuple[str, ...]]:
    rows = []
    for f in table.fields:
        sub = _join(path, f.name)
        req = "yes" if f.required else ""
        if isinstance(f, Table):
            rows.append((f"`{_header(f, sub)}`", "array of tables" if f.array else "table", "", "", req, f.doc))
            rows += _rows(f, sub + ("[]" if f.array else ""))
            continue
        kind = f.item if f.kind == "array" else f.kind
        type_ = _KIND_NAME[kind]
        if f.kind == "array":
            type_ = f"array of {f.length} {type_}s" if f.length else f"array of {type_}s"
        if f.alternatives:
            type_ += " or " + " or ".join(_literal(a) for a in f.alternatives)
        allowed = ", ".join(_literal(c) for c in f.choices) if f.choices else bounds_text(f, kind)
        rows.append((f"`{sub}`", type_, allowed, f.unit, req, f.doc))
    return rows


def to_markdown(schema: Table) -> str:
    """A Markdown table of every field of ``schema``: field, type, range, unit, required, description."""
    lines = ["| field | type | allowed | unit | required | description |", "|---|---|---|---|---|---|"]
    for row in _rows(schema, schema.name):
        lines.append("| " + " | ".join(cell.replace("|", "\\|") for cell in row) + " |")
    return "\n".join(lines) + "\n"


__all__ = ["Field", "Table", "validate", "read_toml", "load_toml", "toml_file", "describe", "bounds_text",
           "to_markdown", "check_value", "check_fields", "MAX_FILE_BYTES"]
