"""The package as a user meets it: imports from a source checkout as after an install, layers that import one way,
and a simulation that loads neither usd-core nor moderngl."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def run_python(code: str, cwd: Path) -> str:
    proc = subprocess.run([sys.executable, "-c", code], cwd=cwd, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr
    return proc.stdout


def test_a_source_checkout_imports_its_top_level_folders_as_subpackages():
    # Started in the repository root, Python finds warpcloth/ there first: its kernels, shaders and scenes must be
    # the checkout's top-level folders, as pyproject.toml installs them.
    out = run_python("import importlib.resources as r, warpcloth.kernels.stencil as s, warpcloth.shaders, "
                     "warpcloth.scenes; print(s.__file__); print(r.files('warpcloth.scenes') / 'sphere.json')", ROOT)
    kernel_file, scene_file = out.split()
    assert Path(kernel_file) == ROOT / "kernels" / "stencil.py"
    assert Path(scene_file) == ROOT / "scenes" / "sphere.json"


def test_stepping_a_simulation_loads_neither_usd_nor_opengl(tmp_path):
    out = run_python("import sys, warpcloth; sim = warpcloth.Simulator(warpcloth.load_scene('plane')); "
                     "sim.rollout(1); print(sorted(m for m in ('pxr', 'moderngl', 'PIL', 'matplotlib') "
                     "if m in sys.modules))", tmp_path)
    assert out.strip() == "[]"


def _imports(path: Path) -> set[str]:
    """The modules a file imports, relative imports resolved against its package."""
    package = ".".join(path.relative_to(ROOT).with_suffix("").parts[:-1])
    if path.parts[-2] == "kernels" and path.parent == ROOT / "kernels":
        package = "warpcloth.kernels"
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            found |= {alias.name for alias in node.names}
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[: len(package.split(".")) - node.level + 1]
                found.add(".".join(base + ([node.module] if node.module else [])))
            else:
                found.add(node.module)
    return found


def test_imports_run_from_the_applications_to_the_library_never_back():
    # warpcloth/__main__.py is ``python -m warpcloth``, the command line's entry point: an application.
    library = [p for p in (ROOT / "warpcloth").rglob("*.py")
               if "apps" not in p.relative_to(ROOT).parts and p.name != "__main__.py"]
    for path in library:
        bad = {m for m in _imports(path) if m.startswith("warpcloth.apps")}
        assert not bad, f"{path.relative_to(ROOT)} imports the applications: {bad}"
    for path in (ROOT / "kernels").glob("*.py"):
        bad = {m for m in _imports(path) if m.startswith("warpcloth") and not m.startswith("warpcloth.kernels")}
        assert not bad, f"{path.relative_to(ROOT)} imports the library: {bad}"
