"""The first real-scan recipe (until issue 30), kept to compare with configs/kitti_real.py.

It trains on all six real sequences, validates once on simulated val 04 and keeps the last
checkpoint; on another machine it turned a useful model into one that calls nothing moving on
real scans (issue 30), which no signal of its own could see. Its commands, with
`--config kitti_real_v1`:

    export STREAMMOS_SHARED=../shared                                            # data/, reference/ (config/paths.py)
    python train.py --stage 1                                                    # the small model, ckpt/ (first)
    python train.py --stage 1 --config configs/kitti_real_v1.py --workdir ckpt_real_v1
    python train.py --stage 2 --config configs/kitti_real_v1.py --workdir ckpt_real_v1
    streammos-real-table --checkpoint ckpt_real_v1                               # mini 04, 05, 07 only

Deltas from configs/small.py, whose network, 64 m crop and range view it keeps (the small model's
weights go in unchanged; real scans are cropped to +-32 m): the training runs come from the 60 real
labelled scans of $STREAMMOS_SHARED/data/semantickitti-train (sequences 00, 01, 02, 03, 06, 10; 48 runs of
T = 3 windows) and half of every epoch from the simulator's small-preset training runs
(`data.mix_fraction = 0.5`: 392 simulated runs once each, the real runs cycled to as many
samples: 784 samples, 196 steps an epoch), so that the motion the simulator taught is kept while
the real scans teach what real static structure looks like. Every stage-1 frame of the folder is
used (`train_frame_list = "all"`: the authors' list keeps 1 of sequence 03's 10 static scans,
and static real structure is what the simulator-only model calls moving). Copy-paste is the
authors' (`copy_paste_draw = "class"`, objects of at least 10 points, from the real training
scans' instances). Stage 1 starts from the small model's stage-1 weights (`train.init_from =
"ckpt"`; `--set train.init_from=ckpt_kitti` starts from kitti_cpu's stage 1, its memory
embedding resized) at half the small model's learning rate, 0.5 epoch (98 steps), decayed x0.1
after 0.4 epoch (step 78); stage 2 trains the movable head for 0.2 epoch (39 steps). Validation runs once,
at the end, on simulated val 04 (nothing is selected: the last checkpoint is the one used).
Real mini 04/05/07 is never trained, tuned or selected on.

Measured on this 2-core CPU (docs/RESULTS.md, "Training on real scans"): stage 1 steps at 5.6 s
alone (steps 60-98 of seed 2), about 10 minutes for the 98 steps with compilation and the final
validation; 754 s wall for seed 2 (other work beside it part of the time) and 1079-1141 s with a
second training sharing the cores. Stage 2: 82 s alone, 129-165 s shared. Real mini, three seeds
(stage 2): raw 31.11 +- 2.66, V 31.58 +- 2.80, VI 32.75 +- 1.69 (simulator only: raw 18.48).
"""
from streammos_jax.configs import small

REAL_TRAIN = "$STREAMMOS_SHARED/data/semantickitti-train"   # config/paths.py


def get_config():
  c = small.get_config()
  c.name = "kitti_real_v1"
  c.data.root = REAL_TRAIN
  c.data.train_sequences = ("00", "01", "02", "03", "06", "10")
  c.data.train_frame_list = "all"
  c.data.val_root = "data/synthetic"      # simulated val 04 (small preset), once at the end
  c.data.mix_root = "data/synthetic"
  c.data.mix_sequences = ("00", "01", "02", "03")
  c.data.mix_fraction = 0.5
  c.data.augment.copy_paste_max = 8
  c.data.augment.copy_paste_draw = "class"
  c.data.augment.copy_paste_min_points = 10
  c.train.init_from = "ckpt"
  c.train.lr = 0.01
  c.train.epochs = 0.5
  c.train.decay_every_epochs = 0.4
  c.train.eval_every_epochs = 1           # epoch 1 is never reached: validation only at the last step
  c.train.checkpoint_every = 50
  c.stage2.epochs = 0.2
  c.stage2.decay_every_epochs = 0.15
  c.train.validate_start = False          # as it was: no look at the starting model
  return c
