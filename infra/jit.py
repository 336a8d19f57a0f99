"""Compiling numeric kernels with numba, cached on disk where possible.

Shared by every layer that has a hot loop (the tracer's image kernels, the planner's tie-break),
so that the cache fallback lives in one place. numba is imported on first use only.
"""

from __future__ import annotations

import os


def compile_kernel(**options):
    """A decorator: ``numba.njit`` with the compiled code cached on disk: beside the module (the
    usual ``__pycache__``), else in numba's user-wide cache, else in a folder of the temporary
    directory; without a cache when none of them is writable (a read-only install with no home),
    which costs the compilation at every start but never stops sinroute from starting."""
    import numba

    def decorate(function):
        try:
            return numba.njit(cache=True, **options)(function)
        except RuntimeError:  # "cannot cache function ...: no locator available"
            pass
        if not numba.config.CACHE_DIR:
            import tempfile

            numba.config.CACHE_DIR = os.path.join(tempfile.gettempdir(), f"sinroute-numba-cache-{os.getuid()}")
            try:
                return numba.njit(cache=True, **options)(function)
            except RuntimeError:
                pass
        return numba.njit(cache=False, **options)(function)

    return decorate
