"""Real photographs that ship inside installed packages (nothing is downloaded).

scikit-image's bundled data (astronaut, chelsea, coffee, rocket, immunohistochemistry,
hubble_deep_field, retina, stereo_motorcycle) and scikit-learn's sample images (china,
flower); a package that is missing, or an image it would have to download, is left out.
They serve the rate-distortion bench and the image-loading bench: none is in the synthetic
training data.
"""

from __future__ import annotations

import numpy as np

SKIMAGE = ("astronaut", "chelsea", "coffee", "rocket", "immunohistochemistry", "hubble_deep_field", "retina")


def sample_photos() -> dict[str, np.ndarray]:
  """-> {name: (H, W, 3) uint8} of every photo available here, in a fixed order."""
  out = {}
  try:
    import skimage.data as data

    for name in SKIMAGE + ("stereo_motorcycle",):
      try:
        x = getattr(data, name)()
      except Exception:  # noqa: BLE001 - not bundled with this version (it would download)
        continue
      x = x[0] if isinstance(x, tuple) else x  # stereo_motorcycle: (left, right, disparity)
      if x.ndim == 3 and x.shape[-1] >= 3:
        out[name] = np.ascontiguousarray(x[..., :3].astype(np.uint8))
  except ImportError:
    pass
  try:
    from sklearn.datasets import load_sample_images

    b = load_sample_images()
    for path, x in zip(b.filenames, b.images):
      out[path.rsplit("/", 1)[-1].split(".")[0]] = np.ascontiguousarray(x.astype(np.uint8))
  except ImportError:
    pass
  return out


def centre_square(x: np.ndarray, size: int) -> np.ndarray:
  """The largest centred square of x, resized to size x size (antialiased): float32 [0, 1]."""
  from PIL import Image

  h, w = x.shape[:2]
  c = min(h, w)
  img = Image.fromarray(x[(h - c) // 2 : (h - c) // 2 + c, (w - c) // 2 : (w - c) // 2 + c])
  return np.asarray(img.resize((size, size), Image.BICUBIC), np.float32) / 255.0
