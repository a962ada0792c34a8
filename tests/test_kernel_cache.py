"""The numba kernels' cache follows every source they compile in (kernel_cache)."""
import ast
import re
import shutil
from pathlib import Path

from sls_uq_monitor import kernel_cache
from sls_uq_monitor.kernel_cache import HERE, KERNEL_SOURCES

ROOT = Path(__file__).resolve().parents[1]
PKG = ROOT / "sls_uq_monitor" / "sls_uq_monitor"


def _package_modules():
    return sorted(p for p in PKG.rglob("*.py") if "__pycache__" not in p.parts)


def _kernel_modules():
    return [p for p in _package_modules() if re.search(r"^\s*@\w*\.?njit\b", p.read_text(), re.M)]


def _relative_imports(path: Path):
    """Package files that ``path`` imports from (relative imports)."""
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.level:
            base = path.parent
            for _ in range(node.level - 1):
                base = base.parent
            parts = (node.module or "").split(".") if node.module else []
            target = base.joinpath(*parts)
            names = [target / f"{a.name}.py" for a in node.names] + [target.with_suffix(".py")]
            out.update(p for p in names if p.is_file())
    return out


def test_every_kernel_module_and_what_it_imports_is_hashed():
    hashed = {(HERE / rel).resolve() for rel in KERNEL_SOURCES}
    kernels = _kernel_modules()
    assert {p.name for p in kernels} >= {"cf_kernels.py", "batch_kernels.py", "pixel_kernels.py"}
    for mod in kernels:
        assert mod.resolve() in hashed, f"{mod.relative_to(PKG)} has kernels but is not in KERNEL_SOURCES"
        for dep in _relative_imports(mod):
            assert dep.resolve() in hashed, (f"{mod.relative_to(PKG)} imports {dep.relative_to(PKG)}, "
                                             "whose functions/constants it may compile in: add it to KERNEL_SOURCES")


def test_kernels_are_decorated_through_kernel_cache():
    for mod in _package_modules():
        if mod.name == "kernel_cache.py":
            continue
        text = mod.read_text()
        assert "numba.njit" not in text and "from numba import njit" not in text, (
            f"{mod.relative_to(PKG)}: decorate kernels with kernel_cache.njit (its cache follows their sources)")


def test_makefile_rebuilds_the_cache_on_the_same_sources():
    text = (ROOT / "Makefile").read_text()
    m = re.search(r"KERNEL_SOURCES := \$\(addprefix sls_uq_monitor/sls_uq_monitor/,(.*?)\)", text, re.S)
    assert m, "Makefile: KERNEL_SOURCES not found"
    assert sorted(m.group(1).replace("\\", " ").split()) == sorted(KERNEL_SOURCES)


def test_a_change_to_any_source_changes_the_cache_directory(tmp_path):
    copy = tmp_path / "pkg"
    for rel in KERNEL_SOURCES:
        (copy / rel).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy(HERE / rel, copy / rel)
    base = kernel_cache.source_hash(copy)
    assert base == kernel_cache.source_hash(HERE)
    seen = {base}
    for rel in KERNEL_SOURCES:
        p = copy / rel
        old = p.read_bytes()
        p.write_bytes(old + b"\n# edited\n")
        h = kernel_cache.source_hash(copy)
        assert h not in seen, rel
        seen.add(h)
        p.write_bytes(old)
    assert kernel_cache.source_hash(copy) == base


def test_kernel_cached_in_its_directory_and_numba_config_restored():
    from numba.core import config

    before = config.CACHE_DIR

    @kernel_cache.njit(error_model="numpy")
    def twice(x):
        return 2.0 * x

    assert twice(1.5) == 3.0
    assert config.CACHE_DIR == before
    assert twice._cache._cache_path.startswith(kernel_cache.cache_dir())
    assert Path(kernel_cache.cache_dir()).name == f"kernels-{kernel_cache.source_hash()}"
