"""The core's public boundary: no module outside ``core/`` (and outside tests/) imports a private
core name or touches an underscore attribute of a core object (AST scan)."""
import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
#: underscore attributes of the core's values / graph nodes
PRIVATE_ATTRS = {"_a", "_o", "_c", "_op", "_p", "_q", "_args"}
PRIVATE_MODULE_ALIASES = {"_affine", "_sources"}


def _sources_outside_core():
    for pkg in sorted(ROOT.glob("sls_*")):
        for path in sorted(pkg.rglob("*.py")):
            rel = path.relative_to(ROOT)
            if "core" in rel.parts[:-1] or "tests" in rel.parts or "build" in rel.parts:
                continue
            yield path


def _is_core_module(module: str) -> bool:
    parts = module.split(".")
    return "core" in parts


def violations(source: str, name: str = "<src>"):
    tree = ast.parse(source, name)
    out = []
    core_aliases = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom):
            mod = node.module or ""
            if _is_core_module(mod):
                for a in node.names:
                    if a.name.startswith("_"):
                        out.append(f"{name}:{node.lineno}: from {'.' * node.level}{mod} import {a.name}")
                    core_aliases.add(a.asname or a.name)
            elif any(a.name == "core" for a in node.names):
                core_aliases.update(a.asname or a.name for a in node.names if a.name == "core")
        elif isinstance(node, ast.Import):
            for a in node.names:
                if _is_core_module(a.name):
                    core_aliases.add(a.asname or a.name.split(".")[0])
        if isinstance(node, (ast.Name, ast.alias)):
            ident = node.id if isinstance(node, ast.Name) else (node.asname or node.name)
            if ident in PRIVATE_MODULE_ALIASES:
                out.append(f"{name}:{getattr(node, 'lineno', '?')}: name {ident}")
    for node in ast.walk(tree):
        if isinstance(node, ast.Attribute):
            if node.attr in PRIVATE_ATTRS:
                out.append(f"{name}:{node.lineno}: attribute .{node.attr}")
            elif node.attr.startswith("_") and not node.attr.startswith("__"):
                base = node.value
                while isinstance(base, ast.Attribute):
                    base = base.value
                if isinstance(base, ast.Name) and base.id in core_aliases:
                    out.append(f"{name}:{node.lineno}: private core name {ast.unparse(node)}")
    return out


def test_the_scan_catches_private_core_access():
    bad = """
from .core import affine as _affine
from .core.sources import _BY_ID
from . import core as uq
x = uq.exact._CharFunction
y = v._a + w._o
z = node._args
"""
    found = violations(bad)
    assert len(found) == 6, found
    assert violations("from . import core as uq\nd = uq.evaluate(x)\nc, a, o = x.form()\n") == []


def test_no_module_outside_core_uses_private_core_names():
    files = list(_sources_outside_core())
    assert any(p.name == "twin.py" for p in files)
    found = [v for p in files for v in violations(p.read_text(), str(p.relative_to(ROOT)))]
    assert found == [], "\n".join(found)


#: the value type and its arithmetic (what every evaluator builds on)
VALUE_MODULES = ("value", "forms", "linearise", "clip", "ufuncs", "arrays")
EVALUATORS = {"exact", "ttr", "mc", "methods"}


def test_the_value_type_imports_no_evaluator():
    """The value type's modules use the affine form's law (``affine_law``), never an evaluator:
    not at the top and not inside a function (it did, lazily, before the core was split)."""
    core = ROOT / "sls_uq_monitor" / "sls_uq_monitor" / "core"
    bad = []
    for name in VALUE_MODULES:
        tree = ast.parse((core / f"{name}.py").read_text(), name)
        for node in ast.walk(tree):
            if isinstance(node, ast.ImportFrom) and node.level == 1:
                mods = {node.module} if node.module else {a.name for a in node.names}
                bad += [f"{name}.py:{node.lineno}: {m}" for m in mods if m and m.split(".")[0] in EVALUATORS]
    assert not bad, bad
