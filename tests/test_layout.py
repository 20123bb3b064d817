"""The package's layout holds: layers import only downwards, heavy libraries load only when used."""

from __future__ import annotations

import ast
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parent.parent / "mpc_pinn"
#: Layers, lowest first; a module may import only from its own layer or lower ones. The shared
#: leaf modules (errors, tables, files) and the package root sit below every layer.
LAYERS = ("vehicle", "world", "control", "learning", "experiments", "cli")
BASE = ("errors", "tables", "files", "__init__")


def _modules() -> list[Path]:
    return sorted(p for p in PACKAGE.rglob("*.py") if "__pycache__" not in p.parts)


def _layer(module: str) -> int:
    """Rank of a dotted module name inside the package (-1 for the shared leaf modules)."""
    parts = module.split(".")
    if len(parts) == 1 or parts[1] in BASE:
        return -1
    return LAYERS.index(parts[1])


def _name(path: Path) -> str:
    rel = path.relative_to(PACKAGE.parent).with_suffix("")
    return ".".join(rel.parts)


def _imports(path: Path) -> list[str]:
    """Every mpc_pinn module a file imports, at the top or inside functions."""
    tree = ast.parse(path.read_text())
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("mpc_pinn"):
            found.append(node.module)
        elif isinstance(node, ast.Import):
            found += [a.name for a in node.names if a.name.startswith("mpc_pinn")]
    return found


def _run(code: str) -> str:
    out = subprocess.run(
        [sys.executable, "-c", textwrap.dedent(code)], capture_output=True, text=True, timeout=300
    )
    assert out.returncode == 0, out.stderr
    return out.stdout


def test_no_layer_imports_one_above_it() -> None:
    wrong = []
    for path in _modules():
        name = _name(path)
        if name.startswith("mpc_pinn.sims") or name == "mpc_pinn.__init__":
            continue  # the package root is the public face: lazy names from every layer
        mine = _layer(name)
        for target in _imports(path):
            if target.startswith("mpc_pinn.sims"):
                continue
            if _layer(target) > mine:
                wrong.append(f"{name} imports {target}")
    assert not wrong, wrong
    # Nothing inside the package reaches the public face's lazy names (they sit above all).
    for path in _modules():
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom) and node.module == "mpc_pinn":
                assert {a.name for a in node.names} <= {"__version__"}, path
    # The check sees lazy imports too: the command line imports experiments inside functions.
    assert any(
        t.startswith("mpc_pinn.experiments.") for t in _imports(PACKAGE / "cli" / "commands.py")
    )


def test_no_two_modules_share_a_name() -> None:
    stems = [p.stem for p in _modules() if p.stem != "__init__"]
    assert len(stems) == len(set(stems)), sorted(s for s in stems if stems.count(s) > 1)


def test_only_the_simulator_imports_pybullet() -> None:
    importers = [_name(p) for p in _modules() if "import pybullet" in p.read_text()]
    assert importers == ["mpc_pinn.world.simulator"]


def test_the_command_line_loads_neither_torch_nor_pybullet() -> None:
    out = _run("""
        import sys
        from mpc_pinn.cli import build_parser
        build_parser().format_help()
        print(sorted(m for m in ("torch", "pybullet", "casadi", "matplotlib") if m in sys.modules))
    """)
    assert out.strip() == "[]"


def test_importing_the_package_loads_no_heavy_library() -> None:
    out = _run("""
        import sys
        import mpc_pinn as mp
        mp.fly, mp.sweep, mp.load_scenario  # the public names resolve lazily
        heavy = ("torch", "pybullet", "casadi", "matplotlib", "pandas", "dask")
        print(sorted(m for m in heavy if m in sys.modules))
    """)
    assert out.strip() == "[]"


def test_importing_every_module_but_building_no_simulator_loads_no_pybullet() -> None:
    out = _run("""
        import importlib, pkgutil, sys
        import mpc_pinn
        names = [m.name for m in pkgutil.walk_packages(mpc_pinn.__path__, "mpc_pinn.")]
        for name in names:
            importlib.import_module(name)
        before = "pybullet" in sys.modules
        from mpc_pinn.world.scenario import load_scenario
        load_scenario("square_calm").build_sim().close()
        print(len(names), before, "pybullet" in sys.modules)
    """)
    n, before, after = out.split()
    assert int(n) > 30 and before == "False" and after == "True"


@pytest.mark.parametrize("controller", ["pid", "nominal"])
def test_flying_pid_or_nominal_never_imports_torch(controller: str) -> None:
    out = _run(f"""
        import sys
        import mpc_pinn as mp
        for name in mp.controllers():  # checking settings for every controller needs no torch
            mp.settings_for(name, mp.load_scenario("square_real"))
        log = mp.fly("square_wind", "{controller}", duration_s=0.5)
        print(log.n_steps, "torch" in sys.modules)
    """)
    assert out.split() == ["24", "False"]


def test_building_a_pinn_controller_does_import_torch() -> None:
    # The other side of the test above: the check would notice torch if it were loaded.
    out = _run("""
        import sys
        from mpc_pinn.experiments.registry import make_controller
        from mpc_pinn.vehicle.params import CRAZYFLIE
        from mpc_pinn.world.trajectories import Hover
        make_controller("pinn-offline", Hover(), CRAZYFLIE, 1 / 48)
        print("torch" in sys.modules)
    """)
    assert out.strip() == "True"
