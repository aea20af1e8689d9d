"""Every public name of factors/ has a docstring, and no docstring points at a missing file."""
from __future__ import annotations

import ast
import importlib
import inspect
import pkgutil
import re
from pathlib import Path

import factors

ROOT = Path(__file__).resolve().parents[1]


def _modules():
    for m in pkgutil.iter_modules(factors.__path__):
        if not m.name.startswith("_"):
            yield importlib.import_module(f"factors.{m.name}")


def _public(module):
    """(qualified name, object) of the functions, classes and their methods/properties that the
    module defines and does not mark private (a leading underscore)."""
    for name, obj in vars(module).items():
        if name.startswith("_") or getattr(obj, "__module__", None) != module.__name__:
            continue
        if inspect.isfunction(obj):
            yield f"{module.__name__}.{name}", obj
        elif inspect.isclass(obj):
            yield f"{module.__name__}.{name}", obj
            # its own members and those inherited from factors/ classes (e.g. a private base)
            members = {}
            for base in reversed(obj.__mro__):
                if base.__module__.startswith("factors."):
                    members.update(vars(base))
            for mname, m in members.items():
                if mname.startswith("_"):
                    continue
                if isinstance(m, (staticmethod, classmethod)):
                    m = m.__func__
                if isinstance(m, property):
                    m = m.fget
                if inspect.isfunction(m):
                    yield f"{module.__name__}.{name}.{mname}", m


def test_every_public_name_has_a_docstring():
    names = [n for mod in _modules() for n, _ in _public(mod)]
    assert len(names) > 150  # the walk finds the API (a broken walk would pass trivially)
    missing = [n for mod in _modules() for n, obj in _public(mod) if not (inspect.getdoc(obj) or "").strip()]
    assert missing == [], f"{len(missing)} public names without a docstring: {missing}"


def test_docstrings_point_at_files_that_exist():
    """Paths quoted in any docstring of factors/ (tests/test_noise.py, slam/optimize.py,
    DEVELOPERS.md, ...; private functions included) exist in the repository."""
    pat = re.compile(r"(?<![\w./])((?:(?:factors|slam|tests|examples|benchmarks|data)/[\w./-]*\w)|[\w-]+\.md)\b")
    seen, bad = 0, []
    for f in sorted((ROOT / "factors").glob("*.py")):
        tree = ast.parse(f.read_text())
        nodes = [tree] + [n for n in ast.walk(tree) if isinstance(n, (ast.FunctionDef, ast.AsyncFunctionDef,
                                                                        ast.ClassDef))]
        for node in nodes:
            doc = ast.get_docstring(node) or ""
            for path in pat.findall(doc):
                seen += 1
                if not (ROOT / path).exists():
                    bad.append(f"factors/{f.name}: {path}")
            bad += [f"factors/{f.name}: {p} (outside the repository)" for p in re.findall(r"\.\./[\w./-]+", doc)]
    assert seen >= 5  # the pattern finds the references there are (a broken one would pass trivially)
    assert bad == [], bad
