"""The command line's start-up: the overall parser and help start neither JAX nor matplotlib, the commands
that read saved results never import JAX, every plots module imports without JAX, and each command's module
holds its parser and its handler."""
import importlib
import os
import subprocess
import sys

import pytest

from jaxbiped import cli, plots


def _modules_after(code):
    """The heavy modules (jax, matplotlib, the study's simulation) a fresh interpreter has after ``code``."""
    probe = (code + "\nimport sys\nprint(sorted(m for m in sys.modules if m in ('jax', 'matplotlib', "
             "'jaxbiped.pipeline', 'jaxbiped.study.runner')))")
    r = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    return r.stdout.strip().splitlines()[-1]


def test_every_command_has_a_parser_and_a_handler():
    names = list(cli.COMMANDS)
    sub = next(a for a in cli.build_parser()._actions if a.dest == "command")
    assert list(sub.choices) == names
    for n in names:
        module = importlib.import_module(f"jaxbiped.cli.{n}")
        assert callable(module.run), n
        full = next(a for a in cli.build_parser(n, module)._actions if a.dest == "command").choices[n]
        assert any(a.option_strings for a in full._actions if a.dest != "help"), n  # its own options
    assert cli.JAX_FREE <= set(names)


@pytest.mark.slow
def test_the_overall_parser_and_help_start_neither_jax_nor_matplotlib():
    assert _modules_after("from jaxbiped import cli\ncli.build_parser()") == "[]"
    assert _modules_after("from jaxbiped import cli\ntry:\n    cli.main(['--help'])\n"
                          "except SystemExit:\n    pass") == "[]"
    assert "jax'" not in _modules_after("from jaxbiped import cli\ntry:\n    cli.main(['compare', '--help'])\n"
                                        "except SystemExit:\n    pass")


@pytest.mark.slow
def test_result_reading_commands_do_not_import_jax(tmp_path):
    code = (f"from jaxbiped import cli\nassert cli.main(['compare', {str(tmp_path / 'missing.zarr')!r}, '--a', "
            f"'none', '--b', 'quintic']) == 2\nassert cli.main(['summary', {str(tmp_path / 'missing.zarr')!r}]) == 2")
    assert "jax'" not in _modules_after(code)


@pytest.mark.slow
def test_every_plots_module_imports_without_jax():
    code = "\n".join(f"import jaxbiped.plots.{m}" for m in plots.MODULES)
    assert _modules_after(code) == "['matplotlib']"


@pytest.mark.slow
def test_a_bad_environment_is_a_one_line_error():
    """A bad JAXBIPED_ELEMENTARY (read when the physics is imported) or JAXBIPED_EMITTERS stops a simulating
    command with one line and exit status 2, before any work."""
    import os

    for var, value in (("JAXBIPED_ELEMENTARY", "fast"), ("JAXBIPED_EMITTERS", "fast")):
        env = {**os.environ, var: value}
        r = subprocess.run([sys.executable, "-m", "jaxbiped", "sweep", "sweeps/default.toml", "--out",
                            "/nonexistent/x"], capture_output=True, text=True, timeout=120, env=env)
        assert r.returncode == 2, r.stderr
        assert r.stderr.strip().splitlines() == [f"jaxbiped sweep: error: {var} must be "
                                                 f"{'vector or xla' if 'ELEM' in var else 'classic or mlir'}, "
                                                 f"not 'fast'"], r.stderr
