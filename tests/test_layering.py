"""Imports flow one way (docs/design.md §2): between the top-level packages, between the
subpackages of p3sim_jax, and never into an entry point (a module run as `python -m`)."""

import ast
import os

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
TOP = ("geometry", "p3sim_jax", "data_pipeline", "experiments")

# What each package may import of ours (besides itself). Function-level imports count too.
TOP_MAY_IMPORT = {
  "geometry": set(),
  "p3sim_jax": {"geometry"},
  "data_pipeline": {"geometry", "p3sim_jax"},
  "experiments": {"geometry", "p3sim_jax", "data_pipeline"},
}
# p3sim_jax's subpackages, bottom up; a module directly under p3sim_jax/ (atomic_dir) is a
# utility any of them may use.
P3SIM_MAY_IMPORT = {
  "parallel": set(),
  "kernels": {"parallel"},
  "model": {"parallel", "kernels"},
  "sequence": set(),
  "eval": {"sequence"},
  "train": {"parallel", "kernels", "model", "sequence"},
  "tokenizer": {"parallel", "kernels", "train"},
  "sampling": {"parallel", "kernels", "model", "sequence"},
  "simulator": {"parallel", "kernels", "model", "sequence", "tokenizer", "train", "sampling", "eval"},
}


def _modules():
  for top in TOP:
    for dirpath, dirnames, filenames in os.walk(os.path.join(ROOT, top)):
      dirnames[:] = [d for d in dirnames if d != "__pycache__"]
      for f in filenames:
        if f.endswith(".py"):
          path = os.path.join(dirpath, f)
          rel = os.path.relpath(path, ROOT)[:-3].split(os.sep)
          yield path, ".".join(rel[:-1] if rel[-1] == "__init__" else rel)


def _imports(path):
  """(line, imported module) for every absolute import in the file, nested ones included."""
  with open(path) as f:
    tree = ast.parse(f.read(), path)
  for node in ast.walk(tree):
    if isinstance(node, ast.Import):
      yield from ((node.lineno, a.name) for a in node.names)
    elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
      yield node.lineno, node.module
      yield from ((node.lineno, f"{node.module}.{a.name}") for a in node.names)


def _is_entry_point(path):
  with open(path) as f:
    tree = ast.parse(f.read(), path)
  return any(
    isinstance(n, ast.If) and isinstance(n.test, ast.Compare) and ast.unparse(n.test) == "__name__ == '__main__'"
    for n in tree.body
  )


MODULES = dict((name, path) for path, name in _modules())


def _violations(allowed_for):
  bad = []
  for name, path in MODULES.items():
    for line, target in _imports(path):
      rule = allowed_for(name.split("."), target.split("."))
      if rule:
        bad.append(f"{os.path.relpath(path, ROOT)}:{line} imports {target} ({rule})")
  return sorted(set(bad))


def _top_rule(src, dst):
  if dst[0] in TOP and dst[0] != src[0] and dst[0] not in TOP_MAY_IMPORT[src[0]]:
    return f"{src[0]} may import only {sorted(TOP_MAY_IMPORT[src[0]]) or 'nothing of ours'}"


def _p3sim_rule(src, dst):
  if src[0] != "p3sim_jax" or dst[0] != "p3sim_jax" or len(src) < 3 or len(dst) < 2:
    return None
  a, b = src[1], dst[1]
  if b == a or b not in P3SIM_MAY_IMPORT or a not in P3SIM_MAY_IMPORT:
    return None
  if b not in P3SIM_MAY_IMPORT[a]:
    return f"p3sim_jax.{a} may import only {sorted(P3SIM_MAY_IMPORT[a])}"


def test_packages_import_downward_only():
  bad = _violations(_top_rule) + _violations(_p3sim_rule)
  assert not bad, "upward imports (docs/design.md §2):\n" + "\n".join(bad)


def test_every_p3sim_subpackage_has_a_rule():
  subpackages = {n.split(".")[1] for n in MODULES if n.startswith("p3sim_jax.") and n.count(".") >= 2}
  assert subpackages == set(P3SIM_MAY_IMPORT), "give each p3sim_jax subpackage a row in P3SIM_MAY_IMPORT"


def test_entry_points_are_imported_by_tests_only():
  entry = {n for n, p in MODULES.items() if _is_entry_point(p)}
  assert "experiments.pretrain" in entry and "experiments.evaluate" in entry
  bad = [
    f"{os.path.relpath(path, ROOT)}:{line} imports the entry point {target}"
    for name, path in MODULES.items()
    for line, target in _imports(path)
    if target in entry and target != name
  ]
  assert not bad, "entry points are run, never imported (docs/design.md §2):\n" + "\n".join(sorted(set(bad)))
