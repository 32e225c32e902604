"""Imported first by every benchmark script, so that ``python benchmarks/NAME.py`` imports the real
packages.

Python puts a script's own folder first on ``sys.path``; from this folder, ``agents.py`` would then
hide the project's ``agents`` package and ``queue.py`` the standard library's ``queue`` (which
multiprocessing imports). This takes the folder off the path. The repository goes last, for a
checkout that is not installed: ``PYTHONPATH`` still wins, which is how ``benchmarks/agents.py
--tree`` measures another checkout.
"""

import importlib.util
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
REPO = HERE.parent
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != HERE]
if str(REPO) not in sys.path:
    sys.path.append(str(REPO))


def sibling(name: str):
    """The module ``name``.py of this folder, loaded from its file (the folder is off sys.path)."""
    spec = importlib.util.spec_from_file_location(f"benchmarks_{name}", HERE / f"{name}.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module
