"""Progress bars (tqdm), drawn only when asked for and when their stream is a terminal.

A bar redrawn into a log file or a pipe leaves one carriage-return frame per update there; every
progress bar of the project goes through :func:`progress_bar`, which decides with :func:`show_progress`.
"""
from __future__ import annotations

import sys
from typing import IO, Any, Iterable

__all__ = ["show_progress", "progress_bar", "SilentBar"]


def show_progress(requested: bool = True, stream: IO[str] | None = None) -> bool:
    """Whether to draw a progress bar: ``requested`` and ``stream`` (default ``sys.stderr``, tqdm's) is
    an open terminal."""
    if not requested:
        return False
    stream = sys.stderr if stream is None else stream
    try:
        return bool(stream.isatty())
    except (AttributeError, ValueError, OSError):   # no isatty, or a closed stream
        return False


def progress_bar(iterable: Iterable[Any] | None = None, *, progress: bool = True, **kwargs: Any):
    """A ``tqdm`` bar over ``iterable`` (``kwargs`` as tqdm's) when :func:`show_progress`, else a bar
    that draws nothing (:class:`SilentBar`, without importing tqdm: ~0.07 s of a command's start)."""
    if not show_progress(progress, kwargs.get("file")):
        return SilentBar(iterable)
    from tqdm import tqdm

    return tqdm(iterable, **kwargs)


class SilentBar:
    """What ``tqdm(iterable, disable=True)`` is: iterates ``iterable``; every bar method does nothing."""

    def __init__(self, iterable: Iterable[Any] | None = None) -> None:
        self.iterable = iterable

    def __iter__(self):
        return iter(self.iterable if self.iterable is not None else ())

    def __enter__(self) -> "SilentBar":
        return self

    def __exit__(self, *exc: object) -> None:
        return None

    def __getattr__(self, name: str):          # update, set_postfix(_str), set_description, refresh, close, ...
        if name.startswith("__"):
            raise AttributeError(name)
        return _nothing


def _nothing(*args: Any, **kwargs: Any) -> None:
    return None
