"""A plain (non-editable) install works: build the wheel, install it into a fresh virtualenv
outside the tree, import every package, library module and entry point from there.

Offline: the wheel is built with this environment's setuptools (--no-build-isolation) and
installed with --no-deps --no-index; the fresh virtualenv sees this environment's
dependencies through a .pth line, which adds the directory to sys.path without running the
.pth files in it, so this checkout's editable-install hook stays out and every project
module must come from the wheel.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import sysconfig
import zipfile

import pytest

pytestmark = pytest.mark.slow  # end to end: an entry point, a training loop or a subprocess

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
PACKAGES = ("p3sim_jax", "data_pipeline", "geometry", "experiments")
# Extras (setup.py extras_require) that a plain install need not have: a module that fails to
# import only because one of these is missing is reported, not an error.
OPTIONAL = {"ray", "torch", "transformers", "pycolmap", "mujoco", "embreex"}

IMPORT_ALL = r"""
import importlib, json, os, sys
from absl import flags

site, names = sys.argv[1], json.loads(sys.argv[2])
optional = set(json.loads(sys.argv[3]))
imported, skipped, outside, failed = [], {}, [], {}
for name in names:
  before = set(flags.FLAGS)
  try:
    module = importlib.import_module(name)
  except ModuleNotFoundError as e:
    if e.name and e.name.split(".")[0] in optional:
      skipped[name] = e.name
      continue
    failed[name] = repr(e)
    continue
  except Exception as e:
    failed[name] = repr(e)
    continue
  # Entry points that define their flags at import (pretrain, plan, ...) share names such as
  # --config: forget this one's before the next defines its own.
  for f in set(flags.FLAGS) - before:
    delattr(flags.FLAGS, f)
  imported.append(name)
  if not os.path.realpath(module.__file__).startswith(os.path.realpath(site)):
    outside.append((name, module.__file__))
print(json.dumps(dict(imported=imported, skipped=skipped, outside=outside, failed=failed)))
"""


def _source_modules() -> list[str]:
  """Every module of the four packages in this checkout, as dotted names."""
  names = []
  for pkg in PACKAGES:
    for dirpath, dirnames, filenames in os.walk(os.path.join(ROOT, pkg)):
      dirnames[:] = sorted(d for d in dirnames if d != "__pycache__")
      rel = os.path.relpath(dirpath, ROOT).replace(os.sep, ".")
      for f in sorted(filenames):
        if f.endswith(".py"):
          names.append(rel if f == "__init__.py" else f"{rel}.{f[:-3]}")
  return names


def _run(cmd, **kw):
  r = subprocess.run(cmd, capture_output=True, text=True, timeout=240, **kw)
  assert r.returncode == 0, f"{' '.join(map(str, cmd))} failed:\n{r.stdout[-2000:]}\n{r.stderr[-4000:]}"
  return r


@pytest.fixture(scope="module")
def installed(tmp_path_factory):
  """(venv python, its site-packages, the wheel path), built and installed once."""
  tmp = tmp_path_factory.mktemp("wheel")
  src = tmp / "src"  # a copy, so the build writes no build/ or *.egg-info into the checkout
  ignore = shutil.ignore_patterns("__pycache__", "*.pyc", "*.egg-info", "build")
  for pkg in PACKAGES:
    shutil.copytree(os.path.join(ROOT, pkg), src / pkg, ignore=ignore)
  for f in ("setup.py", "pyproject.toml"):
    shutil.copy(os.path.join(ROOT, f), src / f)
  env = dict(os.environ, PIP_NO_INDEX="1", PIP_DISABLE_PIP_VERSION_CHECK="1")
  for var in ("PIP_FIND_LINKS", "PYTHONPATH"):  # PYTHONPATH would send pip's install into the wrong site
    env.pop(var, None)
  pip = [sys.executable, "-m", "pip"]
  _run(
    [*pip, "wheel", "--no-deps", "--no-build-isolation", "--no-index", "-q", "-w", str(tmp / "dist"), str(src)], env=env
  )
  (wheel,) = (tmp / "dist").glob("p3sim_jax-*.whl")
  venv = tmp / "venv"
  _run([sys.executable, "-m", "venv", "--without-pip", str(venv)])
  py = venv / "bin" / "python"
  _run([*pip, "--python", str(py), "install", "--no-deps", "--no-index", "-q", str(wheel)], env=env)
  site = _run([str(py), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"]).stdout.strip()
  with open(os.path.join(site, "_dependencies_of_the_test_env.pth"), "w") as f:
    f.write(sysconfig.get_paths()["purelib"] + "\n")
  return py, site, wheel


def test_wheel_holds_every_module(installed):
  _, _, wheel = installed
  in_wheel = {
    n[:-3].replace("/", ".").removesuffix(".__init__") for n in zipfile.ZipFile(wheel).namelist() if n.endswith(".py")
  }
  missing = sorted(set(_source_modules()) - in_wheel)
  assert not missing, f"modules left out of the wheel (a directory without __init__.py?): {missing}"


def test_installed_wheel_imports_every_module_and_entry_point(installed, tmp_path):
  py, site, _ = installed
  names = _source_modules()
  env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONHOME")}
  env.update(JAX_PLATFORMS="cpu", PYOPENGL_PLATFORM=os.environ.get("PYOPENGL_PLATFORM", "osmesa"))
  r = _run(
    [str(py), "-c", IMPORT_ALL, site, json.dumps(names), json.dumps(sorted(OPTIONAL))], cwd=str(tmp_path), env=env
  )
  report = json.loads(r.stdout.strip().splitlines()[-1])
  assert not report["failed"], report["failed"]
  assert not report["outside"], f"imported from outside the installed wheel: {report['outside']}"
  assert set(report["imported"]) | set(report["skipped"]) == set(names)
  # The entry points (python -m experiments.NAME) and the trainer they run.
  for name in ("experiments.pretrain", "experiments.plan", "experiments.rollout", "p3sim_jax.train.loop"):
    assert name in report["imported"]
