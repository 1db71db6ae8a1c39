"""The package's layout keeps the layers of docs/design.md: a source scan, no imports executed.

Every `import` of every module under spinnet_jax/ is read with `ast`, the ones inside functions
(lazy imports) included, and mapped to its unit: a subpackage (`descriptor`, `registration`, ...)
or a top-level module (`api`, `io`, ...), `spinnet_jax` itself being the package's `__init__`.
A unit may import only units of lower layers (LAYERS, the table of docs/design.md, which this test
reads back); the few lazy imports that go upward are listed in UPWARD_EXCEPTIONS with their
reason, and must stay lazy.
"""

from __future__ import annotations

import ast
import dataclasses
import pathlib
import re

from helpers import REPO_ROOT as REPO

PACKAGE = REPO / "spinnet_jax"

# Lowest first. A unit may import its own modules and any unit of a lower layer, nothing else.
LAYERS: tuple[tuple[str, ...], ...] = (
    ("errors", "version", "progress", "files"),
    ("keypoints", "distributed", "weights"),
    ("descriptor",),
    ("api",),
    ("storage", "exporting"),
    ("registration", "io"),
    ("datasets",),
    ("evaluation", "training"),
    ("spinnet_jax",),
    ("cli",),
    ("selfcheck",),
)
ALLOWED: dict[str, frozenset[str]] = {
    unit: frozenset(u for lower in LAYERS[:level] for u in lower)
    for level, layer in enumerate(LAYERS) for unit in layer}

# (importing module, imported module): imports that go to a higher layer. Each must be lazy (inside
# a function), so importing the lower module never imports the higher one.
UPWARD_EXCEPTIONS: set[tuple[str, str]] = set()

# Top-level modules that do not count against the limit (the package's own plumbing).
FREE_TOP_LEVEL = {"__init__", "version", "errors"}
MAX_OTHER_TOP_LEVEL = 8

# Subpackage __init__ files that may hold code (and so imports): none.
INIT_WITH_CODE: set[str] = set()


@dataclasses.dataclass(frozen=True)
class Import:
  importer: str  # dotted module name
  target: str  # dotted name of the module imported (or the package, for its attributes)
  line: int
  lazy: bool  # inside a function or method
  level: int  # relative import level (0: absolute)


def unit_of(module: str) -> str:
  parts = module.split(".")
  return parts[1] if len(parts) > 1 else parts[0]


def _is_module(dotted: str, package_root: pathlib.Path) -> bool:
  parts = dotted.split(".")[1:]
  path = package_root.joinpath(*parts) if parts else package_root
  return path.with_suffix(".py").is_file() or (path / "__init__.py").is_file()


def imports_of(module: str, source: str, *, is_package: bool = False,
               package_root: pathlib.Path = PACKAGE, known=frozenset()) -> list[Import]:
  """Every import statement in `source`, the ones inside functions (lazy) and under
  `if TYPE_CHECKING:` included; `known` names modules besides the files under package_root."""
  found = []

  def visit(node: ast.AST, lazy: bool) -> None:
    for child in ast.iter_child_nodes(node):
      inner = lazy or isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda))
      if isinstance(child, ast.Import):
        for alias in child.names:
          found.append(Import(module, alias.name, child.lineno, lazy, 0))
      elif isinstance(child, ast.ImportFrom):
        if child.level:
          base = module.split(".")
          base = base[:len(base) - child.level + (1 if is_package else 0)]
          stem = ".".join(base + ([child.module] if child.module else []))
        else:
          stem = child.module
        for alias in child.names:
          # `from spinnet_jax.x import y` imports module x.y when y is one, else x's attribute y.
          candidate = f"{stem}.{alias.name}"
          target = (candidate if candidate.startswith("spinnet_jax")
                    and (candidate in known or _is_module(candidate, package_root)) else stem)
          found.append(Import(module, target, child.lineno, lazy, child.level))
      visit(child, inner)

  visit(ast.parse(source), False)
  return found


def package_modules(root: pathlib.Path = PACKAGE) -> dict[str, tuple[str, bool]]:
  """{dotted module name: (source, is_package)} for every .py file under spinnet_jax/."""
  modules = {}
  for path in sorted(root.rglob("*.py")):
    parts = path.relative_to(root.parent).with_suffix("").parts
    is_package = parts[-1] == "__init__"
    modules[".".join(parts[:-1] if is_package else parts)] = (path.read_text(), is_package)
  return modules


def check(modules: dict[str, tuple[str, bool]], *, layers=LAYERS,
          exceptions=UPWARD_EXCEPTIONS, init_with_code=INIT_WITH_CODE) -> list[str]:
  """The layout rules broken by `modules` ({name: (source, is_package)}), as readable lines."""
  allowed = {unit: {u for lower in layers[:level] for u in lower}
             for level, layer in enumerate(layers) for unit in layer}
  problems = []
  graph: dict[str, set[str]] = {}
  inside: dict[str, set[str]] = {}  # module -> modules of its own unit it imports
  for module, (source, is_package) in modules.items():
    unit = unit_of(module)
    if unit not in allowed:
      problems.append(f"{module}: its unit {unit!r} is in no layer of LAYERS (docs/design.md)")
      continue
    for imp in imports_of(module, source, is_package=is_package, known=frozenset(modules)):
      where = f"{module}:{imp.line}"
      if imp.level > 1:
        problems.append(f"{where}: relative import that climbs ({'.' * imp.level})")
      if not imp.target.startswith("spinnet_jax"):
        continue
      if is_package and module != "spinnet_jax" and module not in init_with_code:
        problems.append(f"{where}: the subpackage's __init__ imports {imp.target}")
      target_unit = unit_of(imp.target)
      if target_unit == unit:
        if imp.target != module and imp.target in modules:
          inside.setdefault(module, set()).add(imp.target)
        continue
      excepted = (module, imp.target) in exceptions
      if excepted and not imp.lazy:
        problems.append(f"{where}: {imp.target} is an allowed upward import only if lazy")
      if not excepted:
        graph.setdefault(unit, set()).add(target_unit)
        if target_unit not in allowed[unit]:
          problems.append(f"{where}: {unit} may not import {target_unit} ({imp.target}"
                          f"{', lazily' if imp.lazy else ''})")
  problems += [f"import cycle between units: {' -> '.join(c)}" for c in cycles(graph)]
  # Inside a unit too: every import counts, lazy and type-only ones (`if TYPE_CHECKING:`)
  # included, so a circle cannot hide behind an import moved into a function.
  problems += [f"import cycle inside {unit_of(c[0])}: {' -> '.join(c)}" for c in cycles(inside)]
  return problems


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
  """One cycle per strongly connected part of `graph` that has several nodes (or a self-loop)."""
  found, state, stack = [], {}, []

  def visit(node: str) -> None:
    state[node] = "open"
    stack.append(node)
    for nxt in sorted(graph.get(node, ())):
      if state.get(nxt) == "open":
        found.append(stack[stack.index(nxt):] + [nxt])
      elif nxt not in state:
        visit(nxt)
    stack.pop()
    state[node] = "done"

  for node in sorted(graph):
    if node not in state:
      visit(node)
  return found


def test_the_package_keeps_its_layers():
  problems = check(package_modules())
  assert not problems, "\n".join(problems)


def test_every_exception_is_still_a_lazy_import():
  imports = {(i.importer, i.target): i for m, (s, p) in package_modules().items()
             for i in imports_of(m, s, is_package=p)}
  for edge in UPWARD_EXCEPTIONS:
    assert edge in imports, f"{edge} is no longer imported: drop it from UPWARD_EXCEPTIONS"
    assert imports[edge].lazy, edge


def test_few_top_level_modules():
  names = {p.stem for p in PACKAGE.glob("*.py")}
  others = sorted(names - FREE_TOP_LEVEL)
  assert len(others) <= MAX_OTHER_TOP_LEVEL, others
  assert set(others) <= set(ALLOWED), f"top-level modules in no layer: {set(others) - set(ALLOWED)}"


def test_every_subpackage_is_in_a_layer():
  subpackages = {p.parent.name for p in PACKAGE.glob("*/__init__.py")}
  assert subpackages <= set(ALLOWED), subpackages - set(ALLOWED)


def test_design_md_has_the_same_layers():
  """docs/design.md's layer table lists the units of LAYERS, layer by layer."""
  text = (REPO / "docs" / "design.md").read_text()
  rows = re.findall(r"^\| *(\d+) *\|([^|]*)\|", text, flags=re.M)
  documented = {int(level): tuple(re.findall(r"`([\w.]+)`", units)) for level, units in rows}
  assert documented == dict(enumerate(LAYERS)), documented
  subpackages = {p.parent.name for p in PACKAGE.glob("*/__init__.py")}
  for name in subpackages:
    assert f"{name}/" in text, f"docs/design.md's tree does not show {name}/"
  for importer, target in UPWARD_EXCEPTIONS:
    assert importer in text and target in text, (importer, target)


# The checker itself: each rule reports a synthetic module that breaks it.

def test_the_checker_reports_a_forbidden_lazy_import():
  fake = {"spinnet_jax.descriptor.fake": (
      "import numpy\n\ndef f():\n  from spinnet_jax.registration import pipeline\n", False)}
  problems = check(fake)
  assert len(problems) == 1 and "descriptor may not import registration" in problems[0], problems
  assert "lazily" in problems[0] and "fake:4" in problems[0]


def test_the_checker_reports_a_forbidden_module_level_import():
  fake = {"spinnet_jax.weights.fake": ("from spinnet_jax.descriptor.network import SpinNet\n",
                                       False)}
  assert any("weights may not import descriptor" in p for p in check(fake)), check(fake)


def test_the_checker_reports_a_climbing_relative_import():
  fake = {"spinnet_jax.descriptor.fake": ("from ..registration import pipeline\n", False)}
  problems = check(fake)
  assert any("relative import that climbs" in p for p in problems), problems
  assert any("descriptor may not import registration" in p for p in problems), problems


def test_the_checker_reports_an_import_in_a_subpackage_init():
  fake = {"spinnet_jax.storage": ('"""Storage."""\nfrom spinnet_jax.storage import io\n', True)}
  assert any("__init__ imports" in p for p in check(fake)), check(fake)


def test_the_checker_reports_a_cycle_and_an_eager_exception():
  layers = (("a", "b"),)
  fake = {"spinnet_jax.a.x": ("from spinnet_jax.b import y\n", False),
          "spinnet_jax.b.y": ("from spinnet_jax.a import x\n", False)}
  assert any("cycle" in p for p in check(fake, layers=layers)), check(fake, layers=layers)
  exceptions = {("spinnet_jax.b.y", "spinnet_jax.a.x")}
  assert any("only if lazy" in p for p in check(fake, layers=layers, exceptions=exceptions))
  assert cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == [["a", "b", "c", "a"]]
  assert cycles({"a": {"b"}, "b": {"c"}}) == []


def test_the_checker_reports_a_cycle_inside_a_unit_lazy_and_type_only_imports_included():
  fake = {"spinnet_jax.registration.a": ("from spinnet_jax.registration import b\n", False),
          "spinnet_jax.registration.b": ("def f():\n  from spinnet_jax.registration import c\n",
                                         False),
          "spinnet_jax.registration.c": ("from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n"
                                         "  from spinnet_jax.registration.a import Thing\n", False)}
  problems = check(fake)
  assert problems == ["import cycle inside registration: spinnet_jax.registration.a -> "
                      "spinnet_jax.registration.b -> spinnet_jax.registration.c -> "
                      "spinnet_jax.registration.a"], problems
  del fake["spinnet_jax.registration.c"]
  assert check(fake) == []


def test_the_checker_reports_a_unit_in_no_layer():
  fake = {"spinnet_jax.newthing.x": ("import numpy\n", False)}
  assert any("in no layer" in p for p in check(fake)), check(fake)


def _calls(name: str) -> list[str]:
  """Modules of the package that call `name(` (definitions and docstrings aside)."""
  found = []
  for path in sorted(PACKAGE.rglob("*.py")):
    tree = ast.parse(path.read_text())
    for node in ast.walk(tree):
      if isinstance(node, ast.Call):
        func = node.func
        called = func.attr if isinstance(func, ast.Attribute) else getattr(func, "id", "")
        if called == name:
          found.append(path.relative_to(PACKAGE).as_posix())
  return sorted(set(found))


def test_one_home_for_each_registration_step():
  """The estimator is called in one place (`estimation.estimate`, which register and the
  benchmarks run: the runner once wrote its own SC2 call), and clouds are thinned by voxels in
  one place (`keypoints.voxel_rows`: clouds.py and the runner each had a copy)."""
  assert _calls("sc2_pcr") == ["registration/estimation.py"]
  assert set(_calls("estimate")) >= {"registration/pipeline.py", "evaluation/runner.py"}
  grids = [path.relative_to(PACKAGE).as_posix() for path in sorted(PACKAGE.rglob("*.py"))
           if "return_index=True" in path.read_text() and "voxel" in path.read_text()]
  assert grids == ["keypoints.py"], grids
  import spinnet_jax  # pylint: disable=g-import-not-at-top
  assert issubclass(spinnet_jax.RegistrationError, RuntimeError)  # catchable by a public name
