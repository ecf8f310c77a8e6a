"""Errors of the dataset layer; their messages say what was tried and what the user can do."""

from __future__ import annotations


class DatasetError(Exception):
    """Base class of the dataset layer's errors."""


class DatasetNotFoundError(DatasetError, FileNotFoundError):
    """No copy of a dataset could be found (or fetched). The message lists every place tried."""

    def __init__(self, message: str, tried: list[str] | None = None):
        super().__init__(message)
        self.tried = list(tried or [])


class DatasetFormatError(DatasetError, ValueError):
    """A file exists but is not a valid dataset; the message names the file and the problem."""

    def __init__(self, path, problem: str):
        self.path = str(path)
        self.problem = problem
        super().__init__(f"{self.path}: {problem}")


class DownloadError(DatasetError, OSError):
    """A download failed (network, size or checksum mismatch)."""
