"""Typed `a.b.c=value` overrides of a tree of frozen dataclasses, and dict round trips.

Every value is parsed for, and checked against, the type annotation of the field it sets: ints,
floats (an int literal is fine), bools (True/False, true/false), strings (bare text or a quoted
literal), `X | None` ("None"), tuples (a list or tuple literal, element by element), nested
dataclasses (a dict of some of their fields) and tuples of them (a list of dicts). A wrong key,
type or value raises a `UserError` naming the key, the expected type and the value, before
anything else runs.
"""

from __future__ import annotations

import ast
import dataclasses
import difflib
import types
import typing

from controlvla_jax.errors import UserError

NoneType = type(None)


def apply(cfg, items: typing.Sequence[str]):
  """Returns `cfg` with every `dotted.key=value` of `items` set (in order)."""
  for item in items:
    key, sep, raw = item.partition("=")
    key = key.strip()
    if not sep or not key:
      raise UserError(f"override {item!r} is not KEY=VALUE", "e.g. --set train.steps=200")
    if key not in set(paths(cfg)):
      raise UserError(f"unknown config key {key!r}", _did_you_mean(key, list(paths(cfg))))
    cfg = _set(cfg, key.split("."), raw.strip(), key)
  return cfg


def paths(obj, prefix: str = ""):
  """Every settable dotted key of a dataclass tree, inner dataclasses included."""
  for f in dataclasses.fields(obj):
    key, value = prefix + f.name, getattr(obj, f.name)
    yield key
    if dataclasses.is_dataclass(value):
      yield from paths(value, key + ".")


def _did_you_mean(key: str, known: list[str]) -> str:
  leaf = key.rsplit(".", 1)[-1]
  close = difflib.get_close_matches(key, known, n=3, cutoff=0.6)
  close += [k for k in known if k.rsplit(".", 1)[-1] == leaf and k not in close]
  if close:
    return "did you mean " + " or ".join(close[:3]) + "?"
  tops = sorted({k.split(".")[0] for k in known})
  return "keys start with " + ", ".join(tops)


def _set(obj, keys: list[str], raw: str, key: str):
  name = keys[0]
  current = getattr(obj, name)
  if len(keys) > 1:
    value = _set(current, keys[1:], raw, key)
  else:
    hint = typing.get_type_hints(type(obj))[name]
    value = coerce(hint, parse(raw, hint), key, current)
  return dataclasses.replace(obj, **{name: value})


def parse(raw: str, hint):
  """The Python value of an override's text, read for a field annotated `hint`."""
  allowed = _union_args(hint)
  if raw == "None" and NoneType in allowed:
    return None
  if str in allowed:  # bare text is the string itself; a quoted literal is unquoted
    try:
      value = ast.literal_eval(raw)
    except (ValueError, SyntaxError):
      return raw
    return value if isinstance(value, str) else raw
  if bool in allowed and raw.lower() in ("true", "false"):
    return raw.lower() == "true"
  try:
    return ast.literal_eval(raw)
  except (ValueError, SyntaxError, MemoryError, RecursionError):
    return raw  # not a literal: the type check names what was expected


def _union_args(hint) -> tuple:
  if typing.get_origin(hint) in (typing.Union, types.UnionType):
    return typing.get_args(hint)
  return (hint,)


def coerce(hint, value, key: str, current=None):
  """`value` as the type `hint`, or a UserError naming `key`, the type and the value."""
  origin, args = typing.get_origin(hint), typing.get_args(hint)
  if origin in (typing.Union, types.UnionType):
    if value is None and NoneType in args:
      return None
    for a in (a for a in args if a is not NoneType):
      try:
        return coerce(a, value, key, current)
      except UserError:
        pass
    raise _mismatch(hint, value, key, current)
  if dataclasses.is_dataclass(hint):
    return _dataclass(hint, value, key, current)
  if origin is tuple:
    return _tuple(hint, args, value, key, current)
  if hint is typing.Any:
    return value
  if hint is float and isinstance(value, int) and not isinstance(value, bool):
    return float(value)
  if (
    isinstance(hint, type)
    and isinstance(value, hint)
    and (hint is bool or not isinstance(value, bool))
  ):
    return value
  raise _mismatch(hint, value, key, current)


def _tuple(hint, args, value, key: str, current=None) -> tuple:
  if not isinstance(value, (list, tuple)):
    raise _mismatch(hint, value, key, current)
  if len(args) == 2 and args[1] is Ellipsis:
    return tuple(coerce(args[0], v, f"{key}[{i}]") for i, v in enumerate(value))
  if len(value) != len(args):
    raise UserError(
      f"{key} expects {len(args)} values ({type_name(hint)}), got {value!r}",
      f"e.g. {key}={_example(hint, current)}",
    )
  return tuple(
    coerce(a, v, f"{key}[{i}]") for i, (a, v) in enumerate(zip(args, value, strict=True))
  )


def _dataclass(cls, value, key: str, current):
  if isinstance(value, cls):
    return value
  if not isinstance(value, dict):
    raise _mismatch(cls, value, key)
  if current is not None:  # a dict of some fields, set on the current value
    for k, v in value.items():
      _check_field(cls, k, key)
      hint = typing.get_type_hints(cls)[k]
      current = dataclasses.replace(
        current, **{k: coerce(hint, v, f"{key}.{k}", getattr(current, k))}
      )
    return current
  return from_dict(cls, value, key)


def _check_field(cls, name, key: str) -> None:
  names = [f.name for f in dataclasses.fields(cls)]
  if name not in names:
    raise UserError(
      f"{key}: {cls.__name__} has no field {name!r}",
      _did_you_mean(str(name), names) if isinstance(name, str) else "",
    )


def from_dict(cls, d, key: str = ""):
  """A dataclass from a dict (e.g. JSON), every value checked against its field's type."""
  where = key or cls.__name__
  if not isinstance(d, dict):
    raise _mismatch(cls, d, where)
  for k in d:
    _check_field(cls, k, where)
  fields = dataclasses.fields(cls)
  missing = [
    f.name
    for f in fields
    if f.name not in d
    and f.default is dataclasses.MISSING
    and f.default_factory is dataclasses.MISSING
  ]
  if missing:
    raise UserError(f"{where} needs {', '.join(missing)}", f"e.g. {_example(cls)}")
  hints = typing.get_type_hints(cls)
  prefix = f"{key}." if key else ""
  return cls(**{k: coerce(hints[k], v, prefix + k) for k, v in d.items()})


def _mismatch(hint, value, key: str, current=None) -> UserError:
  return UserError(
    f"{key} expects {type_name(hint)}, got {value!r}", f"e.g. {key}={_example(hint, current)}"
  )


def type_name(hint) -> str:
  """'int', 'tuple[float, float]', 'str | None', 'tuple[DatasetSpec, ...]'."""
  origin, args = typing.get_origin(hint), typing.get_args(hint)
  if origin in (typing.Union, types.UnionType):
    return " | ".join(type_name(a) for a in args)
  if origin is tuple:
    return "tuple[" + ", ".join("..." if a is Ellipsis else type_name(a) for a in args) + "]"
  return "None" if hint is NoneType else getattr(hint, "__name__", str(hint))


def _example(hint, current=None) -> str:
  """A literal of the type `hint` for hints: the current value where it says something."""
  if current not in (None, (), ""):
    text = repr(list(current) if isinstance(current, tuple) else current)
    try:
      ast.literal_eval(text)  # dataclasses have no literal: their example is a dict
      return text
    except (ValueError, SyntaxError):
      pass
  origin, args = typing.get_origin(hint), typing.get_args(hint)
  if origin in (typing.Union, types.UnionType):
    return _example(next(a for a in args if a is not NoneType))
  if origin is tuple:
    items = [args[0]] if len(args) == 2 and args[1] is Ellipsis else list(args)
    return "[" + ", ".join(_example(a) for a in items) + "]"
  if dataclasses.is_dataclass(hint):
    required = [f.name for f in dataclasses.fields(hint) if f.default is dataclasses.MISSING]
    return "{" + ", ".join(f"'{n}': ..." for n in required or ["..."]) + "}"
  return {int: "2", float: "0.5", bool: "True", str: "'text'"}.get(hint, "...")


def flatten(d: dict, prefix: str = "") -> dict:
  """{'a': {'b': 1}} -> {'a.b': 1} (lists stay values)."""
  out = {}
  for k, v in d.items():
    if isinstance(v, dict):
      out.update(flatten(v, f"{prefix}{k}."))
    else:
      out[prefix + k] = v
  return out
