"""Command lines generated from a job's pydantic model, so a flag and the field it fills cannot drift.

Each field becomes ``--field-name`` (``seed_layout`` → ``--seed-layout``) with the field's type: a
list takes several values, a ``Literal`` its choices, a bool ``--x`` / ``--no-x``. A mapping field
has a flag of its own spelling (:class:`MappingFlag`: ``--set SECTION.KEY=JSON``, repeated). Every
flag defaults to None, so only what was given reaches the model and the rest keeps the model's
default (or a deployment's value); the model then validates all of it together, and a bad value
is one line. :func:`flow_signature` gives a flow the same fields as keyword parameters, which is
what Prefect validates a run's parameters against and publishes as a deployment's schema.
"""

from __future__ import annotations

import argparse
import inspect
import types
from collections.abc import Callable, Mapping
from typing import Annotated, Any, Literal, Union, get_args, get_origin

from pydantic import BaseModel, Field
from pydantic.fields import FieldInfo


class MappingFlag:
    """The flag of a mapping field: repeated ``--flag ITEM``, the items parsed into the mapping."""

    def __init__(self, flag: str, metavar: str, help: str, parse: Callable[[list[str]], dict[str, Any]]) -> None:
        self.flag, self.metavar, self.help, self.parse = flag, metavar, help, parse


def _unwrap(annotation: Any) -> Any:
    """The type under ``Annotated[...]`` and ``X | None``."""
    while True:
        if get_origin(annotation) is Annotated:
            annotation = get_args(annotation)[0]
        elif get_origin(annotation) in (Union, types.UnionType):
            args = [a for a in get_args(annotation) if a is not type(None)]
            if len(args) != 1:
                return annotation
            annotation = args[0]
        else:
            return annotation


def field_argument(name: str, field: FieldInfo, model: str = "the model") -> tuple[str, dict[str, Any]]:
    """The argparse flag and keywords of one field of ``model`` (named in errors)."""
    annotation = _unwrap(field.annotation)
    default = None if field.is_required() else field.get_default(call_default_factory=True)
    shown = (
        "(required)"
        if field.is_required()
        else ""
        if default is None or default == {}
        else f"(default: {_shown(default)})"
    )
    help_text = " ".join(part for part in (field.description, shown) if part) or None
    keywords: dict[str, Any] = {"dest": name, "default": None, "help": help_text}
    if annotation is bool:  # --record-episode / --no-record-episode; neither: the deployment's value
        keywords.update(action=argparse.BooleanOptionalAction)
    elif get_origin(annotation) is list:
        item = _unwrap(get_args(annotation)[0])
        keywords.update(
            nargs="+", type=_scalar(item, f"{model}.{name}")
        )  # names are checked by the model (aliases, groups)
    elif get_origin(annotation) is Literal:
        keywords.update(choices=list(get_args(annotation)))
    else:
        keywords.update(type=_scalar(annotation, f"{model}.{name}"))
    return f"--{name.replace('_', '-')}", keywords


def _scalar(annotation: Any, name: str) -> type:
    if get_origin(annotation) is Literal:
        return str
    if annotation in (int, float, str):
        return annotation
    raise TypeError(f"{name}: no command-line form for {annotation!r}; give it a MappingFlag")


def _shown(default: Any) -> str:
    return " ".join(str(v) for v in default) if isinstance(default, list) else str(default)


def add_model_flags(
    parser: argparse.ArgumentParser,
    model: type[BaseModel],
    mapping_flags: Mapping[str, MappingFlag] | None = None,
    *,
    types: Mapping[str, Callable[[str], Any]] | None = None,
    aliases: Mapping[str, str] | None = None,
    skip: tuple[str, ...] = (),
) -> None:
    """One flag per field of ``model``: ``types`` gives a field's values an argparse type of its
    own (a bound argparse says in its own words), ``aliases`` a second spelling of a flag."""
    mapping_flags, types, aliases = mapping_flags or {}, types or {}, aliases or {}
    fields = sorted(model.model_fields.items(), key=lambda item: not item[1].is_required())  # required first
    for name, field in fields:
        if name in skip:
            continue
        if name in mapping_flags:
            spec = mapping_flags[name]
            parser.add_argument(spec.flag, action="append", dest=name, metavar=spec.metavar, help=spec.help)
            continue
        flag, keywords = field_argument(name, field, model.__name__)
        if name in types:
            keywords["type"] = types[name]
        parser.add_argument(flag, *([aliases[name]] if name in aliases else []), **keywords)


def given_fields(
    args: argparse.Namespace, model: type[BaseModel], mapping_flags: Mapping[str, MappingFlag] | None = None
) -> dict[str, Any]:
    """The fields of ``model`` a command line gave, mapping flags parsed into their mappings."""
    mapping_flags = mapping_flags or {}
    given: dict[str, Any] = {}
    for name in model.model_fields:
        value = getattr(args, name, None)
        if value is not None:
            given[name] = mapping_flags[name].parse(value) if name in mapping_flags else value
    return given


def flow_signature(model: type[BaseModel]) -> inspect.Signature:
    """One keyword parameter per field of ``model``, with the field's type, constraints,
    description and default: what Prefect reads to validate a run's parameters and to publish a
    deployment's parameter schema. Each field is its own flow parameter, so ``prefect deployment
    run cabi/smoke --param seeds='[0, 1]'`` changes only the seeds."""
    parameters = []
    for name, field in model.model_fields.items():
        metadata = [*field.metadata, *([Field(description=field.description)] if field.description else [])]
        annotation = Annotated[(field.annotation, *metadata)] if metadata else field.annotation
        parameters.append(
            inspect.Parameter(
                name,
                inspect.Parameter.KEYWORD_ONLY,
                annotation=annotation,
                default=field.get_default(call_default_factory=True),
            )
        )
    return inspect.Signature(parameters)
