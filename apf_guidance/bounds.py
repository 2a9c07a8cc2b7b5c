"""Declared limits of a config dataclass field, checked in the pure core and turned into the YAML schema.

A gain or margin is declared once, on its dataclass field::

    k_att: Annotated[float, Bounds(ge=0)] = 10.0
    variant: Annotated[str, OneOf(goal_factor_names)] = "improved"

:func:`check_fields` validates an instance (``__post_init__`` of ``ApfParams``, ``SafetyParams``,
``NavigationParams``) without pydantic; ``config_model.model_of`` builds the pydantic model of the YAML
section from the same annotations, so the core and the config file can never disagree on a limit.
Every number is also required to be finite.
"""

from __future__ import annotations

import math
import types
from collections.abc import Callable
from dataclasses import dataclass, fields
from functools import cache
from typing import Annotated, Any, Union, get_args, get_origin, get_type_hints


@dataclass(frozen=True)
class Bounds:
    """Inclusive (``ge``/``le``) or strict (``gt``/``lt``) numeric limits."""

    gt: float | None = None
    ge: float | None = None
    lt: float | None = None
    le: float | None = None

    def problem(self, value: float) -> str | None:
        """What is wrong with ``value`` (None: nothing), in pydantic's words."""
        if self.gt is not None and not value > self.gt:
            return f"must be greater than {self.gt:g}"
        if self.ge is not None and not value >= self.ge:
            return f"must be greater than or equal to {self.ge:g}"
        if self.lt is not None and not value < self.lt:
            return f"must be less than {self.lt:g}"
        if self.le is not None and not value <= self.le:
            return f"must be less than or equal to {self.le:g}"
        return None


@dataclass(frozen=True)
class OneOf:
    """A name from a registry; ``names`` is called when needed, so a registry may import the dataclass."""

    names: Callable[[], tuple[str, ...]]


Positive = Annotated[float, Bounds(gt=0)]
NonNegative = Annotated[float, Bounds(ge=0)]
Fraction = Annotated[float, Bounds(gt=0, le=1)]


@dataclass(frozen=True)
class FieldSpec:
    """One dataclass field as the checker and the schema see it."""

    name: str
    base: Any                 # float, int, bool, str (the annotation without limits and None)
    optional: bool            # None allowed
    bounds: Bounds | None
    one_of: OneOf | None
    default: Any


def split_annotation(annotation: Any) -> tuple[Any, bool, Bounds | None, OneOf | None]:
    """``(base type, None allowed, Bounds, OneOf)`` of an annotation like ``Annotated[float, Bounds(gt=0)] | None``."""
    optional = False
    origin = get_origin(annotation)
    if origin in (Union, types.UnionType):
        args = [a for a in get_args(annotation) if a is not type(None)]
        optional = len(args) < len(get_args(annotation))
        if len(args) != 1:
            raise TypeError(f"unsupported field annotation {annotation!r}")
        annotation = args[0]
    bounds = one_of = None
    if get_origin(annotation) is Annotated:
        base, *meta = get_args(annotation)
        bounds = next((m for m in meta if isinstance(m, Bounds)), None)
        one_of = next((m for m in meta if isinstance(m, OneOf)), None)
        annotation = base
    return annotation, optional, bounds, one_of


@cache
def field_specs(cls: type) -> tuple[FieldSpec, ...]:
    """The init fields of dataclass ``cls`` with their limits (annotations resolved once)."""
    hints = get_type_hints(cls, include_extras=True)
    out = []
    for f in fields(cls):
        if not f.init:
            continue
        base, optional, bounds, one_of = split_annotation(hints[f.name])
        out.append(FieldSpec(f.name, base, optional, bounds, one_of, f.default))
    return tuple(out)


def check_fields(obj: Any) -> None:
    """Raise ValueError naming ``Class.field`` for the first value outside its declared limits."""
    cls = type(obj)
    for spec in field_specs(cls):
        value = getattr(obj, spec.name)
        where = f"{cls.__name__}.{spec.name}"
        if value is None:
            if not spec.optional:
                raise ValueError(f"{where} must be given, got None")
            continue
        if spec.base is bool:
            if not isinstance(value, bool):
                raise ValueError(f"{where} must be true or false, got {value!r}")
        elif spec.base is int:
            if isinstance(value, bool) or not isinstance(value, int):
                raise ValueError(f"{where} must be an integer, got {value!r}")
        elif spec.base is float:
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
                raise ValueError(f"{where} must be a finite number, got {value!r}")
        if spec.bounds is not None and (problem := spec.bounds.problem(value)):
            raise ValueError(f"{where} {problem}, got {value!r}")
        if spec.one_of is not None and value not in (names := spec.one_of.names()):
            raise ValueError(f"{where} must be one of {names}, got {value!r}")


__all__ = ["Bounds", "OneOf", "Positive", "NonNegative", "Fraction", "FieldSpec", "field_specs", "check_fields",
           "split_annotation"]
