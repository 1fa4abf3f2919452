"""Errors that the command line turns into one line and exit status 2."""
from __future__ import annotations

from pathlib import Path


class InputError(ValueError):
    """Bad user input: a missing file, a malformed frame, an unknown key, an unphysical value.

    Parameters
    ----------
    message : str
        What is wrong and, where it helps, what to do about it.
    path : str or Path, optional
        The file the problem is in; prefixed to the message.
    field : str, optional
        The key, argument or field at fault (``sensor.pixel_pitch_m``); prefixed after the path.
    """

    def __init__(self, message: str, *, path: str | Path | None = None, field: str | None = None):
        self.path = None if path is None else str(path)
        self.field = field
        self.detail = message
        parts = [p for p in (self.path, field) if p]
        super().__init__(": ".join(parts + [message]))


class OutputExistsError(InputError):
    """An output would overwrite something the user made; pass ``--force`` to allow it."""


def caused_by_interrupt(exc: BaseException) -> bool:
    """Whether ``exc`` or an exception it was raised from or while handling is a KeyboardInterrupt.

    A SIGINT inside an import or a C extension (drjit's start-up) often surfaces as another exception
    (ImportError, SystemError, a NameError of a half-imported module) chained to the interrupt.
    """
    seen: set[int] = set()
    e: BaseException | None = exc
    while e is not None and id(e) not in seen:
        if isinstance(e, KeyboardInterrupt):
            return True
        seen.add(id(e))
        e = e.__cause__ or e.__context__
    return False
