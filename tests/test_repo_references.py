"""The repository is self-contained: no file points outside it (a parent directory's notes, a
design document other than docs/design.md), every docs/*.md it names exists, every numbered
section it cites ("design.md §2", "results.md §3.1") is a heading of that doc, and no library
package imports the entry points (experiments)."""

import ast
import os
import re

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SKIP_DIRS = {".git", "runs", "build", "__pycache__", "node_modules"}
TEXT_SUFFIXES = (".py", ".md", ".toml", ".txt", ".cfg", ".sh", ".yaml", ".yml", "Makefile")
LIBRARY = ("p3sim_jax", "data_pipeline", "geometry")


def _files(suffixes=TEXT_SUFFIXES, top=ROOT):
  for dirpath, dirnames, filenames in os.walk(top):
    dirnames[:] = [
      d for d in dirnames if d not in SKIP_DIRS and not d.startswith(".venv") and not d.endswith(".egg-info")
    ]
    for f in filenames:
      if f.endswith(suffixes):
        yield os.path.join(dirpath, f)


def _lines(path):
  with open(path, encoding="utf-8", errors="replace") as f:
    yield from enumerate(f, 1)


def _where(path, n):
  return f"{os.path.relpath(path, ROOT)}:{n}"


# Assembled, so that this file does not match itself.
OUTSIDE = re.compile(r"\.\./" + "shared" + r"|\bshared/" + "DESIGN" + r"|\b" + "DESIGN" + r"\.md")
DOC_LINK = re.compile(r"\bdocs/([\w-]+\.md)")
SECTION = re.compile(r"\b([\w-]+)\.md §(\d+(?:\.\d+)*)")  # <doc>.md §N or §N.M


def _sections(doc: str) -> set:
  """The numbered headings of one doc in docs/ ("## 3. Title", "### 3.1 Title")."""
  with open(os.path.join(ROOT, "docs", doc)) as f:
    return set(re.findall(r"^#{2,4} (\d+(?:\.\d+)*)\.? ", f.read(), flags=re.M))


def test_nothing_points_outside_the_repository():
  bad = [f"{_where(p, n)}: {line.strip()}" for p in _files() for n, line in _lines(p) if OUTSIDE.search(line)]
  assert not bad, "references to files outside the repository:\n" + "\n".join(bad)


def test_named_docs_and_their_sections_exist():
  assert {"3", "4", "5", "6"} <= _sections("design.md")
  assert {"2", "3.1"} <= _sections("results.md")
  sections = {d: _sections(d) for d in os.listdir(os.path.join(ROOT, "docs")) if d.endswith(".md")}
  missing, bad_section = [], []
  for p in _files():
    for n, line in _lines(p):
      missing += [f"{_where(p, n)}: docs/{d}" for d in DOC_LINK.findall(line) if not os.path.exists(f"{ROOT}/docs/{d}")]
      bad_section += [
        f"{_where(p, n)}: {d}.md §{s}" for d, s in SECTION.findall(line) if s not in sections.get(f"{d}.md", {s})
      ]
  assert not missing, "docs that do not exist:\n" + "\n".join(missing)
  assert not bad_section, "no such section in docs/:\n" + "\n".join(bad_section)


def test_library_code_never_imports_experiments():
  bad = []
  for pkg in LIBRARY:
    for p in _files((".py",), os.path.join(ROOT, pkg)):
      with open(p) as f:
        tree = ast.parse(f.read(), p)
      for node in ast.walk(tree):
        names = []
        if isinstance(node, ast.Import):
          names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
          names = [node.module]
        bad += [f"{_where(p, node.lineno)}: {n}" for n in names if n == "experiments" or n.startswith("experiments.")]
  assert not bad, "library modules importing the entry points:\n" + "\n".join(bad)
