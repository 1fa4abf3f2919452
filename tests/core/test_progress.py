"""Progress bars: drawn only when asked for and on a terminal; otherwise silent bars that still iterate."""
from __future__ import annotations

import io

from em3d_core.progress import SilentBar, progress_bar, show_progress


class _Terminal(io.StringIO):
    def isatty(self) -> bool:
        super().isatty()              # ValueError once closed, like a real stream
        return True


def test_show_progress_only_on_an_open_terminal_when_asked():
    assert show_progress(True, _Terminal())
    assert not show_progress(False, _Terminal())
    assert not show_progress(True, io.StringIO())          # a log file or a pipe
    closed = _Terminal()
    closed.close()
    assert not show_progress(True, closed)
    assert not show_progress(True, object())               # no isatty at all


def test_a_bar_off_a_terminal_draws_nothing_and_still_iterates():
    log = io.StringIO()
    bar = progress_bar(range(4), desc="x", file=log)
    assert isinstance(bar, SilentBar)
    assert list(bar) == [0, 1, 2, 3]
    bar.set_postfix_str("stage")
    bar.set_postfix(done=1)
    bar.update(1)
    bar.close()
    with progress_bar(total=3, file=log) as b:
        b.update()
    assert log.getvalue() == ""


def test_a_bar_on_a_terminal_is_drawn():
    term = _Terminal()
    bar = progress_bar(total=2, desc="reconstruct", file=term)
    bar.update(2)
    bar.close()
    assert "reconstruct" in term.getvalue() and "\r" in term.getvalue()
