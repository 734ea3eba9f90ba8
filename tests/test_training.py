"""Two-stage training: finite loss, exact resume, stage-2 freezing, data parallel, clear errors."""
from __future__ import annotations

import json
import os

import jax
import numpy as np
import pytest

from helpers import run_cli, tiny_train_config
from streammos_jax.checkpoint import store as ckpt_lib
from streammos_jax.training.train_loop import TrainingError, _plan, train


def _params(workdir: str, stage: int) -> dict:
  _, step_dir = ckpt_lib.find_stage_dir(workdir, prefer_stage=stage)
  raw, meta = ckpt_lib.restore_raw(step_dir.replace("/best/", "/latest/"))
  return raw


def _leaves(tree) -> dict:
  return {jax.tree_util.keystr(k): np.asarray(v) for k, v in jax.tree_util.tree_flatten_with_path(tree)[0]}


@pytest.fixture(scope="module")
def straight(stage1_workdir):
  """Two stage-1 steps without interruption (conftest's session fixture)."""
  with open(os.path.join(stage1_workdir, "summary.json")) as f:
    return stage1_workdir, json.load(f)


def test_two_steps_finite_loss_and_files(straight):
  workdir, summary = straight
  assert summary["steps"] == 2
  assert np.isfinite(summary["final_metrics"]["loss"]) and summary["final_metrics"]["loss"] > 0
  assert summary["val_metric"] == "val_moving_iou"
  assert 0.0 <= summary["val_iou"] <= 1.0 or np.isnan(summary["val_iou"])
  lines = [json.loads(l) for l in open(os.path.join(workdir, "metrics_stage1.jsonl"))]
  assert {"loss", "lr", "grad_norm", "point", "aux"} <= set(lines[0])
  assert any("val_moving_iou" in l for l in lines)
  assert os.path.isfile(os.path.join(workdir, "config.json"))
  assert os.listdir(os.path.join(workdir, "tensorboard", "stage1"))


@pytest.mark.slow
def test_resume_matches_straight_run(straight, tiny_root, tmp_path):
  workdir_a, _ = straight
  workdir_b = str(tmp_path / "resumed")
  train(tiny_train_config(tiny_root, 1), workdir_b, stage=1, progress=False)   # stops after step 1
  summary = train(tiny_train_config(tiny_root, 2), workdir_b, stage=1, progress=False)  # resumes at 1
  assert summary["steps"] == 2
  a, b = _leaves(_params(workdir_a, 1)), _leaves(_params(workdir_b, 1))
  assert a.keys() == b.keys()
  for k in a:
    np.testing.assert_array_equal(a[k], b[k], err_msg=k)


@pytest.mark.slow
def test_same_seed_same_parameters(straight, tiny_root, tmp_path):
  workdir_a, _ = straight
  train(tiny_train_config(tiny_root, 2), str(tmp_path / "again"), stage=1, progress=False)
  a, b = _leaves(_params(workdir_a, 1)), _leaves(_params(str(tmp_path / "again"), 1))
  for k in a:
    np.testing.assert_array_equal(a[k], b[k], err_msg=k)


@pytest.mark.slow
def test_stage2_trains_only_the_movable_head(two_stage_workdir, tiny_root):
  workdir = two_stage_workdir
  lines = [json.loads(l) for l in open(os.path.join(workdir, "metrics_stage2.jsonl"))]
  assert any("val_movable_iou" in l for l in lines) and any("movable" in l for l in lines)
  s1, s2 = _leaves(_params(workdir, 1)), _leaves(_params(workdir, 2))
  head = [k for k in s2 if "movable_head" in k]
  assert head, "stage 2 has no movable_head parameters"
  for k in s1:
    if k.startswith("['params']"):
      np.testing.assert_array_equal(s1[k], s2[k], err_msg=f"frozen {k} changed in stage 2")
  # stage2.frozen_mode='train' (the authors'): the frozen network's BN statistics keep updating.
  moved = [k for k in s1 if k.startswith("['batch_stats']") and not np.array_equal(s1[k], s2[k])]
  assert moved, "stage 2 in the authors' BN mode left every stage-1 BN statistic unchanged"
  changed = [k for k in head if k.startswith("['params']") and
             not np.array_equal(s2[k], _init_head(tiny_root)[k])]
  assert changed, "stage 2 did not change the movable head"


def test_stage2_frozen_mode_switch():
  from configs import tiny
  from streammos_jax.config import stage_config
  c = tiny.get_config()
  assert stage_config(c, 2).model.freeze_stage1 is False        # authors: BN in training mode
  c.stage2.frozen_mode = "inference"
  assert stage_config(c, 2).model.freeze_stage1 is True         # ours: running statistics
  c.stage2.frozen_mode = "bogus"
  from streammos_jax.config import validate
  with pytest.raises(ValueError, match="stage2.frozen_mode='bogus': expected one of 'train', 'inference'"):
    validate(c, "config")


def _init_head(tiny_root):
  from streammos_jax.training import optim
  from streammos_jax.config import stage_config
  from streammos_jax.training.train_step import create_state
  c = stage_config(tiny_train_config(tiny_root, 2), 2)
  state, _ = create_state(c, 2, optim.lr_schedule(0.1, 2, 2, 0.01, 1, 0.1), jax.random.PRNGKey(c.seed))
  return _leaves({"params": state.params})


@pytest.mark.slow
def test_missing_stage1_checkpoint_is_one_line_error(tiny_root, tmp_path):
  with pytest.raises(TrainingError, match="no stage-1 checkpoint"):
    train(tiny_train_config(tiny_root, 1), str(tmp_path / "empty"), stage=2, progress=False)
  r = run_cli(["train.py", "--stage", "2", "--config", "configs/tiny.py", "--workdir", str(tmp_path / "e2"),
               f"--config.data.root={tiny_root}", "--config.data.train_sequences=('00',)",
               "--config.data.val_sequences=('02',)", "--noprogress"])
  assert r.returncode != 0
  err = r.stderr.strip().splitlines()
  assert len(err) == 1 and "no stage-1 checkpoint" in err[0] and "Traceback" not in r.stderr, r.stderr


def test_bad_config_key_is_one_line_error(tmp_path):
  r = run_cli(["train.py", "--config", "configs/tiny.py", "--workdir", str(tmp_path), "--config.train.nope=1"])
  assert r.returncode != 0
  err = r.stderr.strip().splitlines()
  assert len(err) == 1 and "nope" in err[0] and "Traceback" not in r.stderr, r.stderr


@pytest.mark.slow
def test_two_devices_match_one_device(tiny_root):
  """One train step on the 2-device mesh (forced CPU devices, see conftest) equals one device."""
  from streammos_jax.data.dataset import SemanticKittiSequences
  from streammos_jax.data.loader import TrainLoader
  from streammos_jax.training import optim
  from streammos_jax.training.train_step import create_state, jit_train_step, make_train_step, put_batch
  assert jax.device_count() == 2, jax.devices()
  c = tiny_train_config(tiny_root, 2)
  c.data.run_length = 1     # one window: what is split across devices is the batch (half the compile)
  ds = SemanticKittiSequences(c.data.root, list(c.data.train_sequences), c)
  loader = TrainLoader(ds, c.train.batch_size, seed=c.seed, num_workers=1)
  batch = loader.make_batch(0)
  # The schedule train() builds for this config, so that the 2-device step is the one it compiled.
  total = _plan(c, loader.steps_per_epoch)
  sched = optim.lr_schedule(c.train.lr, total, loader.steps_per_epoch, c.train.warmup_fraction,
                            c.train.decay_every_epochs, c.train.decay_factor)
  out = []
  for devs in (jax.devices()[:1], jax.devices()):
    mesh = jax.sharding.Mesh(np.array(devs), ("data",))
    state, tx = create_state(c, 1, sched, jax.random.PRNGKey(c.seed))
    new, metrics = jit_train_step(make_train_step(c, 1, tx, sched), mesh)(state, put_batch(batch, mesh))
    assert len(new.params["memory_embedding"].sharding.device_set) == len(devs)
    out.append((jax.device_get(new.params), float(metrics["loss"])))
  (p1, l1), (p2, l2) = out
  assert abs(l1 - l2) < 1e-4 * max(1.0, abs(l1)), (l1, l2)
  for a, b in zip(jax.tree_util.tree_leaves(p1), jax.tree_util.tree_leaves(p2)):
    np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-5)


def test_lr_schedule_warmup_and_fractional_decay():
  """SPEC 6 schedule: linear warm-up, then x0.1 at each boundary; a fractional K (configs/ablation_memory.py
  decays after 0.7 of its one epoch) puts the boundary at the nearest whole step."""
  from streammos_jax.training import optim
  sched = optim.lr_schedule(0.02, total_steps=200, steps_per_epoch=98, warmup_fraction=0.02,
                            decay_every_epochs=0.7, decay_factor=0.1)
  lr = np.array([float(sched(s)) for s in range(200)])
  np.testing.assert_allclose(lr[:4], 0.02 * np.array([1, 2, 3, 4]) / 4, rtol=1e-6)   # 4 warm-up steps
  np.testing.assert_allclose(lr[4:69], 0.02, rtol=1e-6)
  np.testing.assert_allclose(lr[69:138], 0.002, rtol=1e-6)    # round(0.7 * 98) = 69
  np.testing.assert_allclose(lr[138:], 0.0002, rtol=1e-5)
  whole = optim.lr_schedule(0.02, 200, 98, 0.0, 2, 0.1)        # an int K as in configs/small.py
  assert float(whole(195)) == pytest.approx(0.02) and float(whole(196)) == pytest.approx(0.002)


def _state(config, stage: int = 1):
  from streammos_jax.training import optim
  from streammos_jax.config import stage_config
  from streammos_jax.training.train_step import create_state
  c = stage_config(config, stage)
  return create_state(c, stage, optim.lr_schedule(0.1, 2, 2, 0.01, 1, 0.1), jax.random.PRNGKey(c.seed + 7))[0]


@pytest.mark.slow
def test_warm_start_copies_weights_and_resizes_the_memory_embedding(stage1_workdir, tiny_root):
  from streammos_jax.training.warm_start import warm_start
  src = _leaves(_params(stage1_workdir, 1)["params"])
  c = tiny_train_config(tiny_root, 1)
  c.grid.bev_size = 2 * c.grid.bev_size            # another grid: memory tokens 4x as many
  state, line = warm_start(_state(c), stage1_workdir)
  got = _leaves(state.params)
  emb = [k for k in got if k.endswith("['memory_embedding']")][0]
  assert got[emb].shape[0] == 4 * src[emb].shape[0] and "1 resized" in line
  s_old, s_new = int(np.sqrt(src[emb].shape[0])), int(np.sqrt(got[emb].shape[0]))
  old = src[emb].reshape(s_old, s_old, -1)
  new = got[emb].reshape(s_new, s_new, -1)
  # Bilinear upsampling by 2: each new 2x2 block averages to about its old cell; corners equal.
  np.testing.assert_allclose(new[0, 0], old[0, 0], rtol=1e-5, atol=1e-6)
  np.testing.assert_allclose(new.mean((0, 1)), old.mean((0, 1)), rtol=1e-4, atol=1e-5)
  for k in got:
    if k != emb:
      np.testing.assert_array_equal(got[k], src[k], err_msg=k)


@pytest.mark.slow
def test_warm_start_refuses_another_network(stage1_workdir, tiny_root, tmp_path):
  from streammos_jax.training.warm_start import WarmStartError, warm_start
  c = tiny_train_config(tiny_root, 1)
  c.model.point_channels = 2 * c.model.point_channels
  with pytest.raises(WarmStartError, match="same network"):
    warm_start(_state(c), stage1_workdir)
  c = tiny_train_config(tiny_root, 1)
  c.train.init_from = str(tmp_path / "nothing")
  with pytest.raises(TrainingError, match="names no folder"):
    train(c, str(tmp_path / "w"), stage=1, progress=False)
