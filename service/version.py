"""The installed distribution's version: pyproject's ``[project] version`` is its only source."""

from __future__ import annotations

from importlib.metadata import version as _distribution_version


def package_version() -> str:
    """The version pip installed ``keepout`` as (raises PackageNotFoundError when it is not installed)."""
    return _distribution_version("keepout")
