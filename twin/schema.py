"""Typed schemas on msgspec, shared by the scenario files (:mod:`twin.scenario`) and the wire messages
(``bridge.messages``): strict conversion, and error messages that name the field and show the value.

msgspec's :class:`msgspec.ValidationError` says what was expected and where (``Expected `float` <= 90.0
- at `$.last_slot.battery_kw```) but not which value it got, and names a mapping's entries ``$[...]``.
:func:`explain` turns such an error into one sentence in cotwin's style,
``last_slot.battery_kw must be a number in [-1e+05, 1e+05], got 1e+308``: the path in dotted form, the
expectation read from the schema itself (so the message cannot drift from the rule), and the offending
value, shortened. It runs only on the error path.
"""

from __future__ import annotations

import functools
import json
import math
import re
from typing import Any

import msgspec
from msgspec import inspect as mi

__all__ = ["explain", "short", "read_loosely", "describe", "PATTERN_NAMES", "STRUCT_NAMES", "BigLiteral"]

#: plain-language names of the string patterns the schemas use (pattern -> description)
PATTERN_NAMES: dict[str, str] = {}
#: plain-language names of struct types where "an object" says too little (class -> description)
STRUCT_NAMES: dict[type, str] = {}

_AT = re.compile(r"^(?P<what>.*?)(?: - at `(?P<path>[^`]*)`(?: in `(?P<outer>[^`]*)`)?)?$", re.S)
_SEGMENT = re.compile(r"\.([^.\[\]]+)|\[(\d+|\.\.\.)\]")
_FIELD = re.compile(r"field `([^`]*)`")
_MAX_SHOWN = 48
_MAX_SCAN = 256  # entries of a mapping tried when its failing entry is looked for


class BigLiteral(str):
    """A number literal that Python would not read exactly (an integer of thousands of digits, 1e999, NaN),
    kept as its text so that an error message can show it."""

    def __repr__(self) -> str:
        s = str(self)
        if len(s) > _MAX_SHOWN:
            return f"{s[:12]}...{s[-6:]} ({len(s)} characters)"
        return s


def short(value: Any) -> str:
    """``repr`` of a value, cut to about 48 characters (integers of any length included)."""
    if isinstance(value, bool) or value is None:
        return {True: "true", False: "false", None: "null"}[value]
    if isinstance(value, int) and not isinstance(value, bool):
        if value.bit_length() > 150:
            try:
                return f"an integer of {len(str(abs(value)))} digits"
            except ValueError:  # beyond Python's str conversion limit
                return f"an integer of about {int(value.bit_length() * math.log10(2)) + 1} digits"
        return str(value)
    if isinstance(value, BigLiteral):
        return repr(value)
    try:
        s = repr(value)
    except ValueError:  # e.g. an integer beyond the str conversion limit nested in a container
        return f"a {type(value).__name__}"
    return s if len(s) <= _MAX_SHOWN else s[: _MAX_SHOWN - 3] + "..."


def _lit_int(text: str):
    return int(text) if len(text) <= 40 else BigLiteral(text)


def _lit_float(text: str):
    x = float(text)
    return x if math.isfinite(x) else BigLiteral(text)


def read_loosely(payload: bytes | str) -> Any:
    """The JSON payload as Python objects, for error messages only: numbers Python would not read
    exactly stay text (:class:`BigLiteral`); ``None`` if it is not JSON at all."""
    try:
        text = payload if isinstance(payload, str) else bytes(payload).decode("utf-8")
        return json.loads(text, parse_int=_lit_int, parse_float=_lit_float, parse_constant=BigLiteral)
    except (ValueError, RecursionError, TypeError):
        return None


# ---------------------------------------------------------------------------------------------
def _fmt(x) -> str:
    """A bound as people write it: 4294967295 (an integer's bound in full), 0.5, 1e+12."""
    if isinstance(x, int) and abs(x) < 1e16:
        return str(x)
    if float(x).is_integer() and abs(x) < 1e10:
        return str(int(x))
    return f"{x:g}"


def _number(t) -> str:
    lo = t.ge if t.ge is not None else t.gt
    hi = t.le if t.le is not None else t.lt
    if lo is not None and hi is not None:
        left, right = ("[" if t.ge is not None else "("), ("]" if t.le is not None else ")")
        return f" in {left}{_fmt(lo)}, {_fmt(hi)}{right}"
    if lo is not None:
        return f" {'>=' if t.ge is not None else '>'} {_fmt(lo)}"
    if hi is not None:
        return f" {'<=' if t.le is not None else '<'} {_fmt(hi)}"
    return ""


def _length(t, noun: str) -> str:
    a, b = t.min_length, t.max_length
    if a is not None and b is not None:
        return f" of {a} {noun}" if a == b else f" of {a}..{b} {noun}"
    if a is not None:
        return f" of at least {a} {noun}"
    if b is not None:
        return f" of at most {b} {noun}"
    return ""


def describe(t, depth: int = 0) -> str:
    """What a value of the msgspec type ``t`` (a :mod:`msgspec.inspect` type) must be, in words."""
    if isinstance(t, mi.FloatType):
        return "a number" + _number(t)
    if isinstance(t, mi.IntType):
        return "an integer" + _number(t)
    if isinstance(t, mi.BoolType):
        return "true or false"
    if isinstance(t, mi.NoneType):
        return "null"
    if isinstance(t, mi.StrType):
        if t.pattern is not None:
            return PATTERN_NAMES.get(t.pattern, f"a string matching {t.pattern}")
        return "a string" + _length(t, "characters")
    if isinstance(t, mi.LiteralType):
        return f"one of {list(t.values)}"
    if isinstance(t, mi.DateType):
        return "a date YYYY-MM-DD"
    if isinstance(t, mi.DateTimeType):
        return "a date-time"
    if isinstance(t, (mi.ListType, mi.VarTupleType, mi.SetType, mi.FrozenSetType)):
        if depth >= 2:
            return "a list"
        return f"a list{_length(t, 'values')} of {_plural(describe(t.item_type, depth + 1))}"
    if isinstance(t, mi.TupleType):
        return f"a list of {len(t.item_types)} values [{', '.join(describe(x, depth + 1) for x in t.item_types)}]"
    if isinstance(t, mi.DictType):
        return "an object" + (_length(t, "entries") if depth < 2 else "")
    if isinstance(t, (mi.StructType, mi.DataclassType, mi.TypedDictType)):
        return STRUCT_NAMES.get(getattr(t, "cls", None), "an object")
    if isinstance(t, mi.UnionType):  # containers in a union are named, not unfolded
        return " or ".join(describe(x, 1 if depth == 0 else 2) for x in t.types)
    if isinstance(t, mi.AnyType):
        return "any JSON value"
    return type(t).__name__


def _plural(text: str) -> str:
    for a, b in (("a number", "numbers"), ("an integer", "integers"), ("a string", "strings"),
                 ("a list", "lists"), ("an object", "objects"), ("a date ", "dates "), ("null", "null")):
        if text.startswith(a):
            return b + text[len(a):]
    return text


# ---------------------------------------------------------------------------------------------
def _segments(path: str | None) -> list:
    if not path or path == "$":
        return []
    return [int(i) if i and i != "..." else (i if i else name) for name, i in _SEGMENT.findall(path[1:])]


def _render(segments: list) -> str:
    out = ""
    for s in segments:
        out += f"[{s}]" if isinstance(s, int) or s == "..." else (f".{s}" if out else str(s))
    return out


def _pick(t, value):
    """The member of a union that ``value`` is meant for (by its JSON shape)."""
    if not isinstance(t, mi.UnionType):
        return t
    want = {dict: (mi.StructType, mi.DictType, mi.DataclassType, mi.TypedDictType), list: (mi.ListType, mi.TupleType,
            mi.VarTupleType)}
    for pytype, kinds in want.items():
        if isinstance(value, pytype):
            for m in t.types:
                if isinstance(m, kinds):
                    if isinstance(m, mi.StructType) and m.tag_field and isinstance(value, dict):
                        tag = value.get(m.tag_field)
                        tagged = [x for x in t.types if isinstance(x, mi.StructType) and x.tag == tag]
                        return tagged[0] if tagged else m
                    return m
    return t


def _fields(t) -> dict:
    return {f.encode_name: f for f in getattr(t, "fields", ())}


def _child(t, value, seg):
    """Type and value one step down the path (``seg`` a field name, an index, or '...' for a mapping entry)."""
    t = _pick(t, value)
    if seg == "...":  # a mapping entry that failed: find it (among its first entries: the error path is bounded)
        vt = t.value_type if isinstance(t, mi.DictType) else mi.AnyType()
        if isinstance(value, dict):
            for k, v in list(value.items())[:_MAX_SCAN]:
                if not _fits(v, vt):
                    return vt, v, k
        return vt, None, "..."
    if isinstance(seg, int):
        item = None
        if isinstance(t, (mi.ListType, mi.VarTupleType)):
            item = t.item_type
        elif isinstance(t, mi.TupleType) and seg < len(t.item_types):
            item = t.item_types[seg]
        v = value[seg] if isinstance(value, list) and seg < len(value) else None
        return item, v, seg
    f = _fields(t).get(seg)
    v = value.get(seg) if isinstance(value, dict) else None
    if f is None and getattr(t, "tag_field", None) == seg:
        return mi.LiteralType(values=(t.tag,)), v, seg
    return (f.type if f is not None else None), v, seg


def _fits(value, t) -> bool:
    """Whether ``value`` (read loosely from JSON) is valid for the inspected type ``t``: through a JSON decoder
    of ``t`` built once (``msgspec.convert`` re-reads a large union type on every call: milliseconds)."""
    if _has_literal(value):
        return False  # a number Python could not read exactly fits no number type
    try:
        _decoder(t).decode(msgspec.json.encode(value))
        return True
    except (msgspec.ValidationError, msgspec.DecodeError, TypeError, ValueError, OverflowError, RecursionError):
        return False


def _has_literal(value, depth: int = 0) -> bool:
    if isinstance(value, BigLiteral):
        return True
    if depth > 16:
        return False
    if isinstance(value, dict):
        return any(_has_literal(v, depth + 1) for v in value.values())
    if isinstance(value, list):
        return any(_has_literal(v, depth + 1) for v in value)
    return False


_DECODERS: dict[int, tuple] = {}


def _decoder(t) -> msgspec.json.Decoder:
    hit = _DECODERS.get(id(t))
    if hit is None or hit[0] is not t:
        if len(_DECODERS) > 512:
            _DECODERS.clear()
        hit = _DECODERS[id(t)] = (t, msgspec.json.Decoder(_annotation(t)))  # t kept alive: its id stays its own
    return hit[1]


@functools.lru_cache(maxsize=64)
def _info(root):
    """The inspected type of a schema root, once (its parts are then the same objects every time)."""
    return mi.type_info(root)


def _meta(t, keys) -> dict:
    return {k: getattr(t, k) for k in keys if getattr(t, k, None) is not None}


def _annotation(t):
    """A type annotation for the inspected type ``t`` (enough to tell which entry of a mapping fails)."""
    from typing import Annotated, Literal, Union

    def wrap(py, keys):
        kw = _meta(t, keys)
        return Annotated[py, msgspec.Meta(**kw)] if kw else py

    if isinstance(t, mi.FloatType):
        return wrap(float, ("ge", "le", "gt", "lt"))
    if isinstance(t, mi.IntType):
        return wrap(int, ("ge", "le", "gt", "lt"))
    if isinstance(t, mi.StrType):
        return wrap(str, ("pattern", "min_length", "max_length"))
    if isinstance(t, mi.BoolType):
        return bool
    if isinstance(t, mi.NoneType):
        return type(None)
    if isinstance(t, mi.LiteralType):
        return Literal[t.values]
    if isinstance(t, (mi.ListType, mi.VarTupleType)):
        return wrap(list[_annotation(t.item_type)], ("min_length", "max_length"))
    if isinstance(t, mi.DictType):
        return wrap(dict[_annotation(t.key_type), _annotation(t.value_type)], ("min_length", "max_length"))
    if isinstance(t, mi.UnionType):
        return Union[tuple(_annotation(x) for x in t.types)]  # noqa: UP007 - built at run time
    if isinstance(t, (mi.StructType, mi.DataclassType)):
        return t.cls
    return Any


def explain(exc: msgspec.ValidationError, data: Any, root: Any, *, names: dict | None = None) -> tuple[str, str]:
    """``(field, sentence)`` for a validation error of ``data`` against the type ``root``.

    ``field`` is the dotted path of the offending field ("" for the whole payload); ``sentence`` names
    it, says what it must be and shows the value it holds. ``names`` maps a struct class to the label of
    its table in messages (e.g. ``{BatteryTable: "[battery]"}``), used for unknown and missing fields.
    """
    text = str(exc)
    m = _AT.match(text)
    what, path, outer = m.group("what"), m.group("path"), m.group("outer")
    key_error = path == "key" and outer is not None
    segs = _segments(outer if key_error else path)
    t, v = _info(root), data
    resolved = []
    for seg in segs:
        t, v, name = _child(t, v, seg)
        resolved.append(name)
        if t is None:
            break
    where = _render(resolved)
    if key_error:
        t = _pick(t, v)
        bad = ""
        if isinstance(v, dict) and isinstance(t, mi.DictType):
            keys = [k for k in list(v)[:_MAX_SCAN] if not _fits(k, t.key_type)]
            bad = f", got {short(keys[0])}" if keys else ""
        kt = describe(t.key_type) if isinstance(t, mi.DictType) else "valid keys"
        return where, f"{where or 'the payload'} has a key that is not {kt}{bad}"
    if what.startswith("Object missing required field"):
        name = _FIELD.search(what).group(1)
        full = f"{where}.{name}" if where else name
        return full, f"{full} is missing"
    if what.startswith("Object contains unknown field"):
        name = _FIELD.search(what).group(1)
        t = _pick(t, v)
        known = sorted(_fields(t))
        label = (names or {}).get(getattr(t, "cls", None)) or (where or "the top level")
        full = f"{where}.{name}" if where else name
        value = v.get(name) if isinstance(v, dict) else None
        return full, (f"unknown field {name!r} in {label} (value {short(value)}; known here: {', '.join(known)})")
    if t is None:
        return where, f"{where or 'the payload'}: {what}"
    t = _pick(t, v) if not isinstance(v, (int, float, str, bool)) and v is not None else t
    rule = describe(t)
    if len(rule) > 160:  # a deep union: name its containers without unfolding them
        rule = describe(t, 2)
    return where, f"{where or 'the payload'} must be {rule}, got {short(v)}"
