"""The package's layers, read from the sources (ast, nothing imported): imports go one way only.

    base -> core -> formats -> models -> matching -> objectives -> optim -> datasets, viz
         -> pipeline -> app

A module may import modules of its own layer and of the layers before it, never after it.
``formats`` (file readers and writers) therefore know nothing of models; synthetic data
(``datasets``) and previews (``viz``) are used only by the pipeline's outputs and the app.
Besides the order:

* open3d is imported only through ``md_classic._open3d``, and that only inside functions
  (importing it costs 0.5-1.3 s; a fit that chose embreex never pays it);
* torch only in ``md_classic.reference``, which other modules import only inside functions;
* no module imports another package's private (``_name``) names.

Imports are counted wherever they appear (inside functions and ``if TYPE_CHECKING:`` too: a
lazy import is still a dependency). Debts that cannot be paid yet are listed in ALLOWED, each
with its reason; an entry that is no longer needed fails the test, so the list only shrinks.
"""
import ast
import os
import subprocess
import sys
import textwrap
from fnmatch import fnmatch
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "md_classic"

# Lowest first. Patterns are module names relative to md_classic ("" is the package itself).
LAYERS = [
    ("base", ["errors", "_blas_threads", "_open3d", "progress", "testing", "interrupt"]),
    ("core", ["core", "core.*"]),
    ("formats", ["io", "io.*"]),
    ("models", ["models", "models.*"]),
    ("matching", ["matching", "matching.*"]),
    ("objectives", ["objectives", "objectives.*"]),
    ("optim", ["optim", "optim.*", "config"]),
    ("datasets, viz", ["datasets", "datasets.*", "viz", "viz.*"]),
    ("pipeline", ["pipeline", "pipeline.*", "io.outputs"]),
    ("app", ["", "__main__", "cli", "pipeline_cli", "batch", "datasets.demo", "reference", "reference.*"]),
]

# (importer, imported, why it is allowed for now). Imported names are modules, or
# "module.name" for a private name.
ALLOWED = [
    # write_lbs_glb takes an LBSModel and reads its arrays; the import is for the type only
    # (TYPE_CHECKING) since matrix_to_quaternion moved to md_classic.core.rotation. The writer
    # belongs with the models' exports (or the pipeline's outputs) when modules move.
    ("io.lbs_glb", "models.lbs", "a format writer that knows a model (type only)"),
]


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(PACKAGE).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


MODULES = {_module_name(p): p for p in sorted(PACKAGE.rglob("*.py"))}


def layer_of(module: str) -> int:
    # the most specific pattern wins (io.outputs is pipeline, the rest of io formats)
    best = None
    for rank, (_, patterns) in enumerate(LAYERS):
        for pat in patterns:
            if module == pat or (pat.endswith(".*") and fnmatch(module, pat)):
                score = len(pat) - (2 if pat.endswith(".*") else 0) + (1000 if module == pat else 0)
                if best is None or score > best[0]:
                    best = (score, rank)
    if best is None:
        raise KeyError(module)
    return best[1]


def _package_of(module: str, path: Path) -> str:
    return module if path.name == "__init__.py" else module.rpartition(".")[0]


def imports(module: str, path: Path):
    """(imported, lazy, private name or None, line) for each import in the module: ``imported``
    relative to md_classic ("md_classic.x" -> "x"), external top-level names prefixed "ext:";
    ``lazy``: inside a function."""
    tree = ast.parse(path.read_text(encoding="utf-8"))
    pkg = _package_of(module, path)
    out = []

    def visit(node, in_function):
        for child in ast.iter_child_nodes(node):
            lazy = in_function or isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda))
            if isinstance(child, ast.Import):
                for a in child.names:
                    top = a.name.split(".")[0]
                    name = a.name.removeprefix("md_classic").lstrip(".") if top == "md_classic" else "ext:" + top
                    out.append((name, in_function, None, child.lineno))
            elif isinstance(child, ast.ImportFrom):
                if child.level:
                    base = pkg.split(".") if pkg else []
                    base = base[:len(base) - (child.level - 1)] if child.level > 1 else base
                    target = ".".join(base + ([child.module] if child.module else []))
                elif child.module.split(".")[0] == "md_classic":
                    target = child.module.removeprefix("md_classic").lstrip(".")
                else:
                    out.append(("ext:" + child.module.split(".")[0], in_function, None, child.lineno))
                    continue
                for a in child.names:
                    sub = f"{target}.{a.name}" if target else a.name
                    if sub in MODULES:  # `from . import camera`: the submodule
                        out.append((sub, in_function, None, child.lineno))
                    else:
                        private = a.name if a.name.startswith("_") else None
                        out.append((target, in_function, private, child.lineno))
            visit(child, lazy)

    visit(tree, False)
    return out


def _top_package(module: str) -> str:
    return module.split(".")[0] if "." in module else ""


def violations():
    found = []
    for module, path in MODULES.items():
        rank = layer_of(module)
        for imported, lazy, private, line in imports(module, path):
            where = f"md_classic/{path.relative_to(PACKAGE)}:{line}"
            if imported.startswith("ext:"):
                ext = imported[4:]
                if ext == "open3d" and module != "_open3d":
                    found.append((module, "ext:open3d", f"{where}: import open3d through md_classic._open3d"))
                if ext == "torch" and not (module == "reference" or module.startswith("reference.")):
                    found.append((module, "ext:torch", f"{where}: torch outside md_classic.reference"))
                continue
            if imported == "_open3d" and not lazy:
                found.append((module, "_open3d", f"{where}: open3d imported at module level"))
            if (imported == "reference" or imported.startswith("reference.")) and not lazy \
                    and not (module == "reference" or module.startswith("reference.")):
                found.append((module, imported, f"{where}: md_classic.reference imported at module level"))
            if private and _top_package(imported) != _top_package(module):
                found.append((module, f"{imported}.{private}", f"{where}: imports the private {imported}.{private}"))
            if imported in MODULES and layer_of(imported) > rank:
                found.append((module, imported, f"{where}: {LAYERS[rank][0]} module imports "
                                                f"{LAYERS[layer_of(imported)][0]} module {imported}"))
    return found


def test_every_module_has_a_layer():
    unplaced = []
    for m in MODULES:
        try:
            layer_of(m)
        except KeyError:
            unplaced.append(m)
    assert not unplaced, f"modules in no layer (add them to LAYERS in tests/test_layers.py): {unplaced}"


def test_imports_go_one_way():
    allowed = {(a, b) for a, b, _ in ALLOWED}
    bad = [msg for importer, imported, msg in violations() if (importer, imported) not in allowed]
    assert not bad, "layer violations:\n" + "\n".join(bad)


def test_the_allow_list_only_holds_current_debts():
    current = {(a, b) for a, b, _ in violations()}
    stale = [(a, b) for a, b, _ in ALLOWED if (a, b) not in current]
    assert not stale, f"ALLOWED entries no longer needed (remove them): {stale}"


def test_the_reader_sees_violations(tmp_path, monkeypatch):
    """The checks can fail: a core module importing a model, a format importing open3d at
    module level, a private imported across packages."""
    pkg = tmp_path / "md_classic"
    (pkg / "models").mkdir(parents=True)
    (pkg / "io").mkdir()
    (pkg / "core").mkdir()
    for name in ("__init__.py", "models/__init__.py", "models/lbs.py", "io/__init__.py", "core/__init__.py",
                 "_open3d.py"):
        (pkg / name).write_text("")
    (pkg / "core" / "camera.py").write_text("from ..models.lbs import LBSModel\n")
    (pkg / "io" / "mesh.py").write_text("from md_classic._open3d import o3d\nfrom ..models.lbs import _x\n"
                                        "def f():\n    import torch\n")
    monkeypatch.setattr(sys.modules[__name__], "PACKAGE", pkg)
    monkeypatch.setattr(sys.modules[__name__], "MODULES", {_module_name(p): p for p in sorted(pkg.rglob("*.py"))})
    msgs = "\n".join(m for _, _, m in violations())
    assert "core module imports models module models.lbs" in msgs
    assert "md_classic/io/mesh.py:1: open3d imported at module level" in msgs
    assert "private models.lbs._x" in msgs and "formats module imports models module" in msgs
    assert "torch outside md_classic.reference" in msgs


# ----------------------------------------------------------------------------- open3d only when used

BLOCK_OPEN3D = textwrap.dedent("""
    import sys

    class _NoOpen3d:
        def find_spec(self, name, path=None, target=None):
            if name == "open3d" or name.startswith("open3d."):
                raise ImportError("open3d blocked by the test")
            return None

    sys.meta_path.insert(0, _NoOpen3d())
""")


def _python(code: str, cwd=ROOT, timeout=600):
    env = dict(os.environ, OPENBLAS_NUM_THREADS="1", PYTHONPATH=os.pathsep.join([str(ROOT), str(ROOT / "tests")]))
    return subprocess.run([sys.executable, "-c", code], cwd=cwd, env=env, capture_output=True, text=True,
                          timeout=timeout)


def test_the_unit_tests_collect_without_open3d():
    """Collecting the tests (their modules and the test-data generators they import) needs
    no open3d: the generators import it only when they ray-cast."""
    code = BLOCK_OPEN3D + textwrap.dedent("""
        import pytest
        rc = pytest.main(["--collect-only", "-q", "-p", "no:cacheprovider", "tests"])
        assert "open3d" not in sys.modules
        sys.exit(int(rc))
    """)
    r = _python(code)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]


def test_numpy_modules_import_without_open3d():
    mods = ["md_classic", "md_classic.datasets.synthetic", "md_classic.datasets.synthetic_rigs",
            "md_classic.viz.preview", "md_classic.models.vjp", "md_classic.io.outputs", "md_classic.cli",
            "md_classic.datasets.demo"]
    r = _python(BLOCK_OPEN3D + "import importlib\n" + "".join(f"importlib.import_module({m!r})\n" for m in mods)
                + "assert 'open3d' not in sys.modules\n")
    assert r.returncode == 0, r.stderr[-3000:]


@pytest.fixture(scope="module")
def case_files(tmp_path_factory):
    from md_classic.datasets.synthetic import make_case, save_case

    case = make_case(n_frames=6, feature_size=(22, 40), n_channels=8, noise=0.01, mesh_resolution=(12, 16))
    return save_case(case, tmp_path_factory.mktemp("case"))


def test_the_default_cli_fit_with_its_preview_never_imports_open3d(case_files, tmp_path):
    """The default fit chooses embreex (few ray casts); writing its outputs, the preview GIF
    included, must not import open3d either."""
    p = case_files
    code = textwrap.dedent(f"""
        import sys
        from md_classic.cli import main
        rc = main(["fit", "--mesh", {p['mesh']!r}, "--camera", {p['camera']!r}, "--features", {p['features']!r},
                   "--out", {str(tmp_path / 'out')!r}, "--quiet"])
        print("open3d loaded:", "open3d" in sys.modules)
        sys.exit(rc)
    """)
    r = _python(code)
    assert r.returncode == 0, r.stderr[-3000:]
    assert "open3d loaded: False" in r.stdout
    assert (tmp_path / "out" / "preview.gif").stat().st_size > 0
