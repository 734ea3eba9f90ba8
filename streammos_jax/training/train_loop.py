"""Training of one stage: data, state, resume, the loop, validation, checkpoints, metrics."""
from __future__ import annotations

import math
import os
import resource
import time

import jax
import numpy as np
from tqdm import tqdm

from streammos_jax.checkpoint import store as ckpt_lib
from streammos_jax.config import resolve_folders, stage_config, validate
from streammos_jax.data.frames import kitti_frames
from streammos_jax.data.label_maps import movable_lut
from streammos_jax.data.loader import TrainLoader
from streammos_jax.data.training_data import open_training_data
from streammos_jax.errors import TrainingError
from streammos_jax.evaluation.metric import confusion, moving_iou
from streammos_jax.segment import Segmenter
from streammos_jax.synthetic.simulate import ensure_generated
from streammos_jax.training import optim
from streammos_jax.training.logging_utils import MetricWriter
from streammos_jax.training.train_step import create_state, data_mesh, jit_train_step, make_train_step, put_batch
from streammos_jax.training.warm_start import WarmStartError, merge_leaves, warm_start
from streammos_jax.xla_options import compiler_options



def _plan(config, steps_per_epoch: int) -> int:
  total = config.train.epochs * steps_per_epoch
  if config.train.max_steps > 0:
    total = min(total, config.train.max_steps)
  return int(total)


def load_stage1_into(state, workdir: str):
  """Stage 2 starts from the stage-1 best (else latest) checkpoint: every stage-1 leaf is copied."""
  try:
    stage, step_dir = ckpt_lib.find_stage_dir(workdir, prefer_stage=1)
  except ckpt_lib.CheckpointError:
    raise TrainingError(f"{os.path.join(workdir, 'stage1')}: no stage-1 checkpoint; run "
                        f"`python train.py --stage 1 --workdir {workdir}` first") from None
  raw, _ = ckpt_lib.restore_raw(step_dir)

  def mismatch(path: str, old, new):
    raise TrainingError(f"{step_dir}: stage-1 parameter {path} has shape {np.shape(old)}, the config "
                        f"wants {tuple(new.shape)} (checkpoint from another config?)")

  params = merge_leaves(jax.device_get(state.params), raw["params"], mismatch)
  batch_stats = merge_leaves(jax.device_get(state.batch_stats), raw.get("batch_stats", {}), mismatch)
  return state.replace(params=params, batch_stats=batch_stats), step_dir


def validation_iou(config, params, batch_stats, frames) -> dict[str, float]:
  """Moving IoU of the raw network on the validation frames (streamed, memory carried, no TTA),
  and with head 2 the IoU of its movable class against the movable labels (what stage 2 selects on)."""
  seg = Segmenter(config, {"params": params, "batch_stats": batch_stats}, tta=False, variants=("raw",))
  conf = np.zeros((3, 3), np.int64)
  conf_movable = np.zeros((3, 3), np.int64)
  for frame, labels in seg.stream(frames):
    if frame.labels_N is not None:
      conf += confusion(labels["raw"].astype(np.int32), frame.truth_N)
      movable = seg.last.prediction.movable_N
      if movable is not None:
        conf_movable += confusion(movable, movable_lut(frame.labels_N))
  out = {"val_moving_iou": float(moving_iou(conf))}
  if config.model.head2:
    out["val_movable_iou"] = float(moving_iou(conf_movable))  # class 2 = movable
  return out


def train(config, workdir: str, stage: int = 1, progress: bool = True) -> dict:
  """Trains one stage into `workdir`, resuming from its latest checkpoint when one exists."""
  validate(config, "the training config")
  config = resolve_folders(stage_config(config, stage))
  ensure_generated(config)
  ckpt_lib.write_config(workdir, config, stage)
  data = open_training_data(config, stage)
  for line in data.lines:
    print(line, flush=True)
  train_ds, val_ds = data.train, data.val
  epoch_kw = {"steps_rule": config.train.epoch_steps, "replicas": config.train.replicas}
  loader_probe = TrainLoader(train_ds, config.train.batch_size, seed=config.seed, start_step=0,
                             num_workers=config.data.num_workers, prefetch=config.data.prefetch,
                             **epoch_kw)
  steps_per_epoch = loader_probe.steps_per_epoch
  loader_probe.close()
  total_steps = _plan(config, steps_per_epoch)
  schedule = optim.lr_schedule(config.train.lr, total_steps, steps_per_epoch, config.train.warmup_fraction,
                               config.train.decay_every_epochs, config.train.decay_factor)
  state, tx = create_state(config, stage, schedule, jax.random.PRNGKey(config.seed))
  ckpts = ckpt_lib.Checkpoints(workdir, stage, keep=config.train.keep_checkpoints)
  start_step = 0
  if ckpts.latest_step() is not None:
    state, meta = ckpts.restore_latest(state)
    start_step = int(meta["step"])
  elif stage == 2:
    state, _ = load_stage1_into(state, workdir)
  elif config.train.init_from:
    try:
      state, line = warm_start(state, config.train.init_from)
    except WarmStartError as e:
      raise TrainingError(str(e)) from None
    print(line, flush=True)
  writer = MetricWriter(workdir, stage)
  mesh = data_mesh()
  if config.train.batch_size % mesh.size:
    raise TrainingError(f"train.batch_size={config.train.batch_size} is not divisible by the "
                        f"{mesh.size} devices")
  step_fn = jit_train_step(make_train_step(config, stage, tx, schedule), mesh, compiler_options(config))
  state = jax.device_put(state, jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec()))

  loader = TrainLoader(train_ds, config.train.batch_size, seed=config.seed, start_step=start_step,
                       num_workers=config.data.num_workers, prefetch=config.data.prefetch,
                       **epoch_kw)
  best_iou, last_iou = -1.0, None
  bar = tqdm(total=total_steps, initial=start_step, disable=not progress, desc=f"stage {stage}",
             dynamic_ncols=True)
  t0, samples, step = time.time(), 0, start_step
  metrics = None
  try:
    batches = iter(loader)
    while step < total_steps:
      batch = put_batch(next(batches), mesh)
      state, metrics = step_fn(state, batch)
      step += 1
      samples += config.train.batch_size
      bar.update(1)
      is_last = step == total_steps
      epoch_end = step % steps_per_epoch == 0
      if step % config.train.log_every == 0 or is_last:
        host = jax.device_get(metrics)  # the only host sync, every log_every steps
        if not all(math.isfinite(float(v)) for v in host.values()):
          raise TrainingError(f"non-finite metrics at step {step}: "
                              + ", ".join(f"{k}={float(v):.4g}" for k, v in host.items())
                              + f"; the last good checkpoint is in {ckpts.root}")
        dt = time.time() - t0
        host["samples_per_s"] = samples / max(dt, 1e-9)
        host["data_wait_s"] = loader.wait_seconds
        writer.write(step, host)
        bar.set_postfix(loss=f"{float(host['loss']):.3f}", sps=f"{host['samples_per_s']:.2f}")
      val_due = val_ds is not None and (
          (epoch_end and (step // steps_per_epoch) % config.train.eval_every_epochs == 0) or is_last)
      if val_due:
        val = validation_iou(config, state.params, state.batch_stats,
                             kitti_frames(val_ds.root, val_ds.sequences, config.train.val_frames))
        writer.write(step, val)
        last_iou = val["val_movable_iou" if stage == 2 else "val_moving_iou"]
        bar.write(f"step {step}: " + ", ".join(f"{k} {100 * v:.2f}" for k, v in val.items()))
        best_iou = max(best_iou, last_iou)
      if val_due or is_last or step % config.train.checkpoint_every == 0:
        ckpts.save(state, {"step": step, "stage": stage, "epoch": step / steps_per_epoch,
                           "config_name": config.name}, val_iou=last_iou if val_due else None)
  finally:
    bar.close()
    loader.close()
    writer.close()
    ckpts.close()
  return {"stage": stage, "steps": step, "val_metric": "val_movable_iou" if stage == 2 else "val_moving_iou",
          "val_iou": last_iou, "best_val_iou": best_iou,
          "wall_s": time.time() - t0, "data_wait_s": loader.wait_seconds,
          # the process's peak RSS so far (Linux KiB): an upper bound on this stage's own peak
          "max_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
          "final_metrics": {k: float(v) for k, v in jax.device_get(metrics).items()} if metrics else {}}
