"""flora's one validation system: pydantic v2 schemas, for trial configs and sweep specs alike.

Trial config sections (:mod:`flora.config`) are frozen pydantic dataclasses and sweep specs
(:mod:`sweeps.spec`) pydantic models; both declare each field's type, range and choices next to its help
string (``Field(..., description=...)``), refuse unknown keys, and report the first problem as one line
naming the key by its dotted path, through :func:`error_message` here. What a schema cannot say (checks
across fields, lookups in the env registry, the memory of this machine) runs after it, in the owning
class, and raises the same :class:`~flora.errors.ConfigError`.

The field types below are the lax pydantic ones with two exceptions that keep YAML slips from passing
silently: a boolean is never an integer or a number (``rank: true`` is an error, not 1), and a list of numbers
may also be written ``"0.5,1,2"`` (as ``--set eval.alphas=0.5,1`` arrives from a shell).
"""

from __future__ import annotations

import dataclasses
import types
import typing
from typing import Annotated, Any, Iterator, NamedTuple

from pydantic import BaseModel, BeforeValidator, ConfigDict
from pydantic_core import ErrorDetails

# Config sections: unknown keys are errors, numbers reach string fields as text (a task named 123 is "123"),
# and NaN/inf never pass a range check (NaN compares false with everything).
SECTION = ConfigDict(extra="forbid", allow_inf_nan=False, coerce_numbers_to_str=True)


def _not_a_bool(kind: str) -> Any:
    def check(value: Any) -> Any:
        if isinstance(value, bool):
            raise ValueError(f"expected {kind}, got {value!r}")
        return value
    return BeforeValidator(check)


def _split_commas(value: Any) -> Any:
    if isinstance(value, str):
        return [v.strip() for v in value.split(",") if v.strip()]
    return value


Int = Annotated[int, _not_a_bool("an integer")]
Float = Annotated[float, _not_a_bool("a number")]
FloatList = Annotated[tuple[Float, ...], BeforeValidator(_split_commas)]


def dotted(loc: tuple[int | str, ...], prefix: str = "") -> str:
    """``("adapter", "rank")`` -> ``adapter.rank``; list indices as ``[i]`` (``metrics[1].name``)."""
    out = prefix
    for part in loc:
        out += f"[{part}]" if isinstance(part, int) else (f".{part}" if out else str(part))
    return out


_RANGE = {"greater_than": ("gt", ">"), "greater_than_equal": ("ge", ">="), "less_than": ("lt", "<"),
          "less_than_equal": ("le", "<=")}
_TYPES = {"int_parsing": "an integer", "int_type": "an integer", "int_from_float": "an integer",
          "float_parsing": "a number", "float_type": "a number", "bool_parsing": "a boolean", "bool_type": "a boolean",
          "string_type": "a string", "tuple_type": "a list", "list_type": "a list", "dict_type": "a mapping",
          "dataclass_type": "a mapping", "dataclass_args_type": "a mapping", "model_type": "a mapping",
          "model_attributes_type": "a mapping"}


def error_message(err: ErrorDetails) -> str:
    """One pydantic error as flora words it: ``must be > 0, got 0``, ``expected an integer, got 'eight'``."""
    kind, ctx, got = err["type"], err.get("ctx", {}), err.get("input")
    if kind in ("extra_forbidden", "unexpected_keyword_argument"):
        return "unknown key"
    if kind == "missing":
        return "required key is missing"
    if kind in _RANGE:
        name, sign = _RANGE[kind]
        return f"must be {sign} {ctx[name]}, got {got!r}"
    if kind == "literal_error":
        return f"must be {ctx['expected']}, got {got!r}"
    if kind == "finite_number":
        return f"must be a finite number, got {got!r}"
    if kind in _TYPES:
        return f"expected {_TYPES[kind]}, got {got!r}"
    if kind == "value_error":
        return str(ctx.get("error", err["msg"]))
    return err["msg"]


class FieldDoc(NamedTuple):
    """One documented field: its dotted key, type, default (as YAML would show it) and help string."""

    key: str
    type: str
    default: str
    help: str


def _fields(cls: Any) -> dict[str, Any]:
    if isinstance(cls, type) and issubclass(cls, BaseModel):
        return dict(cls.model_fields)
    return dict(getattr(cls, "__pydantic_fields__", {}))


def _is_schema(tp: Any) -> bool:
    return isinstance(tp, type) and bool(_fields(tp))


def _section(tp: Any) -> Any:
    """The schema class of a section field (``Model`` or ``Model | None``), else None."""
    if _is_schema(tp):
        return tp
    if typing.get_origin(tp) in (typing.Union, types.UnionType):
        inner = [a for a in typing.get_args(tp) if a is not type(None)]
        if len(inner) == 1 and _is_schema(inner[0]):
            return inner[0]
    return None


def _type_name(tp: Any) -> str:
    """How a field's type reads in help: ``int``, ``'lora' | 'full'``, ``list[float]``, ``MetricModel | None``."""
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if origin is Annotated:
        return _type_name(args[0])
    if origin is typing.Literal:
        return " | ".join(repr(a) for a in args)
    if origin in (typing.Union, types.UnionType):
        return " | ".join("None" if a is type(None) else _type_name(a) for a in args)
    if origin in (list, tuple):
        return f"list[{_type_name(args[0])}]"
    if origin is dict:
        return "mapping"
    if tp is Any:
        return "any"
    return tp.__name__ if isinstance(tp, type) else str(tp)


_SIGNS = {"gt": ">", "ge": ">=", "lt": "<", "le": "<="}


def _range(info: Any) -> str:
    """The declared bounds of a field as text: ``> 0``, ``in [0, 1]``, ``in [0.5, 1)``; '' when unbounded."""
    low: tuple[str, Any] | None = None
    high: tuple[str, Any] | None = None
    for m in info.metadata:
        for attr, is_low in (("gt", True), ("ge", True), ("lt", False), ("le", False)):
            v = getattr(m, attr, None)
            if v is not None:
                if is_low:
                    low = (attr, v)
                else:
                    high = (attr, v)
    if low and high:
        return f"in {'(' if low[0] == 'gt' else '['}{low[1]}, {high[1]}{')' if high[0] == 'lt' else ']'}"
    one = low or high
    return f"{_SIGNS[one[0]]} {one[1]}" if one else ""


def _default(info: Any) -> str:
    if info.default_factory is not None:
        value = info.default_factory()
        return "" if dataclasses.is_dataclass(value) or isinstance(value, BaseModel) else repr(value)
    if info.is_required():
        return "(required)"
    return repr(list(info.default)) if isinstance(info.default, tuple) else repr(info.default)


def field_docs(cls: Any, prefix: str = "") -> Iterator[FieldDoc]:
    """Every leaf field of a pydantic dataclass or model, sections expanded, in declaration order."""
    for name, info in _fields(cls).items():
        tp = info.annotation
        section = _section(tp)
        if section is not None:
            optional = "" if section is tp else " (optional)"
            yield FieldDoc(f"{prefix}{name}", "section", "", (info.description or "") + optional)
            yield from field_docs(section, f"{prefix}{name}.")
        else:
            bounds = _range(info)
            kind = f"{_type_name(tp)} {bounds}" if bounds else _type_name(tp)
            yield FieldDoc(f"{prefix}{name}", kind, _default(info), info.description or "")


def keys_at(cls: Any, parts: list[str]) -> list[str]:
    """The keys a section accepts, found by walking ``parts`` down from ``cls`` (for 'valid keys here are')."""
    for part in parts:
        info = _fields(cls).get(part)
        if info is None or _section(info.annotation) is None:
            return []
        cls = _section(info.annotation)
    return sorted(_fields(cls))
