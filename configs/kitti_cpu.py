"""StreamMOS-V for real KITTI scans, trained on the simulator's `kitti` preset on this 2-core CPU.

    python train.py --stage 1                                                      # the small model, ckpt/ (first)
    python train.py --stage 1 --config configs/kitti_cpu.py --workdir ckpt_kitti   # writes data/kitti_synthetic
    python train.py --stage 2 --config configs/kitti_cpu.py --workdir ckpt_kitti
    python -m streammos_jax.evaluation.real_table --checkpoint ckpt_kitti          # the real-data table

Deltas from configs/small.py (whose network, batch and schedule it keeps; the authors' switches
stay on, except test-time augmentation, which costs 4x here): the paper's 100 m crop and HDL-64E
range view (64 x 2048, +3 to -25 deg) so that real 124k-point scans go in whole, a 256 x 256 BEV
grid (0.39 m cells, memory 32 x 32 tokens); training resamples 20,000 points per frame; the
smallest eval bucket stays 32,768 (a real scan, ~120k points in the crop, pads to 131,072). Data:
the simulator's `kitti` preset (train 11-19, val 20, test 21, 50 frames each;
streammos_jax/synthetic/kitti/sim.py), generated on first use. Real scans are never used to train,
tune or select: the real-data table is a measurement (docs/RESULTS.md).

A curriculum: stage 1 starts from the small model's stage-1 weights (`train.init_from = "ckpt"`,
training/warm_start.py; the network is the same, the memory embedding is resized from 16 x 16 to
32 x 32 tokens), because one epoch at this scale is not enough to learn motion from scratch: a
fresh start (seed 0, `--set train.init_from=""`) ended its 108 steps with the point loss where
it began (cross-entropy 1.38 at step 20, 1.21 at 108) and a simulated-val moving IoU of 0.0. So
the kitti model costs the small model's training (~16-57 min here) plus its own.

Measured: a stage-1 step (B = 4, T = 3, 20k points) took 13.3 s on this CPU with nothing else
running before the CPU library switch (`--set train.max_steps=5`, steps 2-5), so one
epoch (9 x 48 runs / 4 = 108 steps) is about 24 min; the fresh seed-0 run took 2340 s wall, ~540 s
of it paused for benchmarks (validation included, other jobs sharing the CPU). The fine-tuned
runs and their real-data result: docs/RESULTS.md, "Real SemanticKITTI scans". With the CPU
convolution gradients (model/conv_grad.py; docs/SPEED.md section 5) the step on a
fixed random batch of these shapes takes 9.35 s min / 9.56 s median against 10.70 / 13.48 s
before, in one alternating run (`python benchmarks/bench_conv_grad.py --only kitti_cpu`).
"""
from streammos_jax.configs import small, streammos_v


def get_config():
  c = small.get_config()              # the small network and budgets ...
  paper = streammos_v.get_config()
  c.name = "kitti_cpu"
  c.grid = paper.grid                 # ... on the paper's crop and HDL-64E range view
  c.grid.bev_size = 256
  c.sensor = paper.sensor
  c.data.root = "data/kitti_synthetic"
  c.data.synthetic_preset = "kitti"
  c.data.train_sequences = tuple(f"{i:02d}" for i in range(11, 20))
  c.data.val_sequences = ("20",)
  c.data.test_sequences = ("21",)
  c.data.points_per_frame = 20_000
  c.data.augment.copy_paste_max = 8
  c.train.init_from = "ckpt"         # the small model (README main command): a curriculum, see docstring
  c.train.epochs = 1                   # 108 steps of 13.3 s (measured) = 24 min, within 30 with validation
  c.train.decay_every_epochs = 0.75
  c.train.checkpoint_every = 50
  c.stage2.epochs = 1
  c.stage2.decay_every_epochs = 1.0
  c.eval.voxel_size = paper.eval.voxel_size   # the paper's voting voxels (0.195 x 0.195 x 0.2 m)
  return c
