"""The package layers: each package imports only those below it.

rover_common (plumbing) < rover_model (the vehicle model) < filters, sitl_rover, mocap_bridge
< gcs. The model is shared by the SITL, the filters' benches and the GCS, so it may not depend
on any of them; the processes may not reach into the ground station. A violation names the
file and the import.
"""
from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
ALLOWED: dict[str, set[str]] = {
    "rover_common": set(),
    "rover_model": {"rover_common"},
    "filters": {"rover_common", "rover_model"},
    "sitl_rover": {"rover_common", "rover_model"},
    "mocap_bridge": {"rover_common", "rover_model"},
    "gcs": {"rover_common", "rover_model", "filters", "sitl_rover", "mocap_bridge"},
}
# The pure core never imports transports, clocks or file formats (DEVELOPERS.md).
PURE_MODULES = ["rover_model/dynamics.py", "rover_model/dynamics_ref.py", "rover_model/_kernel.py",
                "rover_model/rc_maps.py", "gcs/diagnose/dart_reference.py"]
IMPURE = {"pymavlink", "zenoh", "yaml", "socket", "time", "threading", "asyncio"}


def _imports(path: Path) -> list[tuple[int, str]]:
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    out: list[tuple[int, str]] = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out += [(node.lineno, a.name.split(".")[0]) for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            out.append((node.lineno, node.module.split(".")[0]))
    return out


@pytest.mark.parametrize("package", sorted(ALLOWED))
def test_package_imports_only_lower_layers(package: str) -> None:
    ours = set(ALLOWED)
    bad = []
    for f in sorted((ROOT / package).rglob("*.py")):
        for line, mod in _imports(f):
            if mod in ours and mod != package and mod not in ALLOWED[package]:
                bad.append(f"{f.relative_to(ROOT)}:{line} imports {mod}")
    assert not bad, "layering violations:\n" + "\n".join(bad)


@pytest.mark.parametrize("rel", PURE_MODULES)
def test_model_core_is_pure(rel: str) -> None:
    bad = [f"{rel}:{line} imports {mod}" for line, mod in _imports(ROOT / rel) if mod in IMPURE]
    assert not bad, "\n".join(bad)
