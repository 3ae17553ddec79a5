"""drivers/ (the simulator included) imports nothing from fusion/.

The simulator is the truth the estimator is checked against; if it used the estimator's
frames or geodesy, a bug in them would cancel out (docs/architecture.md). fusion may import
drivers' vocabulary (drivers.samples, drivers.gps_time, drivers.frames_vocab), not the
reverse. Checked statically (every import statement, at any depth, in every module) and
at run time (importing every drivers module loads no fusion module).
"""

from __future__ import annotations

import ast
import pathlib
import subprocess
import sys

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
DRIVERS = ROOT / "drivers"
FORBIDDEN = "fusion"


def _is_forbidden(module: str | None) -> bool:
    return module is not None and (module == FORBIDDEN or module.startswith(FORBIDDEN + "."))


def forbidden_imports(source: str, filename: str = "<src>") -> list[str]:
    """``fusion`` imports in a module's source: import statements anywhere (top level,
    functions, try blocks), and ``importlib.import_module`` / ``__import__`` with a
    literal name."""
    found = []
    for node in ast.walk(ast.parse(source, filename)):
        if isinstance(node, ast.Import):
            found += [f"{filename}:{node.lineno}: import {a.name}" for a in node.names if _is_forbidden(a.name)]
        elif isinstance(node, ast.ImportFrom):
            if node.level == 0 and _is_forbidden(node.module):
                found.append(f"{filename}:{node.lineno}: from {node.module} import ...")
        elif isinstance(node, ast.Call):
            f = node.func
            name = f.attr if isinstance(f, ast.Attribute) else f.id if isinstance(f, ast.Name) else None
            if name in ("import_module", "__import__") and node.args:
                arg = node.args[0]
                if isinstance(arg, ast.Constant) and isinstance(arg.value, str) and _is_forbidden(arg.value):
                    found.append(f"{filename}:{node.lineno}: {name}({arg.value!r})")
    return found


def _driver_modules() -> list[pathlib.Path]:
    return sorted(p for p in DRIVERS.rglob("*.py") if "__pycache__" not in p.parts)


def test_the_checker_sees_every_form():
    src = "\n".join([
        "import fusion",
        "import fusion.frames as F",
        "from fusion.geodesy import ned_to_geodetic",
        "def f():\n    from fusion import frames",
        "try:\n    import fusion.kalman\nexcept ImportError:\n    pass",
        "import importlib\nimportlib.import_module('fusion.frames')",
        "__import__('fusion')",
        "import fusionx, numpy",  # not fusion
        "from drivers.frames_vocab import DEFAULT_MOUNTING",
        "from . import fusion_like",
    ])
    found = forbidden_imports(src)
    assert len(found) == 7, found


def test_drivers_has_modules_to_check():
    names = {p.relative_to(DRIVERS).as_posix() for p in _driver_modules()}
    assert {"gps_ubx.py", "sim/vehicle.py", "sim/mpu9150_model.py", "sim/gps_receiver.py",
            "sim/rotations.py", "frames_vocab.py"} <= names


@pytest.mark.parametrize("path", _driver_modules(), ids=lambda p: p.relative_to(DRIVERS).as_posix())
def test_no_driver_module_imports_fusion(path):
    assert forbidden_imports(path.read_text(), str(path.relative_to(ROOT))) == []


def test_importing_every_driver_module_loads_no_fusion_module():
    code = (
        "import importlib, pkgutil, sys\n"
        "import drivers\n"
        "names = [m.name for m in pkgutil.walk_packages(drivers.__path__, 'drivers.')]\n"
        "for n in names:\n"
        "    importlib.import_module(n)\n"
        "bad = sorted(m for m in sys.modules if m == 'fusion' or m.startswith('fusion.'))\n"
        "print(len(names), bad)\n"
        "sys.exit(1 if bad or len(names) < 10 else 0)\n"
    )
    r = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stdout + r.stderr
