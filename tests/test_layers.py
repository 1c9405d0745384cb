"""The house rules on imports (issue 10, DESIGN 8), checked on the source tree.

- The import-linter contracts of ``.importlinter`` (layers, no circles, pure physics, a
  generic UKF core) hold; and they are not vacuous: a copy of the package with one
  wrong-way import added (inside a function, where the old code hid them) breaks them.
- No private (``_name``) import across packages.
- Imports at module top: an import inside a function is of a heavy optional module
  (:data:`LAZY_OK`) and says so in a comment ("lazy") on its line or the line above.
"""

from __future__ import annotations

import ast
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

import endostate

ROOT = Path(__file__).resolve().parents[1]
CONFIG = ROOT / ".importlinter"
PACKAGE = Path(endostate.__file__).resolve().parent  # the tree this test process imports

#: Modules that may be imported inside a function (with a comment saying "lazy"): slow to
#: import and needed by few calls.
LAZY_OK = ("arviz", "distributed", "dask", "matplotlib")

#: Function-level imports in files of other engineers, (file, module): each removed at the
#: merge of issue 10 (an entry no longer found fails the test, so the list only shrinks).
KNOWN_LAZY: set[tuple[str, str]] = set()
#: Private names imported across packages, "file: module.name": removed at the merge.
KNOWN_PRIVATE: set[str] = set()


def _lint(src: Path, config: Path, cwd: Path) -> subprocess.CompletedProcess:
    """lint-imports on the package under ``src`` (a fresh process, no cache)."""
    code = ("import sys; from importlinter.cli import lint_imports; "
            "sys.exit(lint_imports(config_filename=sys.argv[1], no_cache=True, no_logo=True))")
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    env["PYTHONPATH"] = str(src)
    return subprocess.run([sys.executable, "-c", code, str(config)], cwd=cwd, env=env,
                          capture_output=True, text=True, timeout=120)


def test_import_contracts_hold():
    res = _lint(PACKAGE.parent, CONFIG, ROOT)
    assert res.returncode == 0, res.stdout + res.stderr
    assert "0 broken" in res.stdout


@pytest.mark.parametrize("where, added, expected", [
    # a lazy import, inside a function, from the bottom of the stack to the top
    ("params.py", "\n\ndef _wrong():\n    from endostate.sim import world  # noqa\n",
     "endostate.params is not allowed to import endostate.sim"),
    # a module-level import of the simulator from below it
    ("calibrate/features.py", "\nimport endostate.sim.world  # noqa\n",
     "endostate.calibrate is not allowed to import endostate.sim"),
    # one of two independent parts importing the other
    ("report/__init__.py", "\n\ndef _wrong():\n    import endostate.sim.features  # noqa\n",
     "endostate.report is not allowed to import endostate.sim"),
    # a circle inside one package
    ("validation/levels.py", "\n\ndef _wrong():\n    import endostate.validation.coverage  # noqa\n",
     "No cycles are allowed in endostate.validation"),
    # physics reading files
    ("physics/kinematics.py", "\nfrom endostate import io  # noqa\n",
     "endostate.physics is not allowed to import endostate.io"),
])
def test_a_wrong_way_import_breaks_the_contracts(tmp_path, where, added, expected):
    src = tmp_path / "src"
    shutil.copytree(PACKAGE, src / "endostate",
                    ignore=shutil.ignore_patterns("__pycache__", "*.pyc"))
    target = src / "endostate" / where
    target.write_text(target.read_text(encoding="utf-8") + added, encoding="utf-8")
    shutil.copy(CONFIG, tmp_path / ".importlinter")
    res = _lint(src, tmp_path / ".importlinter", tmp_path)
    assert res.returncode != 0, res.stdout + res.stderr
    assert expected in res.stdout, res.stdout + res.stderr


def _sources():
    for path in sorted(PACKAGE.rglob("*.py")):
        yield path, path.relative_to(PACKAGE).as_posix()


def _package_of(module: str) -> str:
    """endostate.calibrate.fit -> endostate.calibrate; endostate.io -> endostate.io."""
    parts = module.split(".")
    return ".".join(parts[:2])


def _is_module(name: str) -> bool:
    rel = Path(*name.split(".")[1:])
    return (PACKAGE / rel).with_suffix(".py").is_file() or (PACKAGE / rel / "__init__.py").is_file()


def _private(name: str) -> bool:
    return name.startswith("_") and not name.startswith("__")


def _module_name(rel: str) -> str:
    name = "endostate." + rel[:-3].replace("/", ".")
    return name.removesuffix(".__init__")


def test_imports_are_at_module_top():
    found, bad = set(), []
    for path, rel in _sources():
        text = path.read_text(encoding="utf-8")
        lines = text.splitlines()
        for fn in ast.walk(ast.parse(text)):
            if not isinstance(fn, (ast.FunctionDef, ast.AsyncFunctionDef)):
                continue
            for node in ast.walk(fn):
                if not isinstance(node, (ast.Import, ast.ImportFrom)):
                    continue
                modules = ([a.name for a in node.names] if isinstance(node, ast.Import)
                           else [node.module or ""])
                for module in modules:
                    if (rel, module) in KNOWN_LAZY:
                        found.add((rel, module))
                        continue
                    near = " ".join(lines[max(node.lineno - 2, 0):node.lineno])
                    if module.split(".")[0] in LAZY_OK and "lazy" in near:
                        continue
                    bad.append(f"{rel}:{node.lineno}: import of {module} inside a function")
    assert not bad, "\n".join(bad)
    assert not KNOWN_LAZY - found, f"no longer found (delete from KNOWN_LAZY): {KNOWN_LAZY - found}"


def test_no_private_names_across_packages():
    found, bad = set(), []
    for path, rel in _sources():
        mine = _package_of(_module_name(rel))
        tree = ast.parse(path.read_text(encoding="utf-8"))
        aliases: dict[str, str] = {}  # local name -> endostate module of another package
        for node in ast.walk(tree):
            if isinstance(node, ast.ImportFrom) and (node.module or "").startswith("endostate"):
                for a in node.names:
                    full = f"{node.module}.{a.name}"
                    if _package_of(full) != mine and _is_module(full):
                        aliases[a.asname or a.name] = full
                    if _private(a.name) and _package_of(node.module) != mine:
                        bad.append(f"{rel}: {full}")
            elif isinstance(node, ast.Import):
                for a in node.names:
                    if a.name.startswith("endostate") and _package_of(a.name) != mine and a.asname:
                        aliases[a.asname] = a.name
        for node in ast.walk(tree):
            if (isinstance(node, ast.Attribute) and _private(node.attr)
                    and isinstance(node.value, ast.Name)
                    and node.value.id in aliases):
                bad.append(f"{rel}: {aliases[node.value.id]}.{node.attr}")
    for entry in set(bad) & KNOWN_PRIVATE:
        found.add(entry)
    rest = sorted(set(bad) - KNOWN_PRIVATE)
    assert not rest, "\n".join(rest)
    assert not KNOWN_PRIVATE - found, f"no longer found: {KNOWN_PRIVATE - found}"


def test_importing_any_module_switches_jax_to_float64():
    """The package-level switch of endostate/__init__.py (docs/decisions.md): a fresh
    process that imports one deep module computes in float64."""
    code = ("import jax, jax.numpy as jnp; before = jax.config.jax_enable_x64; "
            "import endostate.physics.kinematics; "
            "assert not before and jax.config.jax_enable_x64; "
            "assert jnp.asarray(1.0).dtype == jnp.float64")
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "JAX_ENABLE_X64")}
    env["PYTHONPATH"] = str(PACKAGE.parent)
    res = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True,
                         timeout=120)
    assert res.returncode == 0, res.stderr


def test_arviz_is_imported_late_and_quietly(tmp_path):
    """The command line starts without arviz (about a second of import), and the one
    place that imports it (:func:`endostate.io.import_arviz`) silences arviz's
    import-time FutureWarning, which it prints on the first import of each day (its stamp
    lives in the user cache directory, here a fresh one, so the warning is due)."""
    code = ("import sys, endostate.cli, endostate.report.data; "
            "assert 'arviz' not in sys.modules, 'arviz imported at start-up'; "
            "from endostate.io import import_arviz; import_arviz()")
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    env.update(PYTHONPATH=str(PACKAGE.parent), XDG_CACHE_HOME=str(tmp_path), MPLBACKEND="Agg")
    res = subprocess.run([sys.executable, "-W", "default", "-c", code], env=env,
                         capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    assert res.stderr == ""
