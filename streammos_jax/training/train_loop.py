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
from streammos_jax.data.loader import TrainLoader
from streammos_jax.data.training_data import open_training_data, selects_best
from streammos_jax.errors import TrainingError
from streammos_jax.synthetic.simulate import ensure_generated
from streammos_jax.training import optim
from streammos_jax.training.logging_utils import MetricWriter
from streammos_jax.training.validation import Validator, collapse_warning, selection_metric, validation_at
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
  validator = Validator(config, data.validation_sets)
  metric = selection_metric(stage)
  selects = selects_best(config)   # 'last': validation is watched, the last step is the one used
  best_iou, best_step, last_iou, start_val, last_val = -1.0, None, None, None, None

  def validate_now(at_step: int) -> dict:
    val = validator(state.params, state.batch_stats)
    writer.write(at_step, val)
    bar.write(f"step {at_step}: " + ", ".join(f"{k} {100 * v:.2f}" for k, v in val.items()))
    return val

  bar = tqdm(total=total_steps, initial=start_step, disable=not progress, desc=f"stage {stage}",
             dynamic_ncols=True)
  t0, samples, step = time.time(), 0, start_step
  metrics = None
  try:
    fine_tune = stage == 2 or bool(config.train.init_from)
    if validator and fine_tune and start_step == 0 and config.train.validate_start:
      # The starting model: the collapse check's reference, and itself a candidate checkpoint.
      start_val = validate_now(0)
      if selects:
        best_iou, best_step = start_val.get(metric, -1.0), 0
      ckpts.save(state, {"step": 0, "stage": stage, "epoch": 0.0, "config_name": config.name},
                 val_iou=start_val.get(metric) if selects else None)
    elif start_step > 0:
      start_val = validation_at(writer.path, 0)   # a resumed fine-tune: its step-0 validation, if any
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
      every = int(config.train.eval_every_steps)
      val_due = bool(validator) and (
          (epoch_end and (step // steps_per_epoch) % config.train.eval_every_epochs == 0) or is_last
          or (every > 0 and step % every == 0))
      if val_due:
        last_val = validate_now(step)
        last_iou = last_val[metric]
        if selects and last_iou > best_iou:
          best_iou, best_step = last_iou, step
      if val_due or is_last or step % config.train.checkpoint_every == 0:
        ckpts.save(state, {"step": step, "stage": stage, "epoch": step / steps_per_epoch,
                           "config_name": config.name}, val_iou=last_iou if val_due and selects else None)
    warning = collapse_warning(start_val, last_val, float(config.train.collapse_ratio), step, best_step)
    if warning:
      bar.write(warning)
  finally:
    bar.close()
    loader.close()
    writer.close()
    ckpts.close()
  return {"stage": stage, "steps": step, "val_metric": metric,
          "val_iou": last_iou, "best_val_iou": best_iou, "best_step": best_step,
          "start_val": start_val, "final_val": last_val, "warning": warning,
          "wall_s": time.time() - t0, "data_wait_s": loader.wait_seconds,
          # the process's peak RSS so far (Linux KiB): an upper bound on this stage's own peak
          "max_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
          "final_metrics": {k: float(v) for k, v in jax.device_get(metrics).items()} if metrics else {}}
