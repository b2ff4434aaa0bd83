"""The errors every layer of the workbench raises for bad user input.

A :class:`SessionError` (or a subclass) means "the request is wrong, here is why": an unknown
policy or episode, a frame out of range, a path outside the data roots, a rollout command that does
not fit the current state. The message says what is wrong and what is allowed. Each class carries
the HTTP status the API answers with (``status``); the viewer shows the message, the command-line
tools print it. Anything else that escapes is a bug, not a user error.

Damaged or invalid *data* (a checkpoint, an episode) is reported by the model library as a
``stereopatch.core.validation.DataError`` whose ``kind`` says what went wrong; :func:`from_data_error`
is the one place that turns it into a SessionError: ``invalid`` -> :class:`InvalidData` (422),
``missing`` -> :class:`NotFound` (404), ``not_allowed`` -> :class:`PathNotAllowed` (403).
"""

from __future__ import annotations


class SessionError(ValueError):
    """Bad input from a user; HTTP maps it to ``status`` (400 unless a subclass says otherwise)."""

    status = 400


class PathNotAllowed(SessionError):
    """A user-supplied path leads outside the configured data roots."""

    status = 403


class NotFound(SessionError):
    """The named thing (policy, episode, recording, file) does not exist."""

    status = 404


class Conflict(SessionError):
    """The request does not fit the current state (e.g. a second rollout while one runs)."""

    status = 409


class InvalidData(SessionError):
    """Stored data the request needs is invalid or damaged (a checkpoint whose config.json or
    stats.json is wrong, an episode with a malformed manifest or a corrupt chunk)."""

    status = 422


_BY_KIND = {"invalid": InvalidData, "missing": NotFound, "not_allowed": PathNotAllowed}


def from_data_error(e: Exception, context: str | None = None) -> SessionError:
    """The SessionError for a library ``DataError`` ``e`` (status from its ``kind``), its message
    prefixed with ``context`` when given."""
    cls = _BY_KIND.get(getattr(e, "kind", "invalid"), InvalidData)
    return cls(f"{context}: {e}" if context else str(e))


class Busy(SessionError):
    """Another long computation runs (and one waits): try again when it is done."""

    status = 429


class MissingCapability(SessionError):
    """The policy lacks a capability the diagnostic needs (attention capture, saliency, a depth
    input, ...); the message is one line: ``policy X lacks <capability>: <why>``."""

    status = 422
