"""StreamMOS-V, the paper's configuration, for SemanticKITTI on a GPU (SPEC sections 1-8).

    python train.py --stage 1 --config streammos_v --set data.root=/path/to/SemanticKITTI
    python train.py --stage 2 --config streammos_v --set data.root=/path/to/SemanticKITTI
    python evaluate.py --checkpoint ckpt/

Expected (paper, SemanticKITTI val 08): moving IoU 78.3 (V), 81.6 (VI*). Not reproduced here:
real SemanticKITTI is not available on the development machine.
"""
import ml_collections


def get_config() -> ml_collections.ConfigDict:
  c = ml_collections.ConfigDict()
  c.name = "streammos_v"
  c.seed = 0
  c.cpu_library = "eigen"           # CPU only: XLA's Eigen convolutions / dots, YNNPACK off ("xla_default"); xla_options.py

  # Geometry shared by the data layer and the network.
  c.grid = ml_collections.ConfigDict()
  c.grid.crop_min = (-50.0, -50.0, -4.0)
  c.grid.crop_max = (50.0, 50.0, 2.0)
  c.grid.bev_size = 512            # full-resolution BEV grid (rows follow x, columns follow y)
  c.sensor = ml_collections.ConfigDict()
  c.sensor.fov_up_deg = 3.0        # range-view projection (HDL-64E as in the released code)
  c.sensor.fov_down_deg = -25.0
  c.sensor.rv_height = 64          # full-resolution range image; the network uses /2 and /4
  c.sensor.rv_width = 2048

  c.data = ml_collections.ConfigDict()
  c.data.root = "data/synthetic"
  c.data.synthetic_preset = "hdl64"   # used only when root is missing and is the default synthetic root
  c.data.train_sequences = ("00", "01", "02", "03", "04", "05", "06", "07", "09", "10")
  c.data.val_sequences = ("08",)
  c.data.test_sequences = tuple(f"{i:02d}" for i in range(11, 22))
  c.data.num_past_frames = 2        # N; the network sees N + 1 frames
  c.data.frame_step = 1             # scans between two of a window's frames (1: the authors' t, t-1, t-2)
  c.data.points_per_frame = 130_000 # training resample size V
  c.data.eval_points = 160_000      # smallest evaluation pad size (larger scans: buckets, dataset.py)
  c.data.run_length = 3             # T windows per training sample (memory streamed through them)
  c.data.train_frame_list = "authors"   # stage 1 on SemanticKITTI: the authors' frame list [code]; "all"
  c.data.frame_list_file = "$STREAMMOS_SHARED/reference/train_split_dynamic_pointnumber.txt"  # that list
  c.data.missing_sequences = "warn"     # a listed sequence the root lacks: one line, trained without; "error"
  c.data.val_root = ""                  # folder of data.val_sequences ("": data.root)
  c.data.watch_root = ""                # a second in-training validation folder, reported only ("": none)
  c.data.watch_sequences = ()
  c.data.require_movers = True          # a training folder without any moving point stops training
  c.data.mix_root = ""                  # a second folder mixed into training (configs/kitti_real.py: the simulator)
  c.data.mix_sequences = ()             # its training sequences
  c.data.mix_fraction = 0.0             # share of every epoch's samples from mix_root (0: no mix)
  c.data.window_order = "newest_first"  # training windows as the authors feed them; "oldest_first": ours
  c.data.sequence_start = "future"      # runs at frames 0..3 use the frames after them [code]; "repeat": ours
  c.data.num_workers = 4
  c.data.prefetch = 4
  c.data.augment = ml_collections.ConfigDict()
  c.data.augment.enabled = True
  c.data.augment.order = "authors"    # crop, then jitter, shift, scale, flips, yaw [code]; "ours"
  c.data.augment.jitter_std = 1e-4    # [code] noise_std; ours was 0.01
  c.data.augment.shift = (3.0, 3.0, 0.4)
  c.data.augment.scale = (0.95, 1.05)
  c.data.augment.flip_p = 0.5
  c.data.augment.yaw_deg = 180.0
  c.data.augment.copy_paste_max = 20  # 0 disables copy-paste
  c.data.augment.copy_paste_frame_dt = 0.1
  c.data.augment.copy_paste_style = "authors"  # class-balanced draw, every object |v| ~ U(0, max) [code]; "ours"
  c.data.augment.copy_paste_speeds = (15.0, 8.0, 3.0)  # max |v| (m/s): vehicle, two-wheeler, person [code]
  c.data.augment.copy_paste_bank = "full"      # every instance of the training frames [code]; "sampled": ours
  c.data.augment.copy_paste_draw = "class"     # a semantic class uniformly, then an object [code]; "kind"
  c.data.augment.copy_paste_min_points = 10    # bank objects of fewer points are never pasted [code]
  c.data.augment.copy_paste_min_speeds = (0.0, 0.0, 0.0)  # |v| ~ U(min, max) per kind ([code]: 0)
  c.data.augment.copy_paste_moving_p = 1.0     # share of pastes that move ([code]: all draw a speed)
  c.data.augment.paste_placement = "anywhere"  # any free ground point [code]; "same_range": turned about the sensor
  c.data.augment.paste_shadow = True           # the scene behind a paste removed along the rays [code]
  c.data.augment.paste_shadow_rv = (0, 0)      # rows, columns of that test's range image (0: sensor.rv_*)
  c.data.augment.instance_bank = ""            # a folder of real objects to paste too (data/instance_bank.py)
  c.data.augment.instance_bank_share = 0.0     # the share of pastes drawn from it

  c.model = ml_collections.ConfigDict()
  c.model.point_channels = 64
  c.model.widths = (32, 64, 128)      # MVE layer 1, MVE layer 2, BEV layer 3
  c.model.views = "series"            # series | parallel | bev | rv
  c.model.acb = True
  c.model.acb_kernels = ((7, 3), (5, 3))
  c.model.fusion = "deform"           # none | add | concat | cross_attn | deform
  c.model.fusion_layers = 2
  c.model.heads = 4
  c.model.sample_points = 4
  c.model.ffn = 512
  c.model.decoder = (128, 64)
  c.model.head_hidden = (96, 64)
  c.model.dropout = 0.2
  c.model.head2 = False               # movable head; stage 2 turns it on
  c.model.aux_mem_next = False        # ours: a 4th aux head reads frame t's BEV labels off the memory entering it
  c.model.freeze_stage1 = False       # stage 2: all but the movable head in inference mode
  c.model.scan_unroll = None          # None: unrolled in training (fast convolution gradients on XLA:CPU)
  # Deviation switches (docs/DEVIATIONS.md); the defaults are the authors'.
  c.model.acb_final_relu = True       # ACB ends with ReLU(out + x) [code]; False: out + x (paper eq. 2)
  c.model.grid_align_corners = True   # B2P / R2P: grid_sample(align_corners=True) at coord * scale [code]
  c.model.cell_rounding = "trunc"     # P2B / P2R cell index int(coord) [code]; "floor" drops (-1, 0)
  c.model.bn_running_var = "unbiased" # BN running variance n/(n-1), PyTorch's [code]; "biased": flax's
  c.model.scatter_ties = "all"        # P2B / P2R gradient: whole to every tied max [code]; "split": JAX's

  c.train = ml_collections.ConfigDict()
  c.train.batch_size = 6
  c.train.replicas = 2                # their 2 GPUs of 3 [code]: OHEM / Lovasz per half batch (DDP); 1: one pool
  c.train.epoch_steps = "authors"     # ceil(ceil(N / replicas) / (batch / replicas)) [code]; "drop_last": N // batch
  c.train.epochs = 48.0              # float: a variant may train part of an epoch (configs/kitti_real.py)
  c.train.lr = 0.02
  c.train.init_from = ""             # stage 1 from another run's weights (training/warm_start.py); "": fresh
  c.train.momentum = 0.9
  c.train.nesterov = True
  c.train.weight_decay = 1e-3
  c.train.warmup_fraction = 0.01
  c.train.decay_every_epochs = 10.0   # float: a variant may decay mid-epoch
  c.train.decay_factor = 0.1
  c.train.loss = "ohem"               # ohem | weighted_ce (both + 3 x Lovasz)
  c.train.lovasz_weight = 3.0
  c.train.ohem_top = 0.2
  c.train.ohem_weight = 4.0
  c.train.aux_weight = 1.0 / 3.0
  c.train.hide_past_frames = 0.0      # ours: share of training runs whose past frames are hidden (memory only)
  c.train.max_steps = -1              # >0 caps the number of steps (smoke runs)
  c.train.log_every = 20
  c.train.checkpoint_every = 500
  c.train.eval_every_epochs = 1
  c.train.val_frames = -1             # frames of the val split used for the in-training IoU (-1: all)
  c.train.eval_every_steps = 0        # also validate every N steps (0: only per eval_every_epochs)
  c.train.validate_start = True       # a fine-tune (init_from, stage 2) validates its starting model
  c.train.collapse_ratio = 1.0 / 3.0  # warn when val moving recall ends below this share of the start's
  c.train.select_checkpoint = "best"  # best: the val set chooses; last: the last step (val reported only)
  c.train.keep_checkpoints = 2

  c.stage2 = ml_collections.ConfigDict()
  c.stage2.epochs = 10.0
  c.stage2.batch_size = 8
  c.stage2.decay_every_epochs = 2.0
  c.stage2.frozen_mode = "train"      # frozen network's BN in training mode [code]; "inference": ours

  c.eval = ml_collections.ConfigDict()
  c.eval.split = "val"
  c.eval.tta = True                   # 4 flips, softmax averaged, in val and test [code]
  c.eval.raw_label = "argmax3"        # argmax over all three classes [code]; "static_moving": ours
  # Ours, at test time only (the in-training validation keeps the argmax): a point is moving when
  # p(moving) / (p(static) + p(moving)) > this; 0.5 leaves the argmax above untouched [code].
  c.eval.moving_threshold = 0.5
  # The network's short-term feature memory:
  c.eval.feature_memory_reset = "never"   # runs on across sequences [code]; "sequence": restarted (ours)
  c.eval.feature_memory_reset_every = -1  # >0 also restarts it every k frames (memory probes)
  # Long-term voting over the last M predictions (its own memory of labelled points):
  c.eval.vote_frames = 8              # M
  c.eval.vote_stores = "raw"          # what enters it: raw labels [code] | refined (the voted labels)
  c.eval.voxel_size = (100.0 / 512, 100.0 / 512, 0.2)
  c.eval.ibv_counts = "raw"           # instance voting counts the raw current labels [code]; "voted": ours
  c.eval.dbscan_eps = 0.3
  c.eval.dbscan_min_samples = 5
  c.eval.min_cluster_points = 30
  c.eval.box_bottom_raise = 0.2
  # Ours, an approximation for speed (off: 0). > 0: the network sees one point per voxel of this
  # edge (m), the first of the scan's points in it; every point takes its voxel's network labels,
  # and voting runs on all points as usual (segment/network.py; docs/SPEED.md, "Sensor rate").
  c.eval.input_voxel = 0.0
  # Ours, the other one (off: 1). k > 1: every k-th point of the scan in its own order into the
  # network; a point takes the labels of the kept point at or before it (scans in sensor order).
  c.eval.input_stride = 1
  return c
