"""Mitsuba's variant: chosen once; the scalar fallback only where drjit's LLVM backend is absent, never
on another failure (an interrupted start-up used to fall back silently and change the results)."""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from conftest import HAS_MITSUBA
from em3d_core.errors import InputError

pytestmark = pytest.mark.skipif(not HAS_MITSUBA, reason="mitsuba not installed (pip install 'em3d[sim]')")


@pytest.fixture
def fresh(monkeypatch):
    """The backend module with no variant chosen yet and a recording ``set_variant`` that fails for the
    preferred variant with ``fake.error`` (a no-op for any other): nothing really switches variants."""
    import mitsuba as mi

    from em3d_sim import backend

    class Fake:
        error: BaseException | None = None
        calls: list[str] = []

        def set_variant(self, name: str) -> None:
            self.calls.append(name)
            if name == backend.PREFERRED_VARIANT and self.error is not None:
                raise self.error

    fake = Fake()
    fake.calls = []
    monkeypatch.setattr(backend, "_chosen", None)
    monkeypatch.setattr(mi, "set_variant", fake.set_variant)
    return backend, fake


@pytest.mark.parametrize("error", [RuntimeError("jit_init_thread_state(): interrupted"),
                                   ImportError("cannot import name '_mitsuba_ext' (partially initialized)")])
def test_a_start_up_failure_other_than_no_llvm_is_refused_not_a_fallback(fresh, error):
    """The issue's SIGINT during Mitsuba's start-up raised one of these inside ``set_variant`` and the
    ``except Exception`` fell back to scalar_spectral_polarized: other pixels, exit 0."""
    backend, fake = fresh
    fake.error = error
    with pytest.raises(InputError, match=f"{backend.PREFERRED_VARIANT} did not start .*{type(error).__name__}"):
        backend.mitsuba()
    assert backend.FALLBACK_VARIANT not in fake.calls and backend._chosen is None


@pytest.mark.parametrize("error", [KeyboardInterrupt(), SystemExit(3)])
def test_an_interrupt_during_start_up_propagates(fresh, error):
    backend, fake = fresh
    fake.error = error
    with pytest.raises(type(error)):
        backend.mitsuba()
    assert backend.FALLBACK_VARIANT not in fake.calls and backend._chosen is None


def test_a_start_up_failure_that_an_interrupt_caused_is_an_interrupt(fresh):
    """What a SIGINT in drjit's start-up gave: "SystemError: <built-in function __import__> returned a
    result with an exception set", caused by the KeyboardInterrupt."""
    backend, fake = fresh
    try:
        raise KeyboardInterrupt
    except KeyboardInterrupt as ki:
        error = SystemError("<built-in function __import__> returned a result with an exception set")
        error.__cause__ = ki
    fake.error = error
    with pytest.raises(KeyboardInterrupt):
        backend.mitsuba()
    assert backend.FALLBACK_VARIANT not in fake.calls and backend._chosen is None


def test_a_sigint_during_start_up_is_held_until_it_ends(fresh, monkeypatch):
    """A SIGINT inside drjit's start-up left it half-initialized: "em3d: interrupted", then "Fatal
    Python error: PyThreadState_Get" at exit (rc 134). The start-up now runs to its end first."""
    import signal

    backend, fake = fresh
    done = []

    def start(name: str) -> None:
        fake.calls.append(name)
        os.kill(os.getpid(), signal.SIGINT)
        sum(range(100_000))                   # bytecodes enough for Python to run a signal handler
        done.append(name)
        raise RuntimeError("stop here")      # (a real start-up would go on to evaluate in the variant)

    import mitsuba as mi
    monkeypatch.setattr(mi, "set_variant", start)
    with pytest.raises(KeyboardInterrupt):
        backend.mitsuba()
    assert done == [backend.PREFERRED_VARIANT]
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler


def test_no_llvm_backend_falls_back_with_a_warning(fresh, monkeypatch):
    import drjit as dr

    backend, fake = fresh
    monkeypatch.setattr(dr, "has_backend", lambda b: False)
    with pytest.warns(RuntimeWarning, match="falling back to scalar_spectral_polarized"):
        backend.mitsuba()
    assert backend._chosen == backend.FALLBACK_VARIANT and fake.calls[-1] == backend.FALLBACK_VARIANT
    assert backend.PREFERRED_VARIANT not in fake.calls


def test_drjit_reports_a_missing_libllvm_as_no_backend():
    """The real thing, in a fresh process: a libLLVM that cannot be loaded is what the fallback detects."""
    code = ("import warnings, sys\n"
            "from em3d_sim.backend import variant\n"
            "with warnings.catch_warnings(record=True) as w:\n"
            "    warnings.simplefilter('always')\n"
            "    v = variant()\n"
            "print(v, any('falling back' in str(x.message) for x in w))\n")
    env = dict(os.environ, DRJIT_LIBLLVM_PATH="/nonexistent/libLLVM-19.so")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env,
                          cwd=Path(__file__).resolve().parents[2], timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.split() == ["scalar_spectral_polarized", "True"], proc.stdout + proc.stderr
