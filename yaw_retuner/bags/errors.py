"""One root error for the bag layer, with specific subclasses callers can catch.

Each subclass also derives from the built-in that describes the failure, so generic handlers
(`except FileNotFoundError`, `except ValueError`) still work.
"""
from __future__ import annotations

__all__ = [
    "BagError",
    "BagNotFound",
    "BagWriteError",
    "DefinitionError",
    "MessageTypeNotFound",
    "MissingTopics",
    "NotAnMcapFile",
]


class BagError(Exception):
    """Root of every error raised by `yaw_retuner.bags`."""


class MessageTypeNotFound(BagError, LookupError):
    """A message type's `.msg` or `.json` file is in none of the searched share directories."""


class DefinitionError(BagError, ValueError):
    """A message definition cannot be parsed, or a message does not match its definition."""


class BagNotFound(BagError, FileNotFoundError):
    """The bag path, or a file its metadata.yaml names, does not exist."""


class NotAnMcapFile(BagError, ValueError):
    """A file that should be MCAP does not start with the MCAP magic bytes."""


class BagWriteError(BagError, ValueError):
    """A write that cannot be honoured: closed writer, unknown topic, non-bytes data, used path."""


class MissingTopics(BagError, LookupError):
    """A bag lacks topics that an analysis needs."""
