"""Small StreamMOS-V for this 2-core CPU on the simulator's `small` preset (the default).

    python train.py --stage 1        # writes data/synthetic when absent, trains into ckpt/
    python train.py --stage 2
    python evaluate.py --checkpoint ckpt/

Only the deltas from configs/streammos_v.py: a 64 m crop at 0.5 m BEV cells, the simulator's
32-beam sensor, fewer points and channels. Expected result: README, "Results" (measured numbers).
"""
from streammos_jax.configs import streammos_v


def get_config():
  c = streammos_v.get_config()
  c.name = "small"
  c.grid.crop_min = (-32.0, -32.0, -4.0)
  c.grid.crop_max = (32.0, 32.0, 2.0)
  c.grid.bev_size = 128
  c.sensor.fov_up_deg = 2.0
  c.sensor.fov_down_deg = -24.8
  c.sensor.rv_height = 32
  c.sensor.rv_width = 1024
  c.data.synthetic_preset = "small"
  c.data.train_sequences = ("00", "01", "02", "03")
  c.data.val_sequences = ("04",)
  c.data.test_sequences = ("05",)
  c.data.points_per_frame = 12_000
  c.data.eval_points = 32_768         # a 32 x 1024 sensor returns at most 32,768 points
  c.data.num_workers = 2
  c.data.augment.copy_paste_max = 6
  c.data.augment.copy_paste_draw = "kind"      # the measured headline's recipe: one of 3 kinds, then an object
  c.data.augment.copy_paste_min_points = 20
  c.model.point_channels = 32
  c.model.widths = (16, 32, 64)
  c.model.ffn = 128
  c.model.decoder = (64, 32)
  c.model.head_hidden = (48, 32)
  c.train.batch_size = 4
  c.train.epochs = 3
  c.train.decay_every_epochs = 2
  c.train.checkpoint_every = 100
  c.stage2.epochs = 3
  c.stage2.batch_size = 4
  c.stage2.decay_every_epochs = 2
  c.eval.voxel_size = (64.0 / 128, 64.0 / 128, 0.2)
  c.eval.tta = False                  # the one deviation switch off here: 4 flips cost 4x on this CPU
  # The training recipe every CPU result was measured with (README, docs/RESULTS.md); the paper
  # config has the authors' (docs/DEVIATIONS.md; tests/test_authors_training_parity.py).
  c.model.bn_running_var = "biased"
  c.model.scatter_ties = "split"
  c.train.replicas = 1
  c.train.epoch_steps = "drop_last"
  c.data.sequence_start = "repeat"
  return c
