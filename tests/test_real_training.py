"""Training on real SemanticKITTI scans: the folder of 60 training scans read in place.

Checks what a user with a partial benchmark gets (absent sequences and frames said in one line),
the simulator mix, the copy-paste bank built from the real objects as the authors' code builds and
draws it, and that the paper network's loss falls on one real window. Skips where
../shared/data/semantickitti-train is absent.
"""
from __future__ import annotations

import collections
import os

import numpy as np
import pytest

from conftest import SHARED
from streammos_jax.data import augment, label_maps
from streammos_jax.data.kitti_io import DataError
from streammos_jax.data.training_data import MixedRuns, open_training_data

TRAIN_ROOT = os.environ.get("STREAMMOS_REAL_TRAIN") or os.path.join(SHARED, "data", "semantickitti-train")
needs_train = pytest.mark.skipif(
    not os.path.isdir(os.path.join(TRAIN_ROOT, "sequences", "01")),
    reason=f"real training scans not found at {TRAIN_ROOT} ($STREAMMOS_SHARED/data/semantickitti-train; "
           "set STREAMMOS_SHARED or STREAMMOS_REAL_TRAIN)")
SEQS = ("00", "01", "02", "03", "06", "10")
# The authors' copy-paste classes (their bank's eight folders) as SemanticKITTI static ids.
AUTHORS_CLASSES = {10: "car", 18: "truck", 20: "other-vehicle", 11: "bicycle", 31: "bicyclist",
                   15: "motorcycle", 32: "motorcyclist", 30: "person"}


def paper_config(root: str = TRAIN_ROOT):
  from configs import streammos_v
  c = streammos_v.get_config()
  c.data.root = root
  return c


class _Runs:
  def __init__(self, n, tag):
    self.num_train_samples, self.tag, self.data_cfg = n, tag, None

  def train_sample(self, i, rng):
    return (self.tag, i)


def test_mixed_runs_epoch_known_answer():
  m = MixedRuns(_Runs(48, "real"), _Runs(392, "sim"), 0.5)
  assert (m.num_primary, m.num_mix) == (392, 392)
  got = [m.train_sample(i, None) for i in range(m.num_train_samples)]
  assert collections.Counter(t for t, _ in got) == {"real": 392, "sim": 392}
  assert sorted(j for t, j in got if t == "sim") == list(range(392))          # each once
  real = collections.Counter(j for t, j in got if t == "real")
  assert set(real) == set(range(48)) and set(real.values()) == {8, 9}          # cycled evenly
  # the epoch depends on the larger side only: 10 real runs give the same epoch
  assert MixedRuns(_Runs(10, "real"), _Runs(392, "sim"), 0.5).num_train_samples == 784
  # a primary larger than the mix: its runs once each, the mix cycled
  big = MixedRuns(_Runs(1000, "real"), _Runs(100, "sim"), 0.25)
  assert (big.num_primary, big.num_mix) == (1000, 334)
  for bad in (0.0, 1.0, -0.1):
    with pytest.raises(ValueError, match="mix_fraction"):
      MixedRuns(_Runs(4, "a"), _Runs(4, "b"), bad)


@needs_train
def test_paper_config_on_the_training_folder_says_what_is_missing():
  data = open_training_data(paper_config(), stage=1)
  text = "\n".join(data.lines)
  assert "train sequence(s) 04, 05, 07, 09 not found; using 00, 01, 02, 03, 06, 10" in text
  # 00, 01, 02, 06, 10: all ten frames listed; 03: only frame 0. With the authors' sequence start
  # (data.sequence_start="future") every listed frame ends a run, frames 0-3 with the frames after.
  assert "11,284 frames listed, 51 of them in" in text and "51 training runs end on one" in text
  assert data.train.num_train_samples == 51
  assert data.val is None and data.lines[2].endswith(
      "val sequence(s) 08 not found; in-training validation is skipped and the latest checkpoint is "
      "the one used")
  assert len(data.lines) == 3 and all("\n" not in line for line in data.lines)
  stage2 = open_training_data(paper_config(), stage=2)       # stage 2: every run, no frame list
  assert stage2.train.num_train_samples == 6 * 10
  repeat = paper_config()
  repeat.data.sequence_start = "repeat"                     # ours: runs from frame T - 1 = 2 on
  assert open_training_data(repeat, stage=1).train.num_train_samples == 40
  assert open_training_data(repeat, stage=2).train.num_train_samples == 6 * 8


@needs_train
def test_missing_sequences_can_be_an_error(tmp_path):
  c = paper_config()
  c.data.missing_sequences = "error"
  with pytest.raises(DataError, match=r"semantickitti-train/sequences: train sequence\(s\) 04, 05, 07, 09"):
    open_training_data(c, stage=1)
  c = paper_config(str(tmp_path))
  with pytest.raises(DataError, match="none of data.train_sequences is there"):
    open_training_data(c, stage=1)


@needs_train
def test_kitti_real_config_mixes_real_and_simulated_runs(tiny_root):
  from configs import kitti_real_v1   # the first recipe: all six sequences (kitti_real: test_real_recipe.py)
  c = kitti_real_v1.get_config()
  c.data.root = TRAIN_ROOT
  c.data.mix_root = c.data.val_root = tiny_root        # stands in for data/synthetic here
  c.data.mix_sequences, c.data.val_sequences = ("00", "01"), ("02",)
  data = open_training_data(c, stage=1)
  assert isinstance(data.train, MixedRuns) and data.train.primary.num_train_samples == 48
  assert data.train.mix.num_train_samples == 4 + 3      # the tiny sequences: 6 and 5 frames, T = 3
  assert data.train.num_primary == 48 and data.train.num_mix == 48
  assert data.val is not None and data.val.sequences == ["02"]
  assert any(line.startswith("training mix: 48 samples an epoch from") for line in data.lines)
  rng = np.random.default_rng(0)
  real = data.train.train_sample(0, rng)
  sim = data.train.train_sample(data.train.num_primary, rng)
  assert real["feats_TxFxPx7"].shape == sim["feats_TxFxPx7"].shape == (3, 3, 12_000, 7)


@pytest.fixture(scope="module")
def real_bank():
  from streammos_jax.data.dataset import SemanticKittiSequences
  c = paper_config()
  ds = SemanticKittiSequences(TRAIN_ROOT, list(SEQS), c)
  return ds, ds.object_bank


def _instances(ds, min_points: int, max_radius: float = 6.0) -> collections.Counter:
  """Independent count of the bank's objects: (static class) over every labelled scan."""
  out = collections.Counter()
  for seq, idx in ds.frames:
    raw = ds.raw_labels(seq, idx)
    xyz = ds.scan(seq, idx)[:, :2]
    sem, inst = raw & 0xFFFF, raw >> 16
    for key in np.unique(raw[np.isin(sem, label_maps.COPY_PASTE_IDS) & (inst > 0)]):
      pts = xyz[raw == key]
      if len(pts) < min_points or np.linalg.norm(pts - pts.mean(0), axis=1).max() > max_radius:
        continue
      s = int(key & 0xFFFF)
      out[label_maps.MOVING_TO_STATIC.get(s, s)] += 1
  return out


@needs_train
def test_real_object_bank_as_the_authors_build_it(real_bank):
  ds, bank = real_bank
  got = collections.Counter(o.static_id for o in bank.objects)
  assert got == _instances(ds, min_points=10)          # every instance of every scan, >= 10 points
  # measured: 371 cars, 12 bicycles, 11 other-vehicles, 10 motorcyclists (00's moving one, id 255),
  # 10 motorcycles, 10 trucks; no person of 10 points or more
  assert got == {10: 371, 11: 12, 20: 11, 32: 10, 15: 10, 18: 10} and set(got) <= set(AUTHORS_CLASSES)
  # moving instances join their static class: the 6 moving cars of 01 and 02's two are cars here
  sem01 = label_maps.semantic(ds.raw_labels("01", 0))
  assert (sem01 == 252).sum() == 329
  objs = augment.extract_objects(ds.scan("01", 0), ds.raw_labels("01", 0), 10)
  assert {o.static_id for o in objs} <= set(AUTHORS_CLASSES) and 252 not in {o.static_id for o in objs}
  kinds = {o.static_id: o.kind for o in bank.objects}
  assert kinds[10] == kinds[18] == kinds[20] == "vehicle"
  assert {k for s, k in kinds.items() if s in (11, 15, 31, 32)} <= {"two_wheeler"}


@needs_train
def test_real_bank_draws_classes_and_speeds_as_the_authors(real_bank):
  ds, bank = real_bank
  c = paper_config()
  style = augment.PasteStyle.from_config(c.data.augment)
  assert style.balance == "class" and style.max_speed == (15.0, 8.0, 3.0) and style.moving_p == 1.0
  rng = np.random.default_rng(0)
  n = 4000
  draws = [augment._draw_object(bank, style, rng).static_id for _ in range(n)]
  classes = sorted({o.static_id for o in bank.objects})
  freq = collections.Counter(draws)
  for s in classes:   # uniform over the classes present (their random.choice of a folder)
    assert abs(freq[s] / n - 1 / len(classes)) < 0.03, (s, freq)
  kind_style = augment.PasteStyle(balance="kind")
  kinds = collections.Counter(augment._draw_object(bank, kind_style, rng).kind for _ in range(n))
  assert all(abs(v / n - 1 / len(kinds)) < 0.03 for v in kinds.values())
  # speeds |v| ~ U(0, max of the kind); label moving from 1 m/s, static under 0.3, ignored between
  xyz = ds.scan("01", 5)[:, :3]
  sem = label_maps.semantic(ds.raw_labels("01", 5))
  placed = augment.plan_copy_paste(bank, xyz, sem, 200, c.grid, 0.4, np.random.default_rng(1), style=style)
  assert len(placed) > 50
  for p in placed:
    speed = float(np.linalg.norm(p.velocity_2))
    assert p.mos == augment.speed_label(speed) and p.movable == 2
  vmax = {"vehicle": 15.0, "two_wheeler": 8.0, "person": 3.0}
  assert augment.speed_label(0.29) == 1 and augment.speed_label(0.5) == 0 and augment.speed_label(1.0) == 2
  speeds = [float(np.linalg.norm(p.velocity_2)) for p in placed]
  assert max(speeds) <= vmax["vehicle"] and max(speeds) > 8.0


@needs_train
@pytest.mark.slow
def test_paper_network_loss_falls_on_one_real_window():
  """The paper network (configs/streammos_v.py: its layers, widths and heads) overfits one real
  window of sequence 01: the loss of the last of 5 steps on that batch is well below the first.
  For this CPU the BEV grid is halved (256 cells over the paper's 100 m crop), one window per run
  and 16k points per frame; the full-size step is what train.py runs on a GPU."""
  import jax
  from streammos_jax.data.dataset import SemanticKittiSequences
  from streammos_jax.data.loader import stack_samples
  from streammos_jax.training import optim
  from streammos_jax.training.train_step import create_state, jit_train_step, make_train_step, put_batch
  c = paper_config()
  c.data.points_per_frame = 16_000         # the network unchanged; fewer points per frame for this CPU
  c.data.run_length = 1
  c.grid.bev_size = 256
  c.data.augment.enabled = False
  c.model.dropout = 0.0
  c.train.batch_size = 1
  c.train.replicas = 1                      # one sample: one loss pool
  c.model.scan_unroll = 1
  ds = SemanticKittiSequences(TRAIN_ROOT, ["01"], c)
  batch = stack_samples([ds.train_sample(ds.num_train_samples - 1, np.random.default_rng(0))])
  assert (batch["mos_BxTxP"] == 2).sum() > 20      # 33 of the 16k points: moving cars
  schedule = optim.lr_schedule(0.02, 5, 5, 0.0, 100.0, 0.1)
  state, tx = create_state(c, 1, schedule, jax.random.PRNGKey(0))
  mesh = jax.sharding.Mesh(np.array(jax.devices()[:1]), ("data",))
  step = jit_train_step(make_train_step(c, 1, tx, schedule), mesh)
  batch = put_batch(batch, mesh)
  losses = []
  for _ in range(5):
    state, metrics = step(state, batch)
    losses.append(float(metrics["loss"]))
  assert all(np.isfinite(losses)) and losses[-1] < 0.8 * losses[0], losses


def _table_json(path, raw, v, seqs=("04", "05", "07")):
  import json
  with open(path, "w") as f:
    json.dump({"sequences": list(seqs), "moving_iou": {"raw": {"overall": raw}, "V": {"overall": v}},
               "precision": {"raw": 0.5, "V": 0.5}, "recall": {"raw": 0.25, "V": 0.25}}, f)
  return str(path)


def test_learning_curve_table_and_plot(tmp_path, capsys):
  from streammos_jax.experiments import learning_curve
  a = _table_json(tmp_path / "a.json", 0.3, 0.35)
  b = _table_json(tmp_path / "b.json", 0.5, 0.55)
  png = tmp_path / "curve.png"
  assert learning_curve.main([f"60={b}", f"0={a}", "--png", str(png)]) == 0
  out = capsys.readouterr().out.splitlines()
  assert out[2] == "| 0 | 30.00 | 35.00 | 50.0 | 25.0 |" and out[3].startswith("| 60 | 50.00 | 55.00")
  assert png.stat().st_size > 5000
  c = _table_json(tmp_path / "c.json", 0.1, 0.1, seqs=("00", "04"))
  assert learning_curve.main([f"0={a}", f"10={c}"]) == 1
  assert "different sequences" in capsys.readouterr().err
  assert learning_curve.main([f"x={a}"]) == 1 and learning_curve.main([f"1={tmp_path}/none.json"]) == 1


@needs_train
@pytest.mark.slow
def test_train_py_on_the_real_folder_both_stages(tmp_path):
  """train.py on the real training scans: the authors' frame list, the real bank, the real poses;
  the tiny network (the data path is the one the paper config takes), one step a stage."""
  from helpers import run_cli
  args = ["train.py", "--config", "configs/tiny.py", "--workdir", str(tmp_path), "--noprogress",
          f"--config.data.root={TRAIN_ROOT}", "--config.data.train_frame_list=authors",
          "--config.data.train_sequences=('00','01','03','04')", "--config.data.val_sequences=('08',)",
          "--config.train.max_steps=1", "--config.data.points_per_frame=2048",
          "--config.data.augment.copy_paste_max=8"]
  r = run_cli(args + ["--stage", "1"], timeout=600)
  assert r.returncode == 0, r.stderr[-2000:]
  assert "train sequence(s) 04 not found; using 00, 01, 03" in r.stdout
  assert "51 of them" not in r.stdout and "21 of them in" in r.stdout       # 00: 10, 01: 10, 03: 1
  assert "in-training validation is skipped" in r.stdout
  assert os.path.isdir(tmp_path / "stage1")
  r = run_cli(args + ["--stage", "2"], timeout=600)
  assert r.returncode == 0, r.stderr[-2000:]
  assert "data.train_frame_list" not in r.stdout and os.path.isdir(tmp_path / "stage2")


def test_seed_summary_known_answer(tmp_path, capsys):
  from streammos_jax.experiments import seeds
  files = [_table_json(tmp_path / f"s{i}.json", raw, raw + 0.05) for i, raw in enumerate((0.3, 0.4, 0.5))]
  s = seeds.summarize([__import__("json").load(open(f)) for f in files])
  assert s["raw"]["iou"][:2] == pytest.approx((0.4, 0.1)) and s["V"]["iou"][2:] == pytest.approx((0.35, 0.55))
  assert "VI" not in s
  assert seeds.main(files) == 0
  assert "| raw | 40.00 +- 10.00 | 30.00-50.00 | 50.0 +- 0.0 | 25.0 +- 0.0 |" in capsys.readouterr().out
  assert seeds.main([str(tmp_path / "none.json")]) == 1


def test_evaluate_reads_val_and_test_from_val_root():
  from configs import kitti_real, kitti_real_v1, small
  from streammos_jax.data.training_data import split_root
  c = kitti_real_v1.get_config()
  assert split_root(c, "val") == split_root(c, "test") == "data/synthetic"
  assert split_root(c, "train") == c.data.root == "$STREAMMOS_SHARED/data/semantickitti-train"
  c = kitti_real.get_config()          # the held-out real split: val 01, 10 of the training folder
  assert split_root(c, "val") == c.data.root and c.data.val_sequences == ("01", "10")
  s = small.get_config()
  assert split_root(s, "val") == s.data.root == "data/synthetic"


@needs_train
def test_real_table_leaves_the_sample_out_for_a_model_trained_on_it(tmp_path):
  from configs import kitti_real, small
  from streammos_jax.evaluation.real_table import trained_on_sample
  DEFAULT_SAMPLE = os.path.join(SHARED, "data", "semantickitti-sample")
  if not os.path.isdir(os.path.join(DEFAULT_SAMPLE, "sequences", "00")):
    pytest.skip(f"{DEFAULT_SAMPLE} absent")
  c = kitti_real.get_config()
  c.data.root = TRAIN_ROOT
  assert trained_on_sample(c, DEFAULT_SAMPLE)
  c.data.root = str(tmp_path)                  # training on other scans, the sample only in the mix
  c.data.mix_root = TRAIN_ROOT
  assert trained_on_sample(c, DEFAULT_SAMPLE)
  c.data.mix_fraction = 0.0
  assert not trained_on_sample(c, DEFAULT_SAMPLE)
  assert not trained_on_sample(small.get_config(), DEFAULT_SAMPLE)
  assert trained_on_sample(kitti_real.get_config(), DEFAULT_SAMPLE)   # $STREAMMOS_SHARED/... (conftest sets it)
