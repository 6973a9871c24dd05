"""geometry.render.render_first_hit is deterministic where two meshes are hit at the same depth:
the earlier item wins, every call (pyrender draws a scene's nodes in the order of a set, which
followed their addresses and so changed from run to run)."""

import numpy as np
import pytest

from geometry.render import NO_HIT, RenderItem, render_first_hit

K = np.array([[40.0, 0, 15.5], [0, 40.0, 15.5], [0, 0, 1]])


def _quad(z: float):
  """A square facing a camera at the origin looking down +z (OpenCV), at depth z."""
  v = np.array([[-1, -1, z], [1, -1, z], [1, 1, z], [-1, 1, z]], np.float64)
  return v, np.array([[0, 2, 1], [0, 3, 2]], np.int64)  # counter-clockwise seen from the camera


@pytest.mark.parametrize("first,second", [(5, 9), (9, 5)])
def test_the_earlier_of_two_coincident_meshes_wins_every_time(first, second):
  v, f = _quad(3.0)
  seen = set()
  for i in range(40):
    items = [RenderItem(v.copy(), f, first), RenderItem(v.copy(), f, second)]
    _ = [object() for _ in range(i)]  # other allocations between calls move the nodes' addresses
    code, depth = render_first_hit(items, K, np.eye(4), (32, 32), znear=0.1, zfar=100.0)
    hit = code != NO_HIT
    assert hit.mean() > 0.5 and np.allclose(depth[hit], 3.0, rtol=1e-5)
    seen |= set(np.unique(code[hit]).tolist())
  assert seen == {first}


def test_a_nearer_mesh_still_wins_whatever_its_place():
  near, far = _quad(2.0), _quad(3.0)
  code, _ = render_first_hit([RenderItem(*far, 1), RenderItem(*near, 2)], K, np.eye(4), (32, 32), 0.1, 100.0)
  assert set(np.unique(code[code != NO_HIT]).tolist()) == {2}
