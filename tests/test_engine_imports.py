"""The engine must run in a stock Blender (no torch) and outside Blender (no bpy), and the add-on may use
only the names the engine exports (`cagenet_engine._EXPORTS`): its submodules load lazily, so a reach past
the public names works only when something else happened to load that submodule first."""

import ast
import re
import subprocess
import sys
from importlib import import_module
from pathlib import Path

import pytest

import cagenet_engine

ADDON = Path(__file__).resolve().parents[1] / "cagenet_addon"


def test_engine_imports_neither_bpy_nor_torch():
    # A fresh interpreter: this pytest process may already hold bpy and torch.
    code = (
        "import sys, importlib, cagenet_engine\n"
        "for name in cagenet_engine._EXPORTS.values():\n"
        "    importlib.import_module('cagenet_engine.' + name)\n"
        "bad = sorted(m for m in ('bpy', 'torch', 'mathutils') if m in sys.modules)\n"
        "print(','.join(bad))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "", f"cagenet_engine imported {out.stdout.strip()}"


def test_every_public_name_is_the_one_its_submodule_defines():
    assert cagenet_engine.__all__ == sorted(cagenet_engine._EXPORTS)
    for name, module in cagenet_engine._EXPORTS.items():
        defined = getattr(import_module(f"cagenet_engine.{module}"), name)
        assert getattr(cagenet_engine, name) is defined, name
    with pytest.raises(AttributeError, match="has no attribute 'not_exported'"):
        cagenet_engine.not_exported  # noqa: B018


def engine_uses(source):
    """What a module's source takes from cagenet_engine, as (line, dotted name) pairs.

    Covers `import cagenet_engine[.x] [as y]` and attribute chains on the bound name, `from cagenet_engine[.x]
    import y`, and strings naming `cagenet_engine.x` (importlib). The dotted name starts after
    `cagenet_engine.`: 'skin_weights', 'pipeline.trained_cage_faces', 'mesh'.
    """
    tree = ast.parse(source)
    aliases = {}  # local name -> dotted path inside cagenet_engine it stands for ("" for the package)
    uses = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                parts = alias.name.split(".")
                if parts[0] != "cagenet_engine":
                    continue
                inner = ".".join(parts[1:])
                if inner:
                    uses.append((node.lineno, inner))
                aliases[alias.asname or "cagenet_engine"] = inner if alias.asname else ""
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            parts = node.module.split(".")
            if parts[0] == "cagenet_engine":
                prefix = ".".join(parts[1:] + [""])
                uses += [(node.lineno, prefix + alias.name) for alias in node.names]
        elif isinstance(node, ast.Constant) and isinstance(node.value, str):
            match = re.fullmatch(r"cagenet_engine\.([\w.]+)", node.value)
            if match:
                uses.append((node.lineno, match.group(1)))
    attributes = [node for node in ast.walk(tree) if isinstance(node, ast.Attribute)]
    inner_ones = {id(node.value) for node in attributes}
    for node in attributes:
        if id(node) in inner_ones:
            continue  # part of a longer chain, read from its outermost attribute
        chain, inner = [], node
        while isinstance(inner, ast.Attribute):
            chain.insert(0, inner.attr)
            inner = inner.value
        if isinstance(inner, ast.Name) and inner.id in aliases:
            uses.append((node.lineno, ".".join(filter(None, [aliases[inner.id], *chain]))))
    return uses


def unexported(source):
    """(line, dotted name) of every use whose first name is not in cagenet_engine._EXPORTS."""
    return sorted(
        {
            (line, name)
            for line, name in engine_uses(source)
            if name.split(".")[0] not in cagenet_engine._EXPORTS
        }
    )


@pytest.mark.parametrize(
    ("source", "expected"),
    [
        ("import cagenet_engine\ncagenet_engine.skin_weights(1)\n", []),
        (
            "import cagenet_engine\ncagenet_engine.pipeline.trained_cage_faces()\n",
            [(2, "pipeline.trained_cage_faces")],
        ),
        ("import cagenet_engine.mesh as m\nm.MAX_VERTICES\n", [(1, "mesh"), (2, "mesh.MAX_VERTICES")]),
        ("import cagenet_engine.mesh\n", [(1, "mesh")]),
        ("from cagenet_engine.pipeline import segment\n", [(1, "pipeline.segment")]),
        ("from cagenet_engine import SEGMENT_LABELS, network\n", [(1, "network")]),
        ("import cagenet_engine as ce\nce.Skeleton\nce.features.x\n", [(3, "features.x")]),
        ("import importlib\nimportlib.import_module('cagenet_engine.pipeline')\n", [(2, "pipeline")]),
        ("def f():\n    import cagenet_engine\n    return cagenet_engine.MAX_FACES\n", []),
    ],
)
def test_the_boundary_check_finds_every_kind_of_reach(source, expected):
    assert unexported(source) == expected


@pytest.mark.parametrize("path", sorted(ADDON.glob("*.py")), ids=lambda path: path.name)
def test_the_addon_uses_only_exported_engine_names(path):
    found = unexported(path.read_text())
    assert found == [], (
        f"{path.name} uses cagenet_engine names that `_EXPORTS` does not export (line, name): {found}; "
        "export them in cagenet_engine/__init__.py or use an exported one"
    )
