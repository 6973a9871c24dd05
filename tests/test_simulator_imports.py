"""The simulator package's imports go one way: no two of its modules import each other
(lazily or not), and its step types live in types.py, which imports no pathway."""

import ast
import os

PKG = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "p3sim_jax", "simulator")


def _imports() -> dict[str, set[str]]:
  out = {}
  for f in sorted(os.listdir(PKG)):
    if not f.endswith(".py") or f == "__init__.py":
      continue
    with open(os.path.join(PKG, f)) as fh:
      tree = ast.parse(fh.read())
    names = set()
    for node in ast.walk(tree):
      if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("p3sim_jax.simulator."):
        names.add(node.module.split(".")[2])
      elif isinstance(node, ast.Import):
        names |= {a.name.split(".")[2] for a in node.names if a.name.startswith("p3sim_jax.simulator.")}
    out[f[:-3]] = names
  return out


def test_no_two_simulator_modules_import_each_other():
  imports = _imports()
  pairs = sorted({tuple(sorted((a, b))) for a, deps in imports.items() for b in deps if a in imports.get(b, ())})
  assert not pairs, f"modules importing each other: {pairs}"
  assert imports["types"] <= {"frame", "prompt"}
