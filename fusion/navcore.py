"""Which navigation core runs the filters' hot kernels: compiled or the Python reference.

``fusion._navcore`` (C, ``fusion/_navcore.c``, built by ``pip install`` when a C compiler
and Python's headers are there) holds compiled transcriptions of four reference
functions:

==========================  ==========================================================
compiled                    reference (kept, and what the compiled one is tested against)
==========================  ==========================================================
``integrate_nominal``       ``fusion.ekf.integrate_nominal``
``cov_propagate``           ``ErrorStateEkf.flush_covariance``'s ``F P F' + Qd``
``joseph_update``           ``ErrorStateEkf.update``'s gate and Joseph-form algebra
``gsf_predict_models``      ``YawGsf._predict_models``'s loop over the bank
==========================  ==========================================================

Each filter takes ``core`` at construction: ``"auto"`` (the compiled core where it could
be built, else the reference), ``"compiled"`` (an error without it) or ``"reference"``.
Pure: which core a filter uses is decided by its constructor's argument, never by a
global or the environment (the daemon reads its configuration, ``fusion.core``, and says
once which core runs: ``companion.daemon.make_navigator``).
"""

from __future__ import annotations

from types import ModuleType

CORES = ("auto", "compiled", "reference")

try:  # built by setup.py's optional extension; absent where no compiler was found
    from fusion import _navcore as _compiled
    UNAVAILABLE_REASON = ""
except ImportError as exc:  # pragma: no cover - exercised where the build was skipped
    _compiled = None
    UNAVAILABLE_REASON = f"fusion._navcore could not be imported ({exc})"


def available() -> bool:
    """True when the compiled core was built and imports."""
    return _compiled is not None


def resolve(core: str) -> ModuleType | None:
    """The compiled module for ``core``, or None for the reference.

    ``"auto"``: compiled when available; ``"compiled"``: raises ``RuntimeError`` when it
    is not; ``"reference"``: None."""
    if core not in CORES:
        raise ValueError(f"core must be one of {CORES}, not {core!r}")
    if core == "reference":
        return None
    if _compiled is None and core == "compiled":
        raise RuntimeError(f"the compiled navigation core is not available: {UNAVAILABLE_REASON}")
    return _compiled


def falls_back(core: str) -> bool:
    """``core`` asks for the compiled core where it can be had (``"auto"``) and it was not
    built: the reference stands in (the daemon warns, ``run --check`` says WARN)."""
    return core == "auto" and _compiled is None


def describe(core: str) -> str:
    """One line saying which core ``core`` selects and, for a fallback, why."""
    if core != "reference" and _compiled is not None:
        return "navigation core: compiled (fusion._navcore)"
    if core == "reference":
        return "navigation core: Python reference (fusion.core = \"reference\")"
    return f"navigation core: Python reference; {UNAVAILABLE_REASON} (a C compiler and Python headers at install build it)"
