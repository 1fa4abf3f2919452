"""The one place that imports Mitsuba and selects its variant.

``llvm_ad_mono_polarized`` is the variant (the spectral ones pass Stokes through an sRGB conversion
that means nothing at 800 nm). Where drjit has no LLVM backend (no libLLVM >= 16 could be loaded), we
fall back to ``scalar_spectral_polarized`` with a warning: PyPI wheels ship no scalar mono polarized
variant, and with the scene's spectra all flat, its luminance carries the same Stokes vector, only
slower. Any other failure to start the preferred variant (an interrupted start-up, a broken install)
is an error, never a fallback, since the fallback's pixels differ; an interrupt propagates.
Mitsuba keeps its variant per thread, so every render entry point calls :func:`mitsuba` first.
"""
from __future__ import annotations

import contextlib
import signal
import threading
import warnings
from types import ModuleType
from typing import Iterator

import em3d_sim  # (sets DRJIT_LIBLLVM_PATH before drjit loads)
from em3d_core.errors import InputError, caused_by_interrupt

PREFERRED_VARIANT = "llvm_ad_mono_polarized"
FALLBACK_VARIANT = "scalar_spectral_polarized"
_lock = threading.Lock()
_chosen: str | None = None


def mitsuba(*, threads: int | None = None) -> ModuleType:
    """Import Mitsuba, select the polarized variant for this thread, and return the module.

    A SIGINT during the first import and start-up is held until they end (in the main thread): an
    interrupted drjit start-up leaves it half-initialized, which aborts the interpreter at exit.
    """
    global _chosen
    with _sigint_held():
        import mitsuba as mi

        with _lock:
            if _chosen is None:
                _chosen = _start(mi)
    if mi.variant() != _chosen:
        mi.set_variant(_chosen)
    if threads is not None:
        import drjit as dr
        dr.set_thread_count(threads)
    return mi


def _start(mi: ModuleType) -> str:
    """Start the preferred variant and return its name, or the fallback's where drjit has no LLVM
    backend (with a warning). Any other failure raises: InputError, or KeyboardInterrupt where an
    interrupt caused it."""
    import drjit as dr

    if not dr.has_backend(dr.JitBackend.LLVM):  # no usable libLLVM: the one case for the fallback
        warnings.warn(f"Mitsuba variant {PREFERRED_VARIANT} unavailable (drjit's LLVM backend did not "
                      f"start; libLLVM: {em3d_sim.LIBLLVM_PATH or 'none >= 16 found'}); falling back "
                      f"to {FALLBACK_VARIANT}, which is much slower", RuntimeWarning, stacklevel=3)
        return FALLBACK_VARIANT
    try:
        mi.set_variant(PREFERRED_VARIANT)
        dr.eval(mi.Float(1.0) + 1.0)  # forces the LLVM backend to start now
    except Exception as exc:  # never another variant: its pixels differ (KeyboardInterrupt passes)
        if caused_by_interrupt(exc):     # a SIGINT during drjit's start-up, surfacing as another error
            raise KeyboardInterrupt from exc
        detail = str(exc).strip().splitlines()
        raise InputError(f"Mitsuba variant {PREFERRED_VARIANT} did not start ({type(exc).__name__}: "
                         f"{detail[0] if detail else 'no detail'}); not falling back to another "
                         f"variant, whose results differ") from None
    return PREFERRED_VARIANT


@contextlib.contextmanager
def _sigint_held() -> Iterator[None]:
    """Hold a SIGINT that arrives during the block and deliver it when the block ends (in the main
    thread, where Python handles signals; elsewhere, and under a handler set outside Python, a no-op)."""
    previous = signal.getsignal(signal.SIGINT)
    if threading.current_thread() is not threading.main_thread() or previous is None:
        yield
        return
    held: list[int] = []
    signal.signal(signal.SIGINT, lambda signum, frame: held.append(signum))
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)
        if held:
            signal.raise_signal(signal.SIGINT)     # to the handler in force again (KeyboardInterrupt)


def variant() -> str:
    """Name of the Mitsuba variant in use (selecting it first)."""
    return mitsuba().variant()
