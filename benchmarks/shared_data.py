"""Where the shared data live: the ``shared`` folder beside the repository.

One helper for every benchmark and test: the repository never names a path of the
machine it was built on. ``COMPANION_SHARED_DIR`` (a directory) overrides the location.
Layout: ``shared/datasets/{xio_fusion,broad,comma2k19_example1}``,
``shared/corpus/gpsd/{nmea,ubx}``, ``shared/seed`` (the paper).
"""

from __future__ import annotations

import os
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
ENV_VAR = "COMPANION_SHARED_DIR"


def shared_dir() -> Path:
    """The shared folder (it may not exist: callers skip or report)."""
    env = os.environ.get(ENV_VAR)
    return Path(env) if env else REPO.parent / "shared"


def shared_path(*parts: str) -> Path:
    """A path inside the shared folder, e.g. ``shared_path("datasets", "broad")``."""
    return shared_dir().joinpath(*parts)


def datasets_dir() -> Path:
    """``shared/datasets`` (``BENCH_DATA_DIR`` overrides it, as ``make bench`` did)."""
    env = os.environ.get("BENCH_DATA_DIR")
    return Path(env) if env else shared_path("datasets")


def shown(path: str | os.PathLike) -> str:
    """``path`` as printed in commands and tables: relative to the repository (where the
    benchmarks run), so no machine's absolute path is recorded."""
    try:
        return os.path.relpath(Path(path).resolve(), REPO)
    except ValueError:  # another drive (Windows)
        return str(path)


__all__ = ["ENV_VAR", "REPO", "datasets_dir", "shared_dir", "shared_path", "shown"]
