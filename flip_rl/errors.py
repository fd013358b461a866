"""Error types for bad input: each message names the input and what was expected."""

from __future__ import annotations


class InputError(ValueError):
    """A user-supplied input (file, path, tensor, config value) is not what flip_rl expects."""


class BusyError(InputError):
    """Another process holds the exclusive writer lock of a store, and the caller asked not to wait."""


class PartialEpisodeError(InputError):
    """A collected trajectory is not one whole episode (a head or tail missing, frames lost or mixed), so it
    must not be written as a demo; the message names the task, the init state and what was wrong."""
