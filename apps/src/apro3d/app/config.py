"""Strict YAML configuration: ``_base_`` inheritance, dotted overrides, typed dataclasses.

- A YAML file may name one ``_base_`` file (relative to itself), which may name its own, and so on
  (at most ``MAX_BASE_DEPTH`` levels; a cycle is an error naming the chain). Mappings merge
  recursively, every other value (lists included) replaces; a mapping with ``_delete_: true``
  replaces its base's mapping whole (so ``*_rfe.yaml`` inherits a recipe's RPN and swaps its
  refiner). Chains keep ablation grids readable: a file per axis value inherits the recipe, which
  inherits the dataset's base config.
- ``--set key.sub=value`` overrides parse ``value`` as YAML (so ``3``, ``0.5``, ``[1, 2]``, ``true``
  get their types) and must name an existing key.
- ``build(cls, data)`` turns the merged mapping into the frozen dataclass ``cls``: unknown keys,
  missing keys and values of the wrong type are ``ConfigError`` with the key's dotted path. A
  dataclass whose field types depend on a sibling key (the model's ``rpn`` section is typed by its
  ``architecture``) declares a static ``config_field_types(data) -> {field: type}``.
"""

from __future__ import annotations

import dataclasses
import os
import types
import typing
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, Literal, TypeVar, Union, get_args, get_origin, get_type_hints

import yaml

__all__ = ["ConfigError", "load_yaml", "apply_overrides", "build", "to_dict", "save_yaml", "MAX_BASE_DEPTH"]

#: the longest ``_base_`` chain accepted (a guard against runaway chains, not a design limit)
MAX_BASE_DEPTH = 8

T = TypeVar("T")


class ConfigError(ValueError):
    """A configuration problem, with the dotted path of the offending key."""


def _duplicate_keys(node: yaml.Node, path: str = "") -> None:
    """Raise on a mapping that names one key twice (PyYAML silently keeps the last one)."""
    if isinstance(node, yaml.MappingNode):
        seen: dict[tuple[str, str], yaml.Node] = {}
        for key_node, value_node in node.value:
            name = str(key_node.value) if isinstance(key_node, yaml.ScalarNode) else None
            key_path = f"{path}.{name}" if path else str(name)
            if name is not None and name != "<<":
                ident = (key_node.tag, name)
                if ident in seen:
                    first = seen[ident].start_mark.line + 1
                    raise ConfigError(f"{key_path}: duplicate key (line {key_node.start_mark.line + 1}, first "
                                      f"given on line {first}); a key may appear once per mapping")
                seen[ident] = key_node
            _duplicate_keys(value_node, key_path)
    elif isinstance(node, yaml.SequenceNode):
        for i, item in enumerate(node.value):
            _duplicate_keys(item, f"{path}[{i}]")


def _read(path: Path) -> dict[str, Any]:
    if not path.is_file():
        raise ConfigError(f"config file not found: {path}")
    try:
        text = path.read_text()
        root = yaml.compose(text, Loader=yaml.SafeLoader)
        if root is not None:
            try:
                _duplicate_keys(root)
            except ConfigError as exc:
                raise ConfigError(f"{path}: {exc}") from None
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise ConfigError(f"{path}: not valid YAML: {exc}") from None
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: expected a mapping at the top level, got {type(data).__name__}")
    return data


#: a mapping holding ``_delete_: true`` replaces the base's mapping instead of merging into it
DELETE_KEY = "_delete_"


def merge(base: Mapping[str, Any], override: Mapping[str, Any], _path: str = "") -> dict[str, Any]:
    """Recursive merge: mappings merge, everything else (lists included) replaces. A mapping of
    ``override`` with ``_delete_: true`` replaces the base's value whole (mmengine's rule), so a file
    can drop keys its base has; ``_delete_: false`` merges as usual. ``_delete_`` never survives."""
    out = dict(base)
    for key, value in override.items():
        path = f"{_path}.{key}" if _path else str(key)
        replace = False
        if isinstance(value, Mapping) and DELETE_KEY in value:
            flag = value[DELETE_KEY]
            if not isinstance(flag, bool):
                raise ConfigError(f"{path}.{DELETE_KEY}: expected true or false, got {flag!r}")
            replace = flag
            value = {k: v for k, v in value.items() if k != DELETE_KEY}
        if isinstance(value, Mapping) and isinstance(out.get(key), Mapping) and not replace:
            out[key] = merge(out[key], value, path)
        elif isinstance(value, Mapping):
            out[key] = merge({}, value, path)
        else:
            out[key] = value
    return out


def load_yaml(path: str | os.PathLike) -> dict[str, Any]:
    """Read a YAML config and resolve its chain of ``_base_`` files (nearest file wins)."""
    chain: list[Path] = []
    layers: list[dict[str, Any]] = []
    current = Path(path).resolve()
    while True:
        if current in chain:
            names = " -> ".join(str(p) for p in [*chain, current])
            raise ConfigError(f"{chain[0]}: _base_: the chain of base files has a cycle: {names}")
        if len(chain) > MAX_BASE_DEPTH:
            raise ConfigError(f"{chain[0]}: _base_: more than {MAX_BASE_DEPTH} levels of base files")
        data = _read(current)
        base_name = data.pop("_base_", None)
        chain.append(current)
        layers.append(data)
        if base_name is None:
            break
        if not isinstance(base_name, str):
            raise ConfigError(f"{current}: _base_: expected a file name, got {base_name!r}")
        current = (current.parent / base_name).resolve()
    merged: dict[str, Any] = {}
    for layer in reversed(layers):
        merged = merge(merged, layer)
    return merged


def apply_overrides(data: Mapping[str, Any], overrides: Sequence[str]) -> dict[str, Any]:
    """Apply ``key.sub=value`` overrides; each key must already exist."""
    out = merge({}, data)
    for item in overrides:
        if "=" not in item:
            raise ConfigError(f"--set {item!r}: expected key=value")
        key, raw = item.split("=", 1)
        parts = key.strip().split(".")
        node: Any = out
        for i, part in enumerate(parts[:-1]):
            if not isinstance(node, dict) or part not in node:
                raise ConfigError(f"--set {key}: unknown key {'.'.join(parts[: i + 1])!r}")
            node[part] = dict(node[part]) if isinstance(node[part], Mapping) else node[part]
            node = node[part]
        if not isinstance(node, dict) or parts[-1] not in node:
            raise ConfigError(f"--set {key}: unknown key {key!r}")
        try:
            node[parts[-1]] = yaml.safe_load(raw)
        except yaml.YAMLError as exc:
            raise ConfigError(f"--set {key}: value {raw!r} is not valid YAML: {exc}") from None
    return out


def _type_name(tp: Any) -> str:
    return getattr(tp, "__name__", None) or str(tp).replace("typing.", "")


def _convert(tp: Any, value: Any, path: str) -> Any:
    origin = get_origin(tp)
    if tp is Any:
        return value
    if origin in (Union, types.UnionType):
        args = get_args(tp)
        if value is None and type(None) in args:
            return None
        errors = []
        for arg in args:
            if arg is type(None):
                continue
            try:
                return _convert(arg, value, path)
            except ConfigError as exc:
                errors.append(str(exc))
        raise ConfigError(errors[0] if len(errors) == 1 else
                          f"{path}: expected {_type_name(tp)}, got {value!r}")
    if origin is Literal:
        if value not in get_args(tp):
            raise ConfigError(f"{path}: expected one of {list(get_args(tp))}, got {value!r}")
        return value
    if dataclasses.is_dataclass(tp):
        return build(tp, value, _path=path)
    if origin in (tuple, list, Sequence, typing.Sequence):
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{path}: expected a list, got {value!r}")
        args = get_args(tp)
        if origin is tuple and args and args[-1] is not Ellipsis:
            if len(args) != len(value):
                raise ConfigError(f"{path}: expected a list of {len(args)} items, got {len(value)}")
            items = [_convert(a, v, f"{path}[{i}]") for i, (a, v) in enumerate(zip(args, value, strict=True))]
        else:
            item_tp = args[0] if args else Any
            items = [_convert(item_tp, v, f"{path}[{i}]") for i, v in enumerate(value)]
        return tuple(items) if origin is not list else items
    if origin in (dict, Mapping, typing.Mapping):
        if not isinstance(value, Mapping):
            raise ConfigError(f"{path}: expected a mapping, got {value!r}")
        kt, vt = get_args(tp) or (Any, Any)
        return {_convert(kt, k, f"{path}.{k}"): _convert(vt, v, f"{path}.{k}") for k, v in value.items()}
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{path}: expected true or false, got {value!r}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{path}: expected an integer, got {value!r}")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{path}: expected a number, got {value!r}")
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{path}: expected a string, got {value!r}")
        return value
    if isinstance(tp, type) and isinstance(value, tp):
        return value
    raise ConfigError(f"{path}: expected {_type_name(tp)}, got {value!r}")


def build(cls: type[T], data: Any, *, _path: str = "") -> T:
    """Build the dataclass ``cls`` from a mapping, strictly (see the module docstring)."""
    where = _path or "<root>"
    if not isinstance(data, Mapping):
        raise ConfigError(f"{where}: expected a mapping for {cls.__name__}, got {data!r}")
    hints = get_type_hints(cls)
    typing_hook = getattr(cls, "config_field_types", None)
    if typing_hook is not None:
        hints.update(typing_hook(data, _path))
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    unknown = sorted(set(data) - set(fields))
    if unknown:
        prefix = f"{_path}." if _path else ""
        raise ConfigError(f"unknown key {prefix}{unknown[0]!r} for {cls.__name__} "
                          f"(known: {', '.join(sorted(fields))})")
    kwargs = {}
    for name, field in fields.items():
        key_path = f"{_path}.{name}" if _path else name
        if name not in data:
            if field.default is dataclasses.MISSING and field.default_factory is dataclasses.MISSING:
                raise ConfigError(f"missing key {key_path!r} for {cls.__name__}")
            continue
        kwargs[name] = _convert(hints[name], data[name], key_path)
    try:
        return cls(**kwargs)
    except (TypeError, ValueError) as exc:
        message = str(exc)
        field_name = message.split(":", 1)[0]
        if _path and field_name in fields:  # "max_steps: expected ..." -> "train.max_steps: expected ..."
            raise ConfigError(f"{_path}.{message}") from None
        raise ConfigError(f"{where}: {message}") from None


def to_dict(obj: Any) -> Any:
    """A dataclass (tree) as plain YAML-able data (tuples become lists)."""
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: to_dict(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, (list, tuple)):
        return [to_dict(v) for v in obj]
    if isinstance(obj, Mapping):
        return {k: to_dict(v) for k, v in obj.items()}
    return obj


def save_yaml(data: Any, path: str | os.PathLike) -> None:
    """Write ``data`` (a dataclass or mapping) as YAML, atomically."""
    from ._io import write_text_atomic

    write_text_atomic(path, yaml.safe_dump(to_dict(data), sort_keys=False))
