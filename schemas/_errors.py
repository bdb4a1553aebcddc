"""Raising cross-field validation errors that still name the exact field path."""

from __future__ import annotations

from typing import Any

from pydantic import ValidationError
from pydantic_core import InitErrorDetails, PydanticCustomError


class FieldErrors:
    """Collects (path, message) pairs during a model validator and raises them together.

    Pydantic keeps the ``loc`` of a ValidationError raised inside a validator and prefixes the
    parent path, so clients see e.g. ``scenario.hyperplanes.2.ego`` rather than a bare root error.
    """

    def __init__(self, title: str) -> None:
        self.title = title
        self.details: list[InitErrorDetails] = []

    def add(self, loc: tuple[str | int, ...], kind: str, message: str, value: Any) -> None:
        # Braces in the message would be read as a template by pydantic-core.
        safe = message.replace("{", "(").replace("}", ")")
        self.details.append(
            InitErrorDetails(type=PydanticCustomError(kind, safe), loc=loc, input=value)
        )

    def raise_if_any(self) -> None:
        if self.details:
            raise ValidationError.from_exception_data(self.title, self.details)
