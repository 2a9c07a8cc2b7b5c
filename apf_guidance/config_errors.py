"""One formatter for pydantic validation errors of every config file: one line per problem, naming the
file, the key path and the fix, e.g.::

    configs/x.yaml: params.v_max_mps: Input should be greater than 0 (got -1)
    configs/x.yaml: params.vmax: unknown key; did you mean 'v_max_mps'? (known: a_max_mps2, beta, ...)
    configs/x.yaml: emulator.loss: Input should be less than or equal to 1 (got 2)

Used by the scenario loader, the node's ``guidance:`` section and the emulator's ``emulator:`` section.
"""

from __future__ import annotations

import difflib
import types
from collections.abc import Mapping
from typing import Annotated, Any, Union, get_args, get_origin

from pydantic import BaseModel, ValidationError


def _known_keys(model: type[BaseModel] | None, path: list[Any]) -> list[str] | None:
    """The keys the model accepts at ``path`` (a loc without its last part), or None if it cannot tell."""
    tp: Any = model
    for part in path:
        tp = _step(tp, part)
        if tp is None:
            return None
    tp = _unwrap(tp)
    if isinstance(tp, type) and issubclass(tp, BaseModel):
        return sorted(tp.model_fields)
    return None


def _unwrap(tp: Any) -> Any:
    while get_origin(tp) is Annotated:
        tp = get_args(tp)[0]
    if get_origin(tp) in (Union, types.UnionType):
        args = [a for a in get_args(tp) if a is not type(None)]
        if len(args) == 1:
            return _unwrap(args[0])
    return tp


def _step(tp: Any, part: Any) -> Any:
    tp = _unwrap(tp)
    if isinstance(tp, type) and issubclass(tp, BaseModel):
        f = tp.model_fields.get(part) if isinstance(part, str) else None
        return f.annotation if f is not None else None
    origin = get_origin(tp)
    if origin is list and isinstance(part, int):
        return get_args(tp)[0]
    if origin is dict and isinstance(part, str):
        return get_args(tp)[1]
    if origin in (Union, types.UnionType):   # a union member, named by its tag or its class in the loc
        for member in get_args(tp):
            member = _unwrap(member)
            if isinstance(member, type) and issubclass(member, BaseModel):
                kind = member.model_fields.get("kind")
                tag = get_args(kind.annotation) if kind is not None else ()
                if part == member.__name__ or part in tag:
                    return member
    return None


def _value_at(data: Any, path: list[Any]) -> Any:
    for part in path:
        if isinstance(data, Mapping) and part in data:
            data = data[part]
        elif isinstance(data, list) and isinstance(part, int) and 0 <= part < len(data):
            data = data[part]
        else:
            return None
    return data


def format_errors(err: ValidationError, source: str, *, prefix: str = "", model: type[BaseModel] | None = None,
                  data: Any = None, union_labels: Mapping[str, type] | None = None) -> str:
    """The lines of ``err``: ``{source}: {prefix}{key.path}: {what is wrong and how to fix it}``.

    ``model`` (the validated model) lets an unknown key name its closest known key; ``data`` (the raw input)
    with ``union_labels`` (pydantic's label of a union branch -> the input type it applies to) keeps only
    the errors of the branch the input chose and drops the label from the path, so the path is the file's.
    """
    labels = union_labels or {}
    lines: list[str] = []
    for e in err.errors():
        parts = list(e["loc"])
        skip = False
        for k, part in enumerate(parts):
            if isinstance(part, str) and part in labels:
                value = _value_at(data, parts[:k])
                skip = value is not None and not isinstance(value, labels[part])
                del parts[k]
                break
        if skip:
            continue
        msg = e["msg"].removeprefix("Value error, ")
        if not parts:  # a check of the whole section: the scenario's start with the key path themselves
            lines.append(f"{source}: {prefix.rstrip('.') + ': ' if prefix else ''}{msg}")
            continue
        kind, got = e["type"], e.get("input")
        if kind == "extra_forbidden":
            msg = _unknown_key(str(parts[-1]), _known_keys(model, parts[:-1]))
        elif kind == "missing" and isinstance(parts[-1], int):
            msg = f"too few values: item {parts[-1]} is missing (e.g. [north, east, down])"
        elif kind == "missing":
            msg = "required key is missing: add it"
        elif not isinstance(got, dict | list):
            msg = f"{msg} (got {got!r})"
        lines.append(f"{source}: {prefix}{'.'.join(str(p) for p in parts)}: {msg}")
    return "\n".join(lines)


def _unknown_key(key: str, known: list[str] | None) -> str:
    if not known:
        return "unknown key: remove it or check its spelling against the config reference"
    close = difflib.get_close_matches(key, known, n=1, cutoff=0.6)
    hint = f"did you mean {close[0]!r}? " if close else ""
    return f"unknown key; {hint}(known: {', '.join(known)})"
