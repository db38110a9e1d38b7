"""The compiled 500 Hz kernels (``crdagger._native``, built from ``src/crdagger/_native.c`` when
the package is installed), or their Python references where they were not built.

Both give the same bits (tests/control/test_native.py), so which one runs changes only the
speed. ``CRDAGGER_PURE_PYTHON=1`` forces the Python references (for that test, and to rule the
compiled code out when something looks wrong). ``python benchmarks/bench_control.py`` says
which ones ran.
"""

from __future__ import annotations

import os

try:
    from crdagger import _native as _compiled
except ImportError:  # built without a C compiler: the Python references run
    _compiled = None


def available() -> bool:
    """Whether the compiled kernels were built (whatever ``CRDAGGER_PURE_PYTHON`` says)."""
    return _compiled is not None


def active() -> bool:
    """Whether new controllers and robots will run the compiled kernels."""
    return _compiled is not None and os.environ.get("CRDAGGER_PURE_PYTHON", "") in ("", "0")


def pick(name: str, reference):
    """The compiled kernel ``name`` if :func:`active`, else the Python ``reference``."""
    return getattr(_compiled, name) if active() else reference
