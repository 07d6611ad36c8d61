"""One config system for every settings dataclass of the project: dicts in and out, dotted overrides, registries.

Every config is a ``@dataclass`` whose ``__post_init__`` validates it; nested configs are dataclass fields.
  * ``to_dict(cfg)`` / ``from_dict(cls, d)``: plain JSON-able dicts; ``from_dict`` builds nested dataclasses from
    the field types and refuses unknown keys, naming the dotted path (``unknown field 'optim.lrr'``).
  * ``replace(cfg, **{"a.b": v})`` / ``override(cfg, ["a.b=v", ...])``: THE override mechanism (the CLI's
    ``--set KEY=VALUE`` of train, quickstart, model info, bench inference); the result is validated again (``__post_init__`` of every level).
  * ``Registry``: named presets of one kind (model presets, train presets, ablations, quickstart presets ...):
    ``REG.get(name, **dotted)`` builds a fresh config, with overrides applied by ``replace``.
Values given as strings on the command line are parsed as JSON when they parse (numbers, bools, lists, null).
"""
from __future__ import annotations

import dataclasses
import json
import types
import typing
from typing import Any, Callable, Generic, Iterable, TypeVar

T = TypeVar("T")


def _field_types(cls) -> dict[str, Any]:
    return typing.get_type_hints(cls)


def _dataclass_of(tp) -> type | None:
    """The dataclass type inside an annotation (``X``, ``X | None``), if any."""
    if dataclasses.is_dataclass(tp) and isinstance(tp, type):
        return tp
    if typing.get_origin(tp) in (typing.Union, types.UnionType):
        for arg in typing.get_args(tp):
            if dataclasses.is_dataclass(arg) and isinstance(arg, type):
                return arg
    return None


def to_dict(cfg) -> dict:
    """A plain dict (nested dataclasses as dicts, tuples as lists when dumped to JSON)."""
    return dataclasses.asdict(cfg)


def from_dict(cls: type[T], d: dict, *, where: str = "") -> T:
    """Build ``cls`` from a dict, recursively; unknown keys raise ``KeyError`` naming their dotted path."""
    if isinstance(d, cls):
        return d
    if not isinstance(d, dict):
        raise TypeError(f"{where or cls.__name__}: expected a mapping, got {type(d).__name__}")
    hints = _field_types(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(d) - names)
    if unknown:
        raise KeyError(f"unknown field {'.'.join(filter(None, [where, unknown[0]]))!r} of {cls.__name__} "
                       f"(fields: {sorted(names)})")
    kw = {}
    for k, v in d.items():
        sub = _dataclass_of(hints.get(k))
        path = f"{where}.{k}" if where else k
        if sub is not None and isinstance(v, dict):
            kw[k] = from_dict(sub, v, where=path)
        else:
            _check_type(v, hints.get(k), path)
            kw[k] = v
    return cls(**kw)


_SIMPLE = {bool: "true or false", int: "a whole number", float: "a number", str: "a string"}


def _check_type(value: Any, tp: Any, path: str) -> None:
    """Refuse a value of the wrong kind for its annotation (``--set model.video_loss=False`` is the string
    'False', not false): simple types, ``X | None``, and tuples / lists of simple types; others pass."""
    if tp is None or tp is Any:
        return
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return
        inner = [a for a in args if a is not type(None)]
        if len(inner) == 1:
            _check_type(value, inner[0], path)
        return
    if tp in _SIMPLE:
        ok = (isinstance(value, bool) if tp is bool else
              isinstance(value, int) and not isinstance(value, bool) if tp is int else
              isinstance(value, (int, float)) and not isinstance(value, bool) if tp is float else isinstance(value, str))
        if not ok:
            raise ValueError(f"{path}: expected {_SIMPLE[tp]}, got {value!r}"
                             + (" (JSON: true / false)" if tp is bool and isinstance(value, str) else ""))
        return
    if origin in (tuple, list):
        if not isinstance(value, (tuple, list)):
            raise ValueError(f"{path}: expected a list, got {value!r}")
        elems = [a for a in args if a is not Ellipsis]
        if origin is tuple and args and Ellipsis not in args and len(args) != len(value):
            raise ValueError(f"{path}: expected {len(args)} values, got {value!r}")
        for i, v in enumerate(value):
            t = elems[0] if Ellipsis in args or origin is list else (elems[i] if i < len(elems) else None)
            if t in _SIMPLE:
                _check_type(v, t, f"{path}[{i}]")


def parse_value(raw: Any) -> Any:
    """A command-line value: JSON when it parses (``1e-4``, ``true``, ``[1, 2]``, ``null``), else the string."""
    if not isinstance(raw, str):
        return raw
    try:
        return json.loads(raw)
    except json.JSONDecodeError:
        return raw


def parse_override(text: str) -> tuple[str, Any]:
    """``key=value`` (the ``--set`` syntax) -> ``(key, parsed value)``."""
    if "=" not in text:
        raise ValueError(f"override {text!r} must look like key=value (e.g. optim.lr=1e-4)")
    key, raw = text.split("=", 1)
    return key.strip(), parse_value(raw)


def replace(cfg: T, **dotted: Any) -> T:
    """A copy of ``cfg`` with dotted overrides (``replace(cfg, **{"optim.lr": 1e-4})``), validated again."""
    d = to_dict(cfg)
    for key, value in dotted.items():
        node, parts = d, key.split(".")
        for i, p in enumerate(parts[:-1]):
            if not isinstance(node.get(p), dict):
                raise KeyError(f"unknown field {'.'.join(parts[:i + 1])!r} in override {key!r} of "
                               f"{type(cfg).__name__}")
            node = node[p]
        if parts[-1] not in node:
            raise KeyError(f"unknown field {key!r} of {type(cfg).__name__}")
        if isinstance(node[parts[-1]], dict) and not isinstance(value, dict):
            raise ValueError(f"override {key!r}: {key} is a group of settings, give one of its fields")
        node[parts[-1]] = value
    return from_dict(type(cfg), d)


def override(cfg: T, items: Iterable[str]) -> T:
    """``replace`` with ``key=value`` strings (the ``--set`` list of a command)."""
    return replace(cfg, **dict(parse_override(s) for s in items))


class Registry(Generic[T]):
    """Named presets of one kind. ``@REG.register("name")`` on a zero-argument factory (or ``REG.add(name, fn)``);
    ``REG.get(name, **dotted)`` builds a fresh instance with overrides applied (``replace``)."""

    def __init__(self, kind: str):
        self.kind = kind
        self._factories: dict[str, Callable[[], T]] = {}

    def register(self, name: str) -> Callable[[Callable[[], T]], Callable[[], T]]:
        def deco(fn: Callable[[], T]) -> Callable[[], T]:
            self.add(name, fn)
            return fn
        return deco

    def add(self, name: str, factory: Callable[[], T]) -> None:
        if name in self._factories:
            raise ValueError(f"{self.kind} {name!r} is registered twice")
        self._factories[name] = factory

    def names(self) -> list[str]:
        return list(self._factories)

    def __contains__(self, name: object) -> bool:
        return name in self._factories

    def get(self, name: str, **dotted: Any) -> T:
        if name not in self._factories:
            raise KeyError(f"unknown {self.kind} {name!r}; choose from {self.names()}")
        value = self._factories[name]()
        return replace(value, **dotted) if dotted else value
