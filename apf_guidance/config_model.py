"""The pydantic model of a YAML section, generated from the frozen dataclass it configures.

``ApfParams``, ``SafetyParams`` and ``NavigationParams`` declare each field's type, default and limits once
(``bounds.Bounds``, ``bounds.OneOf`` in the annotation); :func:`model_of` turns those into a pydantic model
with unknown keys forbidden and every number finite, so the file is validated with pydantic's key-level
messages and the core's own check never disagrees with it. Used by the config loaders only (the pure core
does not import pydantic).
"""

from __future__ import annotations

from typing import Annotated, Any

from pydantic import AfterValidator, BaseModel, ConfigDict, Field, create_model

from .bounds import OneOf, field_specs, split_annotation

_CONFIG = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)


def _in_registry(one_of: OneOf) -> AfterValidator:
    """A name checked against the registry when validated (so a name registered after import counts),
    with pydantic's literal message: "Input should be 'paper' or 'safe'"."""
    def check(value: str) -> str:
        names = one_of.names()
        if value not in names:
            quoted = [repr(n) for n in names]
            listed = quoted[0] if len(quoted) == 1 else f"{', '.join(quoted[:-1])} or {quoted[-1]}"
            raise ValueError(f"Input should be {listed}")
        return value
    return AfterValidator(check)


def pydantic_type(base: Any, bounds: Any = None, one_of: Any = None, optional: bool = False) -> Any:
    """The pydantic annotation of one field: a registry name, or ``Field`` limits for a number."""
    if one_of is not None:
        tp: Any = Annotated[str, _in_registry(one_of)]
    elif bounds is not None:
        limits = {k: v for k, v in (("gt", bounds.gt), ("ge", bounds.ge), ("lt", bounds.lt), ("le", bounds.le))
                  if v is not None}
        tp = Annotated[base, Field(**limits)]
    else:
        tp = base
    return tp | None if optional else tp


def from_annotation(annotation: Any) -> Any:
    """The pydantic annotation of a core annotation (``bounds`` limits inside ``Annotated``, ``| None``)."""
    base, optional, bounds, one_of = split_annotation(annotation)
    return pydantic_type(base, bounds, one_of, optional)


def model_of(cls: type, name: str, defaults: dict[str, Any] | None = None, doc: str | None = None) -> type[BaseModel]:
    """A pydantic model with one optional key per init field of dataclass ``cls``, defaulting to the field's
    default (or ``defaults[key]``); :func:`section_of` turns a validated instance into the dataclass."""
    defaults = defaults or {}
    fields: dict[str, Any] = {}
    for spec in field_specs(cls):
        fields[spec.name] = (pydantic_type(spec.base, spec.bounds, spec.one_of, spec.optional),
                             defaults.get(spec.name, spec.default))
    model = create_model(name, __config__=_CONFIG, __doc__=doc or f"Overrides of {cls.__name__}; omitted keys "
                         "take its defaults.", **fields)
    return model


def section_of(model: BaseModel, cls: type) -> Any:
    """The dataclass value of a validated section model."""
    return cls(**model.model_dump())
