"""The package's structure: its import graph is a DAG that follows the data flow, the result-reading and
plotting modules do not start JAX, and imports sit at the top of modules (except the optional MuJoCo, the
CLI's start-up and the package's lazy exports)."""
import ast
import pathlib
import re
import subprocess
import sys

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1] / "jaxbiped"
# the packages' lazy exports (__init__.py; the CLI loads a command's handler by importlib, no import statement),
# mujoco, and store.py's xarray (0.5 s a sweep needs only at its end)
LOCAL_IMPORTS_ALLOWED = {"__init__.py", "mjcf.py", "bench.py", "transfer.py", "store.py"}


def _modules():
    for p in ROOT.rglob("*.py"):
        name = ".".join(p.relative_to(ROOT.parent).with_suffix("").parts).removesuffix(".__init__")
        yield name, p, ast.parse(p.read_text())


def _graph():
    g = {}
    for name, _, tree in _modules():
        deps = set()
        for node in tree.body:
            if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("jaxbiped"):
                for a in node.names:
                    full = f"{node.module}.{a.name}"
                    sub = ROOT.parent / full.replace(".", "/")
                    deps.add(full if sub.with_suffix(".py").exists() or sub.is_dir() else node.module)
            elif isinstance(node, ast.Import):
                deps |= {a.name for a in node.names if a.name.startswith("jaxbiped")}
        g[name] = deps - {name}
    return g


def test_import_graph_has_no_cycle():
    g = _graph()
    state = {}

    def visit(n, path):
        state[n] = "open"
        for d in g.get(n, ()):
            assert state.get(d) != "open", "import cycle: " + " -> ".join(path + [d])
            if d not in state:
                visit(d, path + [d])
        state[n] = "done"

    for n in g:
        if n not in state:
            visit(n, [n])
    # the layers: physics needs only params and the error types (and itself); nothing below the study layer
    # imports it or plots
    for n, deps in g.items():
        if n.startswith("jaxbiped.physics") or n == "jaxbiped.params":
            assert all(d.startswith("jaxbiped.physics") or d in ("jaxbiped.params", "jaxbiped.errors")
                       for d in deps), (n, deps)
        if n in ("jaxbiped.pipeline", "jaxbiped.metrics", "jaxbiped.engine") or n.startswith("jaxbiped.physics"):
            assert not any(d.startswith(("jaxbiped.study", "jaxbiped.plots", "jaxbiped.cli")) for d in deps), (n, deps)


def test_imports_at_module_top():
    bad = []
    for name, p, tree in _modules():
        if p.name in LOCAL_IMPORTS_ALLOWED:
            continue
        for node in ast.walk(tree):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                bad += [f"{name}.{node.name}" for sub in ast.walk(node) if isinstance(sub, (ast.Import, ast.ImportFrom))]
    assert not bad, f"function-local imports: {bad}"


@pytest.mark.slow
def test_result_reading_and_plots_do_not_start_jax():
    code = ("import sys, jaxbiped, jaxbiped.study.store, jaxbiped.plots.maps, jaxbiped.plots.paper, "
            "jaxbiped.plots.single; print(sorted(m for m in sys.modules if m == 'jax' or m.startswith('jax.')))")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "[]", r.stdout


MAX_MODULE_LINES = 600
MAX_FUNCTION_LINES = 80
# templates: a function whose body is one document written out (the MJCF model)
LONG_FUNCTIONS_ALLOWED = {"jaxbiped.mjcf.to_mjcf"}


def test_modules_and_functions_stay_small():
    """One concern per module: no module over 600 lines, no function over 80 (templates aside)."""
    long_modules, long_functions = [], []
    for name, p, tree in _modules():
        n = len(p.read_text().splitlines())
        if n > MAX_MODULE_LINES:
            long_modules.append(f"{name} ({n} lines)")
        for node in ast.walk(tree):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                length = node.end_lineno - node.lineno + 1
                if length > MAX_FUNCTION_LINES and f"{name}.{node.name}" not in LONG_FUNCTIONS_ALLOWED:
                    long_functions.append(f"{name}.{node.name} ({length} lines)")
    assert not long_modules, f"modules over {MAX_MODULE_LINES} lines: {long_modules}"
    assert not long_functions, f"functions over {MAX_FUNCTION_LINES} lines: {long_functions}"


def test_no_folder_imports_a_folder_above_it():
    """The layers, bottom up: params and physics; pipeline, metrics, mjcf; engine; study; plots; cli. Plots may
    read study results; study does not draw; nothing but the CLI imports the CLI."""
    order = ["jaxbiped.params", "jaxbiped.physics", "jaxbiped.pipeline", "jaxbiped.metrics", "jaxbiped.mjcf",
             "jaxbiped.engine", "jaxbiped.study", "jaxbiped.plots", "jaxbiped.cli"]

    def layer(n):
        hits = [i for i, p in enumerate(order) if n == p or n.startswith(p + ".")]
        return hits[0] if hits else None

    bad = []
    for n, deps in _graph().items():
        ln = layer(n)
        for d in deps:
            ld = layer(d)
            if ln is not None and ld is not None and ld > ln:
                bad.append(f"{n} -> {d}")
    assert not bad, f"imports of a layer above: {bad}"


def _tracked_files():
    out = subprocess.run(["git", "ls-files"], cwd=ROOT.parent, capture_output=True, text=True)
    if out.returncode != 0:
        pytest.skip("not a git checkout")
    return [ROOT.parent / f for f in out.stdout.splitlines()]


def test_the_tree_does_not_name_development_rounds():
    """The repository says what the software does, and cites docs/, a date or a commit: never a round of its
    development (the words are assembled here so that this file does not match itself)."""
    words = re.compile(r"\b(" + "sess" + "ions?|iss" + r"ues?) #?[0-9]", re.IGNORECASE)
    bad = []
    for f in _tracked_files():
        if not f.is_file() or f.suffix in (".png", ".pdf", ".gif", ".zarr"):
            continue
        try:
            text = f.read_text()
        except UnicodeDecodeError:
            continue
        bad += [f"{f.relative_to(ROOT.parent)}:{i}" for i, line in enumerate(text.splitlines(), 1)
                if words.search(line)]
    assert not bad, f"lines naming a development round: {bad[:20]}"


def test_every_record_is_cited():
    """Every file under analysis/ (records, scripts, specs) is cited by docs/results.md, docs/performance.md or
    analysis/benchmarks/README.md (or, for a file in a folder, the folder is)."""
    root = ROOT.parent
    citing = [root / "docs" / "results.md", root / "docs" / "performance.md",
              root / "analysis" / "benchmarks" / "README.md"]
    text = "\n".join(p.read_text() for p in citing if p.exists())
    uncited = []
    for f in _tracked_files():
        rel = f.relative_to(root)
        if rel.parts[0] != "analysis" or f.name == "README.md":
            continue
        # cited by its name (or its stem: "record.txt, .json"), or by the folder it lies in below the records'
        # own folder (a tuning run's folder)
        names = [f.name, f.stem + "."] + [part + "/" for part in rel.parts[2:-1]]
        if not any(n in text for n in names):
            uncited.append(rel.as_posix())
    assert not uncited, f"records no document cites: {uncited}"


def test_no_function_imports_the_package():
    """Every module imports the package's modules at its top; the CLI loads the chosen command's handler by
    ``importlib`` (its one lazy step), and the packages' faces load their names on first use."""
    bad = []
    for name, p, tree in _modules():
        for node in ast.walk(tree):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                for sub in ast.walk(node):
                    mods = ([sub.module or ""] if isinstance(sub, ast.ImportFrom)
                            else [a.name for a in sub.names] if isinstance(sub, ast.Import) else [])
                    bad += [f"{name}.{node.name}: {m}" for m in mods if m.startswith("jaxbiped")]
    assert not bad, f"function-local imports of the package: {bad}"
