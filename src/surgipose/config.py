"""Typed configuration files: a YAML or JSON mapping of a config dataclass's fields (nested dataclasses as
nested mappings) applied over its defaults, every key and value checked.

``surgipose track --config FILE`` reads :class:`surgipose.track.TrackConfig` this way, and the
smoother's :class:`surgipose.smooth.SmoothConfig` under the key ``smooth``; ``surgipose config`` prints
the defaults in the same form, e.g.::

    noisy_jaw_lines: 2          # the wrist / jaw search refines both jaws' lines
    twin_margin: 0.2
    lm:
      max_iters: 4              # the other LMConfig fields keep TrackConfig's defaults
    smooth:
      information_scale: 0.5    # kinematics_smoothed.csv's smoother (its window and method: also --smooth N,
                                # --smooth-method, which win over the file)

Units are the dataclasses' own: SI (metres, radians, seconds) unless a field's name says ``_deg`` or
``_px``.  A key that is not a field, or a value of the wrong type, is an error naming the file, the key
and what was expected.
"""
from __future__ import annotations

import dataclasses
import difflib
import json
import types
import typing
from pathlib import Path

import yaml

from .errors import SurgiposeError


def _kind(hint) -> str:
    """A readable name of a field's type hint."""
    if typing.get_origin(hint) in (typing.Union, types.UnionType):
        return " or ".join(_kind(a) for a in typing.get_args(hint))
    if hint is type(None):
        return "null"
    if dataclasses.is_dataclass(hint):
        return f"a mapping of {hint.__name__} fields"
    if hint is tuple or typing.get_origin(hint) is tuple:
        args = typing.get_args(hint)
        return f"a list of {len(args)} numbers" if args and args[-1] is not Ellipsis else "a list of numbers"
    return getattr(hint, "__name__", str(hint))


def _number(v, hint):
    """``v`` as the number type ``hint`` (int or float; a bool is neither), or raise TypeError.  A float
    may come as a string in exponent form: YAML 1.1 (PyYAML) reads ``1e-4``, without a dot, as one."""
    if hint is float and isinstance(v, str):
        try:
            return float(v.strip())
        except ValueError:
            raise TypeError from None
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise TypeError
    if hint is int:
        if isinstance(v, float) and not v.is_integer():
            raise TypeError
        return int(v)
    return float(v)


def _value(v, hint, default, where: str):
    """The file's value ``v`` for a field of type ``hint`` (current value ``default``) -> the value to set."""
    origin = typing.get_origin(hint)
    if origin in (typing.Union, types.UnionType):
        args = typing.get_args(hint)
        if v is None and type(None) in args:
            return None
        for a in args:
            if a is type(None):
                continue
            try:
                return _value(v, a, default, where)
            except SurgiposeError:
                pass
        raise SurgiposeError(f"{where}: expected {_kind(hint)}, got {v!r}")
    if dataclasses.is_dataclass(hint):
        if not isinstance(v, dict):
            raise SurgiposeError(f"{where}: expected {_kind(hint)}, got {v!r}")
        return apply_mapping(default if isinstance(default, hint) else hint(), v, where)
    try:
        if hint is bool:
            if not isinstance(v, bool):
                raise TypeError
            return v
        if hint in (int, float):
            return _number(v, hint)
        if hint is str:
            if not isinstance(v, str):
                raise TypeError
            return v
        if hint is tuple or origin is tuple:
            if not isinstance(v, (list, tuple)):
                raise TypeError
            args = typing.get_args(hint)
            if args and args[-1] is not Ellipsis:
                if len(v) != len(args):
                    raise TypeError
                return tuple(_number(x, a) for x, a in zip(v, args))
            # a bare tuple: each element the type of the default's elements (ints stay ints)
            el = int if default and all(isinstance(x, int) and not isinstance(x, bool) for x in default) else float
            return tuple(_number(x, el) for x in v)
    except TypeError:
        raise SurgiposeError(f"{where}: expected {_kind(hint)}, got {v!r}") from None
    raise SurgiposeError(f"{where}: fields of type {_kind(hint)} cannot be set from a file")


def apply_mapping(obj, data: dict, where: str = "config"):
    """A copy of the dataclass instance ``obj`` with the fields in ``data`` (nested dataclasses from nested
    mappings, over their current values) set and checked -> new instance.  ``where``: the name errors
    start with (a file, a key path)."""
    if not isinstance(data, dict):
        raise SurgiposeError(f"{where}: expected a mapping of {type(obj).__name__} fields, got {data!r}")
    hints = typing.get_type_hints(type(obj))
    names = [f.name for f in dataclasses.fields(obj) if f.init]
    changes = {}
    for key, v in data.items():
        if key not in names:
            close = difflib.get_close_matches(str(key), names, n=1)
            raise SurgiposeError(f"{where}: unknown key '{key}' ({type(obj).__name__} has no such field"
                                 + (f"; did you mean '{close[0]}'?)" if close else ")"))
        changes[key] = _value(v, hints[key], getattr(obj, key), f"{where}: {key}")
    try:
        return dataclasses.replace(obj, **changes)
    except (TypeError, ValueError) as e:       # a dataclass's own check (__post_init__)
        raise SurgiposeError(f"{where}: {e}") from None


def to_mapping(obj) -> dict:
    """A config dataclass instance -> nested plain mapping (tuples as lists), as a file would hold it."""
    out = {}
    for f in dataclasses.fields(obj):
        v = getattr(obj, f.name)
        out[f.name] = (to_mapping(v) if dataclasses.is_dataclass(v) else
                       list(v) if isinstance(v, tuple) else v)
    return out


def differences(obj, base) -> dict:
    """The fields of ``obj`` that differ from ``base`` (same dataclass), nested -> mapping (empty: none)."""
    out = {}
    for f in dataclasses.fields(obj):
        a, b = getattr(obj, f.name), getattr(base, f.name)
        if dataclasses.is_dataclass(a) and type(a) is type(b):
            d = differences(a, b)
            if d:
                out[f.name] = d
        elif a != b:
            out[f.name] = list(a) if isinstance(a, tuple) else a
    return out


def load_config(path, default):
    """Read the YAML (or JSON) file ``path`` over the dataclass instance ``default`` -> new instance,
    checked by its ``check()`` where it has one; a missing or unreadable file, bad syntax, an unknown key,
    a wrong value or a failed check: a one-line :class:`SurgiposeError` naming the file."""
    return load_options(path, default)[0]


def load_options(path, default, sections: dict | None = None):
    """:func:`load_config` of a file that may also hold ``sections`` ({top-level key: dataclass instance}),
    each a mapping of that dataclass's fields read over it (e.g. ``smooth:`` for the smoother beside the
    tracker's own fields) -> (instance, {key: instance}), each checked as :func:`load_config` checks."""
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as e:
        raise SurgiposeError(f"{path}: cannot read the config file ({e.strerror or e})") from None
    try:
        data = json.loads(text) if path.suffix.lower() == ".json" else yaml.safe_load(text)
    except (ValueError, yaml.YAMLError) as e:
        first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise SurgiposeError(f"{path}: not a valid {'JSON' if path.suffix.lower() == '.json' else 'YAML'} "
                             f"file ({first})") from None
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise SurgiposeError(f"{path}: expected a mapping of {type(default).__name__} fields, got {data!r}")
    data, extra, sections = dict(data), {}, sections or {}
    names = {f.name for f in dataclasses.fields(default)} | set(sections)
    for key in data:                      # a misspelt section is named as such, not as a field
        close = [] if key in names else difflib.get_close_matches(str(key), list(sections), n=1)
        if close:
            raise SurgiposeError(f"{path}: unknown key '{key}' (neither a {type(default).__name__} field nor a "
                                 f"section; did you mean '{close[0]}'?)")
    for key, d in sections.items():
        sub = data.pop(key, None)
        extra[key] = _checked(d if sub is None else apply_mapping(d, sub, f"{path}: {key}"), f"{path}: {key}")
    return _checked(apply_mapping(default, data, str(path)), str(path)), extra


def _checked(cfg, where: str):
    """``cfg`` after its dataclass's own range / choice checks (``check()``, e.g. TrackConfig.check), where it
    has them; a failed one: a one-line error starting with ``where``."""
    if callable(getattr(cfg, "check", None)):
        try:
            cfg.check()
        except ValueError as e:
            raise SurgiposeError(f"{where}: {e}") from None
    return cfg


def field_comments(cls) -> dict:
    """The comments the source of the dataclass ``cls`` writes beside each field: the one on the field's
    line and the comment-only lines under it, up to the next field, and a comment block above it ->
    {field name: {"above": [line, ...], "beside": [line, ...]}} (fields without one left out; {} where
    the source cannot be read).  The comments beside the fields run down beside them (a sentence may go
    on beside the next one), so they are kept as lines, not joined."""
    import inspect
    import io
    import tokenize

    try:
        src = inspect.getsource(cls)
    except (OSError, TypeError):
        return {}
    names = {f.name for f in dataclasses.fields(cls)}
    out, current, above = {}, None, []
    try:
        for tok in tokenize.generate_tokens(io.StringIO(src).readline):
            if tok.type == tokenize.NAME and tok.start[1] == 4:
                current = tok.string if tok.string in names else None   # a field's line, or a method's
                if current is not None:
                    out[current] = {"above": above, "beside": []}
                above = []
            elif tok.type == tokenize.COMMENT:
                text = tok.string.lstrip("#").strip()
                if not text:
                    continue
                if tok.start[1] == 4:          # a comment block at the body's indentation: the next field's
                    above.append(text)
                elif current is not None:
                    out[current]["beside"].append(text)
    except (tokenize.TokenError, IndentationError):
        pass
    return {k: v for k, v in out.items() if v["above"] or v["beside"]}


def dump_yaml(obj, comments: bool = False, sections: dict | None = None) -> str:
    """A config dataclass instance as the YAML text :func:`load_config` reads back (``sections``: {key:
    dataclass instance} after it, as :func:`load_options` reads them); ``comments``: each field with its
    comments from the source (:func:`field_comments`) beside it, as there."""
    if not comments:
        data = {**to_mapping(obj), **{k: to_mapping(v) for k, v in (sections or {}).items()}}
        return yaml.safe_dump(data, sort_keys=False, default_flow_style=None)
    col, lines = 36, []

    def emit(o, indent):
        notes = field_comments(type(o))
        for f in dataclasses.fields(o):
            v = getattr(o, f.name)
            note = notes.get(f.name, {"above": [], "beside": []})
            if dataclasses.is_dataclass(v):
                text = f"{f.name}:"
                notes_f = [f"({type(v).__name__})"] + note["beside"]
            else:
                text = yaml.safe_dump({f.name: list(v) if isinstance(v, tuple) else v}, default_flow_style=True,
                                      width=10 ** 6).strip()[1:-1]          # {name: value} -> name: value
                notes_f = note["beside"]
            lines.extend(" " * indent + "# " + c for c in note["above"])
            head = " " * indent + text
            for i, c in enumerate(notes_f or [None]):
                if c is None:
                    lines.append(head)
                elif i == 0:
                    lines.append(f"{head.ljust(col - 1)} # {c}")
                else:
                    lines.append(f"{'':{col}}# {c}")
            if dataclasses.is_dataclass(v):
                emit(v, indent + 2)

    emit(obj, 0)
    for key, sec in (sections or {}).items():
        lines.append(f"{(key + ':').ljust(col - 1)} # ({type(sec).__name__})")
        emit(sec, 2)
    return "\n".join(lines) + "\n"
