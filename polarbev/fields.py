"""Values of dataclass fields by their declared types: text parsed into them (``--set``), values checked
against them (the config dataclasses' ``__post_init__``, :meth:`polarbev.config.PolarBEVConfig.from_dict`).

The types the configuration uses: ``bool``, ``int``, ``float`` (finite), ``str``, ``None``, unions of
those (``float | None``), ``Literal[...]`` choices, tuples (``tuple[float, float]``, ``tuple[int, ...]``),
nested dataclasses, and ``Any`` (accepted as is). Every failure is a ``ValueError`` saying what was
expected and what was found; :func:`check_fields` adds the field's name.
"""

from __future__ import annotations

import dataclasses
import difflib
import functools
import math
import types
import typing
from typing import Any, Literal, Union

from polarbev.errors import OptionError

TRUE_WORDS = ("true", "1")
FALSE_WORDS = ("false", "0")
NONE_WORDS = ("none", "null")


@functools.cache
def field_types(cls: type) -> dict[str, Any]:
    """Field name -> declared type of the dataclass ``cls`` (its annotations resolved)."""
    hints = typing.get_type_hints(cls)
    return {item.name: hints[item.name] for item in dataclasses.fields(cls)}


def _alternatives(annotation: Any) -> tuple[Any, ...] | None:
    """The members of a union type (``X | Y`` or ``Optional[X]``), None for any other type."""
    origin = typing.get_origin(annotation)
    if origin is Union or (hasattr(types, "UnionType") and origin is types.UnionType):
        return typing.get_args(annotation)
    return None


def _tuple_items(annotation: Any) -> tuple[Any, ...] | None:
    """The item types of a tuple type, ``(T, Ellipsis)`` for ``tuple[T, ...]``; None for another type."""
    if typing.get_origin(annotation) is not tuple:
        return None
    return typing.get_args(annotation)


def describe(annotation: Any, text: bool = False) -> str:
    """The values of ``annotation`` in words (``text``: as the command line writes them)."""
    if annotation is bool:
        return "a boolean (true, false, 1 or 0)" if text else "a boolean (True or False)"
    if annotation is int:
        return "an integer"
    if annotation is float:
        return "a finite number"
    if annotation is str:
        return "a string"
    if annotation is type(None):
        return "none" if text else "None"
    if typing.get_origin(annotation) is Literal:
        return "one of " + ", ".join(str(choice) if text else repr(choice) for choice in typing.get_args(annotation))
    alternatives = _alternatives(annotation)
    if alternatives is not None:
        return " or ".join(describe(member, text) for member in alternatives)
    items = _tuple_items(annotation)
    if items is not None:
        tuple_of = "a comma-separated tuple" if text else "a tuple"
        if len(items) == 2 and items[1] is Ellipsis:
            return f"{tuple_of} of {_plural(describe(items[0], text))}"
        if len(set(items)) == 1:
            return f"{tuple_of} of {len(items)} {_plural(describe(items[0], text))}"
        return f"{tuple_of} (" + ", ".join(describe(item, text) for item in items) + ")"
    return getattr(annotation, "__name__", str(annotation))


def _plural(description: str) -> str:
    """``a finite number`` -> ``finite numbers``, ``an integer`` -> ``integers``."""
    word = description.split(" ", 1)[1] if description.startswith(("a ", "an ")) else description
    return f"{word}s"


def parse_text(annotation: Any, text: str) -> Any:
    """The value of type ``annotation`` that ``text`` spells: booleans ``true/false/1/0`` (any case), numbers,
    ``none``/``null`` for None, a Literal's choice, tuples as ``(1, 2)``, ``[1, 2]`` or ``1,2``.

    Raises:
        ValueError: ``text`` spells no value of the type; the message names the type and the text.
    """
    if annotation is Any or annotation is str:
        return text
    word = text.strip().lower()
    if annotation is bool and word in TRUE_WORDS + FALSE_WORDS:
        return word in TRUE_WORDS
    if annotation is type(None) and word in NONE_WORDS:
        return None
    if annotation in (int, float):
        try:
            value = annotation(text)
        except ValueError:
            value = None
        if value is not None and math.isfinite(value):
            return value
    if typing.get_origin(annotation) is Literal:
        for choice in typing.get_args(annotation):
            if text.strip() == str(choice):
                return choice
    alternatives = _alternatives(annotation)
    if alternatives is not None:
        # None first: "none" is None, not the string "none", for ``str | None``
        for member in sorted(alternatives, key=lambda member: member is not type(None)):
            try:
                return parse_text(member, text)
            except ValueError:
                continue
    items = _tuple_items(annotation)
    if items is not None:
        return _parse_tuple(annotation, items, text)
    raise ValueError(f"expected {describe(annotation, text=True)}, got {text!r}")


def _parse_tuple(annotation: Any, items: tuple[Any, ...], text: str) -> tuple[Any, ...]:
    body = text.strip()
    if body[:1] + body[-1:] in ("()", "[]"):
        body = body[1:-1]
    pieces = [piece.strip() for piece in body.split(",")]
    if pieces and not pieces[-1] and len(pieces) > 1:  # "(1.0,)"
        pieces.pop()
    kinds = [items[0]] * len(pieces) if len(items) == 2 and items[1] is Ellipsis else list(items)
    if len(kinds) != len(pieces):
        raise ValueError(f"expected {describe(annotation, text=True)}, got {text!r}")
    try:
        return tuple(parse_text(kind, piece) for kind, piece in zip(kinds, pieces, strict=True))
    except ValueError:
        raise ValueError(f"expected {describe(annotation, text=True)}, got {text!r}") from None


def check_value(annotation: Any, value: Any) -> Any:
    """``value`` as a value of type ``annotation``: a list or tuple becomes a tuple of checked items, an
    int a float where a float is declared; anything else must be of the type already (a bool is not an int).

    Raises:
        ValueError: ``value`` is not of the type; the message names the type and the value.
    """
    if annotation is Any:
        return value
    if annotation is type(None) and value is None:
        return None
    if annotation in (bool, str) and isinstance(value, annotation):
        return value
    if annotation is int and isinstance(value, int) and not isinstance(value, bool):
        return value
    if annotation is float and isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value):
        return float(value)
    if typing.get_origin(annotation) is Literal and value in typing.get_args(annotation):
        return value
    if dataclasses.is_dataclass(annotation) and isinstance(value, annotation):
        return value
    alternatives = _alternatives(annotation)
    if alternatives is not None:
        for member in alternatives:
            try:
                return check_value(member, value)
            except ValueError:
                continue
    items = _tuple_items(annotation)
    if items is not None and isinstance(value, (list, tuple)):
        kinds = [items[0]] * len(value) if len(items) == 2 and items[1] is Ellipsis else list(items)
        if len(kinds) == len(value):
            try:
                return tuple(check_value(kind, item) for kind, item in zip(kinds, value, strict=True))
            except ValueError:
                pass
    if typing.get_origin(annotation) is dict and isinstance(value, dict):
        return value
    raise ValueError(f"expected {describe(annotation)}, got {value!r}")


def check_fields(instance: Any, skip: tuple[str, ...] = ()) -> None:
    """Check every field of the dataclass ``instance`` (but ``skip``) against its declared type and store
    the checked value (lists become tuples, ints floats), frozen dataclasses included.

    Raises:
        OptionError: a field of the wrong type; the message names ``Class.field``.
    """
    cls = type(instance)
    for name, annotation in field_types(cls).items():
        if name in skip:
            continue
        try:
            value = check_value(annotation, getattr(instance, name))
        except ValueError as error:
            raise OptionError(f"{cls.__name__}.{name}: {error}") from None
        object.__setattr__(instance, name, value)


def unknown_name(what: str, name: str, known: typing.Iterable[str]) -> str:
    """``unknown WHAT 'name'`` with the nearest of ``known`` as a suggestion, and the list of them."""
    known = sorted(known)
    near = difflib.get_close_matches(name, known, n=1)
    hint = f"; did you mean {near[0]!r}?" if near else ""
    return f"unknown {what} {name!r}{hint} (expected one of {', '.join(known)})"
