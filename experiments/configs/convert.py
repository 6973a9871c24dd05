"""Dataset conversion into clips (experiments/convert.py). Override with --config.FIELD=value.

Estimator specs: depth '' (the dataset's, else none) | 'depth_anything:/local/model_dir' |
'module.path:factory'; flow 'dis' | 'dis:fast' | 'torch:/local/raft.pt2' | 'none' | 'module.path:factory'; poses ''
(the dataset's) | 'colmap' | 'module.path:factory'.
"""

from ml_collections import ConfigDict


def get_config() -> ConfigDict:
  c = ConfigDict()
  c.size = 256  # training resolution: short side -> size, centre crop size x size, K updated
  c.frames_per_clip = 8  # 0: one clip per sequence
  c.frame_stride = 1  # keep every n-th source frame
  c.skip_bad = False  # name and count bad sequences (convert_summary.json) instead of stopping
  c.max_sequences = 0  # 0 = all
  c.frames_dir = ""  # re10k: frames root (default SRC/frames)
  c.depth = ""  # depth estimator for sources without depth
  c.flow = "dis"  # flow estimator (non-geometric flow; aligning estimated depth to the poses)
  c.poses = ""  # pose estimator for sources without poses
  c.flow_source = "auto"  # auto | geometric | estimator | none
  c.normalize_depth = True  # depth and translations / nearest depth (disparity max 0.6)
  c.near_percentile = 0.0  # 0: the nearest depth exactly; e.g. 1.0 ignores the nearest 1% as outliers
  return c
