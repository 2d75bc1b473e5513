"""Result files: JSON sidecars and ``.npz`` arrays, and settings dataclasses rebuilt from their JSON.

Every saved result is a directory of plain files that any tool can read: a
JSON document (summary, settings, provenance) beside an ``.npz`` of its time
series.  This module knows the file formats, not the experiments: each result
class (:mod:`mpc_needle.experiments`) says what goes into its files and
rebuilds itself from them with :func:`from_dict`.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import types
import typing
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import ParameterError
from .provenance import to_jsonable

__all__ = ["write_json", "read_json", "save_arrays", "load_arrays", "save_figure", "from_dict", "changed_fields",
           "content_id"]

#: Resolution of the figures saved with results, dots per inch.
FIGURE_DPI = 110


def write_json(path: str | Path, document: dict) -> Path:
    """Write ``document`` as indented JSON (dataclasses and arrays converted; NaN refused); the path."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    p.write_text(json.dumps(document, indent=1, allow_nan=False, default=to_jsonable))
    return p


def read_json(path: str | Path) -> dict:
    """Read a JSON result file; a missing or malformed file is a :class:`ParameterError` naming it."""
    p = Path(path)
    try:
        return json.loads(p.read_text())
    except OSError as exc:
        raise ParameterError("result file", str(p), f"a readable JSON file ({exc.strerror or exc})") from None
    except json.JSONDecodeError as exc:
        raise ParameterError("result file", str(p), f"a valid JSON file ({exc})") from None


def save_arrays(path: str | Path, arrays: dict[str, np.ndarray]) -> Path:
    """Write arrays as a compressed ``.npz``; the path."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(p, **arrays)
    return p


def load_arrays(path: str | Path) -> dict[str, np.ndarray]:
    """Every array of an ``.npz`` file (pickled objects are refused)."""
    p = Path(path)
    try:
        with np.load(p, allow_pickle=False) as data:
            return {k: data[k] for k in data.files}
    except (OSError, ValueError) as exc:
        raise ParameterError("result file", str(p), f"a readable .npz file ({exc})") from None


def save_figure(figure, path: str | Path) -> Path:
    """Save a matplotlib figure of a result (format from the suffix, :data:`FIGURE_DPI`); the path."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(p, dpi=FIGURE_DPI)
    return p


def _convert(tp: Any, value: Any) -> Any:
    """``value`` (from JSON) as the annotated type ``tp`` (nested dataclasses, tuples, optionals)."""
    if value is None:
        return None
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        return _convert(args[0], value) if len(args) == 1 else value
    if dataclasses.is_dataclass(tp):
        return from_dict(tp, value)
    if origin is tuple:
        args = typing.get_args(tp)
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_convert(args[0], v) for v in value)
        return tuple(_convert(a, v) for a, v in zip(args, value))
    if tp is float and isinstance(value, int) and not isinstance(value, bool):
        return float(value)
    return value


def from_dict(cls: type, data: dict) -> Any:
    """Rebuild a (frozen, possibly nested) settings dataclass from its :func:`dataclasses.asdict` JSON.

    Keys that are not fields of ``cls`` are ignored; missing ones take the
    defaults.  The dataclass's own checks run again on the rebuilt values.
    """
    hints = typing.get_type_hints(cls)
    kwargs = {f.name: _convert(hints[f.name], data[f.name]) for f in dataclasses.fields(cls)
              if f.init and f.name in data}
    return cls(**kwargs)


def _default(f: dataclasses.Field) -> Any:
    if f.default is not dataclasses.MISSING:
        return f.default
    if f.default_factory is not dataclasses.MISSING:
        return f.default_factory()
    return dataclasses.MISSING


def changed_fields(obj: Any) -> dict:
    """The fields of a (nested) dataclass instance that differ from their defaults, as JSON-ready values.

    A nested dataclass whose type is its field's default type contributes only its own changed fields.
    """
    out = {}
    for f in dataclasses.fields(obj):
        value, default = getattr(obj, f.name), _default(f)
        if dataclasses.is_dataclass(value) and type(value) is type(default):
            sub = changed_fields(value)
            if sub:
                out[f.name] = sub
        elif default is dataclasses.MISSING or value != default:
            out[f.name] = json.loads(json.dumps(value, default=to_jsonable))
    return out


def content_id(obj: Any, digits: int = 16) -> str:
    """A stable identifier of a settings dataclass: a SHA-256 of its type and :func:`changed_fields`.

    Equal settings give equal ids, and adding a field with a default to the class changes no id.
    """
    doc = {"type": type(obj).__qualname__, "changed": changed_fields(obj)}
    return hashlib.sha256(json.dumps(doc, sort_keys=True).encode()).hexdigest()[:digits]
