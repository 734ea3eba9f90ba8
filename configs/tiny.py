"""Tiny configuration for the tests: every code path, seconds per step.

    pytest tests/   (used by the tests; not meant to give a useful IoU)
"""
from streammos_jax.configs import small


def get_config():
  c = small.get_config()
  c.name = "tiny"
  c.grid.bev_size = 64
  c.sensor.rv_height = 16
  c.sensor.rv_width = 256
  c.data.points_per_frame = 2048
  c.data.eval_points = 4096
  c.data.run_length = 2
  c.data.train_frame_list = "all"     # the test sequences are not KITTI frames
  c.data.num_workers = 1
  c.data.augment.copy_paste_max = 2
  c.model.point_channels = 8
  c.model.widths = (8, 8, 16)
  c.model.ffn = 16
  c.model.decoder = (16, 8)
  c.model.head_hidden = (8, 8)
  c.model.scan_unroll = 1             # rolled scan: compiles faster (runtime does not matter here)
  c.train.batch_size = 2
  c.train.epochs = 1
  c.train.max_steps = 2
  c.train.log_every = 1
  c.train.checkpoint_every = 1
  c.train.val_frames = 4
  c.eval.voxel_size = (64.0 / 64, 64.0 / 64, 0.2)
  return c
