"""The errors of finding, loading and checking a dataset (a leaf module: every dataset module raises them)."""

from __future__ import annotations

__all__ = ["DatasetError", "DatasetNotFoundError"]


class DatasetError(ValueError):
    """A dataset that cannot be found, loaded or used with the given environment."""


class DatasetNotFoundError(DatasetError, FileNotFoundError):
    """A dataset id that is neither local nor downloadable."""
