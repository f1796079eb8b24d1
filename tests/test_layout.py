"""The package's structure: its import graph is a DAG that follows the data flow, the result-reading and
plotting modules do not start JAX, and imports sit at the top of modules (except the optional MuJoCo, the
CLI's start-up and the package's lazy exports)."""
import ast
import pathlib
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
    # the layers: physics needs only params (and itself); nothing below the study layer imports it or plots
    for n, deps in g.items():
        if n.startswith("jaxbiped.physics") or n == "jaxbiped.params":
            assert all(d.startswith("jaxbiped.physics") or d == "jaxbiped.params" for d in deps), (n, deps)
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
