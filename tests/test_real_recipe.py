"""The real-scan recipe (configs/kitti_real.py): the held-out real validation split, realistic
pastes (same range, ground base, shadows along the rays), the real instance bank, the collapse
warning and the bad input that must stop training in one line."""
from __future__ import annotations

import os
import shutil

import numpy as np
import pytest

from streammos_jax.data import augment, label_maps
from streammos_jax.data.instance_bank import load_instance_bank
from streammos_jax.data.kitti_io import DataError
from streammos_jax.data.training_data import open_training_data
from streammos_jax.training.validation import collapse_warning

from conftest import SHARED   # $STREAMMOS_SHARED, ../shared if unset
TRAIN_ROOT = os.path.join(SHARED, "data", "semantickitti-train")
BANK = os.path.join(SHARED, "data", "kitti-instances")
needs_train = pytest.mark.skipif(not os.path.isdir(os.path.join(TRAIN_ROOT, "sequences", "01")),
                                 reason=f"real training scans not found at {TRAIN_ROOT}")
needs_bank = pytest.mark.skipif(not os.path.isfile(os.path.join(BANK, "index.csv")),
                                reason=f"instance bank not found at {BANK}")


def recipe(tiny_root: str):
  from configs import kitti_real
  c = kitti_real.get_config()
  c.data.root = c.data.val_root = TRAIN_ROOT
  c.data.mix_root = c.data.watch_root = tiny_root      # stands in for data/synthetic here
  c.data.mix_sequences, c.data.watch_sequences = ("00", "01"), ("02",)
  c.data.augment.instance_bank = BANK
  return c


# ----------------------------------------------------------------------------- the split

@needs_train
@needs_bank
def test_recipe_trains_on_four_sequences_and_selects_on_two_held_out(tiny_root):
  data = open_training_data(recipe(tiny_root), stage=1)
  assert data.train.primary.sequences == ["00", "02", "03", "06"]
  assert data.train.primary.num_train_samples == 32
  sets = {s.prefix: s for s in data.validation_sets}
  assert sets["val"].sequences == ("01", "10") and sets["val"].root == TRAIN_ROOT
  assert sets["watch"].sequences == ("02",)
  assert any("selects the best checkpoint" in line for line in data.lines)
  bank = data.train.primary.object_bank
  kinds = {o.kind for o in bank.external}
  assert kinds == {"person", "two_wheeler", "vehicle"} and len(bank.external) == 63


@needs_bank
def test_the_all_six_variant_trains_on_every_sequence_and_only_watches_01_and_10(tiny_root):
  from configs import kitti_real_all6
  c = kitti_real_all6.get_config()
  c.data.root = c.data.val_root = TRAIN_ROOT
  c.data.mix_root = c.data.watch_root = tiny_root
  c.data.mix_sequences, c.data.watch_sequences = ("00", "01"), ("02",)
  c.data.augment.instance_bank = BANK
  data = open_training_data(c, stage=1)
  assert data.train.primary.sequences == ["00", "01", "02", "03", "06", "10"]
  assert data.train.primary.num_train_samples == 48
  assert {s.prefix: s.sequences for s in data.validation_sets}["val"] == ("01", "10")
  assert any("(01, 10), reported only; the last checkpoint is the one used" in line for line in data.lines)
  assert not any("selects the best checkpoint" in line for line in data.lines)
  c.train.select_checkpoint = "best"      # the same overlap may not choose the checkpoint
  with pytest.raises(DataError, match=r"sequence\(s\) 01, 10 are in both .* train\.select_checkpoint='last' only watches"):
    open_training_data(c, stage=1)


@needs_train
def test_a_held_out_sequence_that_is_absent_or_trained_on_stops_in_one_line(tiny_root):
  c = recipe(tiny_root)
  c.data.val_sequences = ("01", "09")
  with pytest.raises(DataError, match=r"val sequence\(s\) 09 not found"):
    open_training_data(c, stage=1)
  c = recipe(tiny_root)
  c.data.val_sequences = ("01", "02")
  with pytest.raises(DataError, match=r"sequence\(s\) 02 are in both data.train_sequences and data.val"):
    open_training_data(c, stage=1)


@needs_train
def test_a_training_folder_without_any_moving_point_stops_in_one_line(tiny_root):
  c = recipe(tiny_root)
  c.data.train_sequences = ("03",)           # measured: no moving point in any of its ten scans
  with pytest.raises(DataError, match=r"the training sequences 03 hold no moving point in their 10 labelled"):
    open_training_data(c, stage=1)
  c.data.require_movers = False
  c.data.augment.instance_bank = ""
  assert open_training_data(c, stage=1).train.primary.sequences == ["03"]


# ----------------------------------------------------------------------------- the instance bank

@needs_bank
def test_instance_bank_keeps_where_each_object_was_scanned():
  objs = load_instance_bank(BANK, min_points=10)
  assert len(objs) == 63
  count = {k: sum(o.kind == k for o in objs) for k in ("person", "two_wheeler", "vehicle")}
  assert count == {"person": 21, "two_wheeler": 12, "vehicle": 30}
  import csv
  rows = {r["file"]: r for r in csv.DictReader(open(os.path.join(BANK, "index.csv")))}
  first = rows["Pedestrian/kittitiny_000000_0.bin"]
  o = objs[[i for i, r in enumerate(rows) if r == "Pedestrian/kittitiny_000000_0.bin"][0]]
  pts = np.fromfile(os.path.join(BANK, first["file"]), np.float32).reshape(-1, 4)
  np.testing.assert_allclose(o.xyz_Kx3 + o.source_xyz, pts[:, :3], atol=1e-5)
  assert o.static_id == 30 and o.xyz_Kx3[:, 2].min() == 0.0
  # the 0.1 m ground cut: the lowest point sits about 0.1 m above the box bottom
  assert 0.05 < o.base_lift < 0.4
  assert abs(np.hypot(*o.source_xyz[:2]) - float(first["range_m"])) < 0.6


def test_instance_bank_bad_folders_stop_in_one_line(tmp_path):
  with pytest.raises(DataError, match="instance bank folder not found"):
    load_instance_bank(str(tmp_path / "none"))
  empty = tmp_path / "empty"
  empty.mkdir()
  with pytest.raises(DataError, match="holds no index.csv"):
    load_instance_bank(str(empty))
  (empty / "index.csv").write_text("class,file,n_points,box_h,box_x,box_y,box_z\n")
  with pytest.raises(DataError, match="the instance bank is empty"):
    load_instance_bank(str(empty))
  bad = tmp_path / "bad"
  (bad / "Car").mkdir(parents=True)
  (bad / "index.csv").write_text("class,file,n_points,box_h,box_x,box_y,box_z\nCar,Car/a.bin,3,1.5,10,0,-1\n")
  (bad / "Car" / "a.bin").write_bytes(np.zeros(11, np.float32).tobytes())
  with pytest.raises(DataError, match=r"a.bin: 44 bytes is not a whole number"):
    load_instance_bank(str(bad))
  (bad / "Car" / "a.bin").write_bytes(np.zeros((2, 4), np.float32).tobytes())
  with pytest.raises(DataError, match=r"a.bin: 2 points, index.csv says 3"):
    load_instance_bank(str(bad))


# ----------------------------------------------------------------------------- placement

def _flat_scene(n: int = 40_000, seed: int = 0):
  """A flat ground at z = -1.7 around the sensor and one wall, with semantic ids."""
  rng = np.random.default_rng(seed)
  xy = rng.uniform(-30, 30, (n, 2))
  ground = np.c_[xy, np.full(n, -1.7)]
  wall = np.c_[np.full(2000, 20.0), rng.uniform(-5, 5, 2000), rng.uniform(-1.7, 1.0, 2000)]
  sem = np.r_[np.full(n, 40), np.full(2000, 50)]
  return np.r_[ground, wall], sem


def _grid():
  from configs import kitti_real
  return kitti_real.get_config().grid


def test_same_range_pastes_keep_range_elevation_and_stand_on_the_ground():
  xyz, sem = _flat_scene()
  rng = np.random.default_rng(3)
  k = 120
  body = np.c_[rng.uniform(-0.3, 0.3, (k, 2)), rng.uniform(0.0, 1.7, k)]
  body[:, 2] -= body[:, 2].min()
  src = np.array([12.0, 5.0, -1.6])                   # scanned on a ground at z = -1.7: lift 0.1
  person = augment.BankObject(body.astype(np.float32), np.full(k, 0.2, np.float32), 30, "person",
                              0.0, 0.43, src, 0.1)
  bank = augment.ObjectBank([], [person])
  style = augment.PasteStyle(placement="same_range", external_p=1.0, min_speed=(0.0, 0.0, 1.0))
  placed = augment.plan_copy_paste(bank, xyz, sem, 6, _grid(), 0.3, rng, style=style)
  assert len(placed) == 6
  r_src = np.hypot(*(body[:, :2] + src[:2]).T)
  for p in placed:
    np.testing.assert_allclose(np.sort(np.hypot(*p.xyz_Kx3[:, :2].T)), np.sort(r_src), atol=1e-6)
    assert p.xyz_Kx3[:, 2].min() == pytest.approx(-1.7 + 0.1, abs=1e-6)   # base on the local ground
    assert 1.0 <= np.linalg.norm(p.velocity_2) <= 3.0 and p.mos == 2
  # anywhere (the authors'): ranges change
  anywhere = augment.plan_copy_paste(bank, xyz, sem, 6, _grid(), 0.3, np.random.default_rng(3),
                                     style=augment.PasteStyle(external_p=1.0))
  assert any(abs(np.median(np.hypot(*p.xyz_Kx3[:, :2].T)) - np.median(r_src)) > 2 for p in anywhere)


def test_default_paste_draws_are_unchanged_by_the_new_switches():
  """The authors' style with the new switches at their defaults draws exactly as before."""
  xyz, sem = _flat_scene()
  rng = np.random.default_rng(0)
  objs = [augment.BankObject(np.c_[rng.uniform(-1, 1, (50, 2)), rng.uniform(0, 1.5, 50)].astype(np.float32),
                             np.zeros(50, np.float32), sid, augment._kind(sid), 0.3, 1.4)
          for sid in (10, 11, 30)]
  a = augment.plan_copy_paste(augment.ObjectBank(objs), xyz, sem, 5, _grid(), 0.4, np.random.default_rng(7))
  b = augment.plan_copy_paste(augment.ObjectBank(objs), xyz, sem, 5, _grid(), 0.4, np.random.default_rng(7),
                              style=augment.PasteStyle(min_speed=(0.0, 0.0, 0.0), placement="anywhere"))
  assert len(a) == len(b) == 5
  for p, q in zip(a, b):
    np.testing.assert_array_equal(p.xyz_Kx3, q.xyz_Kx3)
    np.testing.assert_array_equal(p.velocity_2, q.velocity_2)


def test_shadow_removes_the_scene_behind_a_paste_along_the_rays():
  from configs import kitti_real
  sensor = kitti_real.get_config().sensor
  xyz, sem = _flat_scene()
  wall = sem == 50
  n = xyz.shape[0]
  m = 4000   # dense enough to cover its range-view pixels, as a scanned face is
  box = np.c_[np.full(m, 10.0), np.random.default_rng(1).uniform(-0.5, 0.5, m),
              np.random.default_rng(2).uniform(-1.0, 0.5, m)]
  obj = augment.PastedObject(box, np.zeros(m, np.float32), np.zeros(2), 1, 2)
  args = (xyz.astype(np.float32), np.zeros(n, np.float32), np.ones(n, np.int32), np.zeros(n, np.int32),
          [obj], np.eye(4), 0, 0.1, sensor)
  out = augment.paste_into_frame(*args, shadow_rv=(64, 2048))
  kept = out[4][out[4] >= 0]
  behind = wall & (np.abs(xyz[:, 1]) < 0.9) & (xyz[:, 2] > -0.9) & (xyz[:, 2] < 0.7)
  assert behind.sum() > 50 and not np.isin(np.nonzero(behind)[0], kept).any()
  beside = wall & (np.abs(xyz[:, 1]) > 2.0)
  assert np.isin(np.nonzero(beside)[0], kept).all()
  no_shadow = augment.paste_into_frame(*args, shadow=False)
  assert np.isin(np.nonzero(wall)[0], no_shadow[4]).all()    # the probe's paste: nothing removed
  assert (out[4] < 0).sum() == (no_shadow[4] < 0).sum() == m


# ----------------------------------------------------------------------------- the collapse warning

def test_collapse_warning_known_answer():
  start = {"val_moving_recall": 0.56}
  assert collapse_warning(start, {"val_moving_recall": 0.20}, 1 / 3, 98, 0) is None
  line = collapse_warning(start, {"val_moving_recall": 0.064}, 1 / 3, 98, 0)
  assert line.startswith("WARNING: validation moving recall fell from 56.0 % (the starting model) to 6.4 % "
                         "at step 98") and "best checkpoint (step 0)" in line
  assert collapse_warning(None, {"val_moving_recall": 0.0}, 1 / 3, 98, None) is None
  assert collapse_warning(start, {"val_moving_recall": 0.0}, 0.0, 98, None) is None


# ----------------------------------------------------------------------------- reports

def _real_table(path, raw, car_tp, person_tp, seqs=("04", "05", "07")):
  import json
  rows = [{"id": 252, "tp": car_tp, "fn": 100 - car_tp}, {"id": 254, "tp": person_tp, "fn": 50 - person_tp}]
  per_seq = {s: raw + 0.01 * k for k, s in enumerate(seqs)}
  with open(path, "w") as f:
    json.dump({"sequences": list(seqs), "moving_iou": {"raw": {**per_seq, "overall": raw}},
               "errors_by_class": {"raw": rows}}, f)


def test_recipe_report_gives_mean_spread_and_worst_run(tmp_path, capsys):
  from streammos_jax.experiments import recipe_seeds
  for k, (raw, car, person) in enumerate(((0.30, 60, 10), (0.40, 70, 20), (0.50, 80, 30))):
    (tmp_path / f"ckpt_s{k}").mkdir()
    _real_table(tmp_path / f"ckpt_s{k}" / "real_table.json", raw, car, person)
  rep = recipe_seeds.report(str(tmp_path))
  s = rep["variants"]["raw"]
  assert s["overall"]["mean"] == pytest.approx(0.4) and s["overall"]["sd"] == pytest.approx(0.1)
  assert s["overall"]["worst"] == pytest.approx(0.3) and s["per_sequence"]["07"]["worst"] == pytest.approx(0.32)
  assert s["recall_moving_car"]["mean"] == pytest.approx(0.7)
  assert s["recall_moving_person"]["worst"] == pytest.approx(0.2)
  assert recipe_seeds.main(["--report", str(tmp_path)]) == 0
  out = capsys.readouterr().out
  assert "| raw | 40.00 +- 10.00 (worst 30.00) | 50.00 | 04: 40.0 (30.0), 05: 41.0 (31.0), 07: 42.0 (32.0) " \
         "| 70.0 (worst 60.0) | 40.0 (worst 20.0) |" in out
  assert recipe_seeds.main(["--report", str(tmp_path / "none")]) == 1
  # Another table of the same runs (measured with other settings) is reported on its own.
  _real_table(tmp_path / "ckpt_s0" / "real_table_k3.json", 0.10, 60, 40)
  assert recipe_seeds.main(["--report", str(tmp_path), "--table", "real_table_k3.json"]) == 0
  assert "| raw | 10.00 (one run) |" in capsys.readouterr().out   # no "+- nan" for a single run
  assert (tmp_path / "report_real_table_k3.json").is_file()


def test_recipe_report_splits_runs_by_base_model_and_reads_the_chosen_validation(tmp_path, capsys):
  import json
  from streammos_jax.experiments import recipe_seeds
  for name, raw in (("ckpt_s0", 0.30), ("ckpt_s1", 0.50), ("ckpt_s1x_s0", 0.20)):
    (tmp_path / name).mkdir()
    _real_table(tmp_path / name / "real_table.json", raw, 50, 0)
  with open(tmp_path / "ckpt_s0" / "metrics_stage1.jsonl", "w") as f:
    for step, v in ((0, 0.03), (20, 0.25), (40, 0.1)):
      f.write(json.dumps({"step": step, "val_moving_iou": v}) + "\n")
      f.write(json.dumps({"step": step, "loss": 1.0}) + "\n")
  rep = recipe_seeds.report(str(tmp_path))
  base = rep["variants"]["raw"]["per_base"]
  assert sorted(base) == ["ckpt", "ckpt_s1x"]
  assert base["ckpt"]["mean"] == pytest.approx(0.4) and base["ckpt"]["worst"] == pytest.approx(0.3)
  assert base["ckpt_s1x"]["n"] == 1
  assert rep["chosen_val"]["ckpt_s0"] == pytest.approx(0.25) and np.isnan(rep["chosen_val"]["ckpt_s1"])
  assert recipe_seeds.main(["--report", str(tmp_path)]) == 0
  out = capsys.readouterr().out
  assert "ckpt: 40.00 +- 14.14 (worst 30.00) over 2" in out and "ckpt_s0 30.00 (25.00)" in out
  assert "ckpt_s1x: 20.00 (one run) over 1" in out


def test_mover_facts_measures_speed_and_shift_in_cells_known_answer(tiny_root, tiny_config, capsys):
  from conftest import CAR_SPEED, DT
  from streammos_jax.experiments import mover_facts
  facts = mover_facts.folder_facts(tiny_root, ["00"], tiny_config)
  (car,) = facts["sequences"]["00"]          # the one moving car (252, instance 1), 40 points
  cell = (tiny_config.grid.crop_max[0] - tiny_config.grid.crop_min[0]) / tiny_config.grid.bev_size
  window = tiny_config.data.num_past_frames
  assert car["kind"] == "car" and car["scans"] == 6 and car["points"] == 40
  assert car["speed_mps"] == pytest.approx(CAR_SPEED, rel=1e-6)
  assert car["window_shift_cells"] == pytest.approx(CAR_SPEED * DT * window / cell, rel=1e-6)
  assert car["points_after_resample"] == pytest.approx(40 * min(1.0, tiny_config.data.points_per_frame / 380))
  assert mover_facts.main(["--data-root", tiny_root, "--sequences", "00", "--config", "tiny"]) == 0
  assert "| 00 | car | 6 | 40 |" in capsys.readouterr().out
  assert mover_facts.main(["--data-root", tiny_root, "--sequences", "09"]) == 1
  assert "error:" in capsys.readouterr().err


def test_val_curve_reads_validation_rows(tmp_path, capsys):
  import json
  from streammos_jax.experiments import val_curve
  with open(tmp_path / "metrics_stage1.jsonl", "w") as f:
    for step, iou in ((0, 0.2), (20, 0.3), (40, 0.25)):
      f.write(json.dumps({"step": step, "val_moving_iou": iou, "watch_moving_iou": 0.8}) + "\n")
      f.write(json.dumps({"step": step + 1, "loss": 1.0}) + "\n")
  rows = val_curve.validations(str(tmp_path), 1)
  assert [r["step"] for r in rows] == [0, 20, 40] and rows[1]["val_moving_iou"] == 0.3
  assert val_curve.main([str(tmp_path), "--png", str(tmp_path / "c.png")]) == 0
  assert "| 20 | 30.00 | 80.00 |" in capsys.readouterr().out and (tmp_path / "c.png").stat().st_size > 3000
  assert val_curve.main([str(tmp_path / "none")]) == 1


def test_pasted_sequence_labels_pastes_apart_and_moves_them():
  from streammos_jax.data.frames import Frame
  from streammos_jax.experiments.paste_probe import pasted_sequence
  from configs import kitti_real
  sensor = kitti_real.get_config().sensor
  xyz, sem = _flat_scene(5000)
  pts = np.c_[xyz, np.zeros(len(xyz))].astype(np.float32)
  labels = sem.astype(np.uint32)
  frames = [Frame("01", i, pts, np.eye(4), labels) for i in range(3)]
  body = np.c_[np.random.default_rng(0).uniform(-0.3, 0.3, (200, 2)) + [8.0, 0.0],
               np.random.default_rng(1).uniform(-1.6, 0.0, 200)]
  objs = [augment.PastedObject(body, np.zeros(200, np.float32), np.array([1.5, 0.0]), 2, 2, "person")]
  out = pasted_sequence(frames, objs, sensor, 0.1, True, (64, 2048))
  for n, fr in enumerate(out):
    pasted = label_maps.instance(fr.labels_N) >= 1000
    assert pasted.sum() > 100 and (label_maps.semantic(fr.labels_N[pasted]) == 254).all()
    # the newest frame holds it where it was placed; n frames earlier n x 0.1 s x 1.5 m/s back
    np.testing.assert_allclose(fr.points_Nx4[pasted, 0].mean(), 8.0 - 0.15 * (2 - n), atol=0.05)
    assert set(np.unique(fr.labels_N[~pasted])) <= {40, 50} and (~pasted).sum() > 4000


def test_paste_probe_scores_each_pasted_kind_known_answer():
  from streammos_jax.data.frames import Frame
  from streammos_jax.experiments import paste_probe
  # 10 real moving-car points, 4 pasted moving persons, 6 pasted moving cars, 20 static
  sem = np.r_[np.full(10, 252), np.full(4, 254), np.full(6, 252), np.full(20, 40)].astype(np.uint32)
  inst = np.r_[np.full(10, 1), np.full(4, 1000), np.full(6, 1001), np.zeros(20)].astype(np.uint32)
  frame = Frame("01", 0, np.zeros((40, 4), np.float32), np.eye(4), sem | (inst << 16))
  pred = np.ones(40, np.int32)
  pred[:5] = pred[10:11] = pred[14:20] = 2        # half the real cars, one person, every pasted car

  class Fake:
    def reset(self):
      pass

    def stream(self, frames):
      return ((f, {"raw": pred}) for f in frames)

  s = paste_probe.score(Fake(), [frame])
  assert s["real_recall"] == 0.5 and s["pasted_recall"] == 0.7
  assert s["pasted_person_recall"] == 0.25 and s["pasted_vehicle_recall"] == 1.0
  assert s["pasted_two_wheeler_moving_points"] == 0 and np.isnan(s["pasted_two_wheeler_recall"])
  table = paste_probe.markdown({"same_range, shadow": {"01": s}})
  assert "| same_range, shadow | 01 | 50.0 (10) | 70.0 (10) | 100.0 (6) | - | 25.0 (4) |" in table
  assert paste_probe.parse_ways("same_range:shadow,anywhere:none") == (("same_range", True), ("anywhere", False))
  assert paste_probe.parse_ways("all") == paste_probe.WAYS
  with pytest.raises(ValueError, match="nowhere:shadow"):
    paste_probe.parse_ways("nowhere:shadow")
  assert paste_probe.parse_kinds("all") is None
  assert paste_probe.parse_kinds("person, vehicle") == ("person", "vehicle")
  for bad in ("", "persons", "person,bus"):
    with pytest.raises(ValueError, match="--kinds"):
      paste_probe.parse_kinds(bad)
  frames = [Frame("01", i, np.full((3 + i, 4), i, np.float32), np.eye(4) * (i + 1), None, f"{i:06d}")
            for i in range(3)]
  held = paste_probe.held_sensor(frames)
  assert [(f.idx, f.name) for f in held] == [(0, "000000"), (1, "000001"), (2, "000002")]
  assert all(f.points_Nx4 is frames[-1].points_Nx4 and (f.pose_4x4 == frames[-1].pose_4x4).all() for f in held)
  assert paste_probe.parse_speeds("1,1.2,0.5") == (1.0, 1.2, 0.5)
  for bad in ("1,2", "1,x,2", "1,-1,2", "1,nan,2"):
    with pytest.raises(ValueError, match="three non-negative"):
      paste_probe.parse_speeds(bad)


# ----------------------------------------------------------------------------- the loop

@pytest.mark.slow
def test_fine_tune_validates_its_start_keeps_it_a_candidate_and_warns(stage1_workdir, tiny_root, tmp_path, capsys):
  """A fine-tune (train.init_from) validates the starting model at step 0 and every
  train.eval_every_steps, on the selection set and the watched one; the step-0 state is a
  checkpoint candidate; a recall below collapse_ratio of the start's prints the warning."""
  import json
  from helpers import tiny_train_config
  from streammos_jax.checkpoint import store
  from streammos_jax.training.train_loop import train
  c = tiny_train_config(tiny_root, 3)
  c.train.init_from = stage1_workdir
  c.train.eval_every_steps = 2
  c.data.watch_root, c.data.watch_sequences = tiny_root, ("01",)
  c.train.collapse_ratio = 1e9          # any recall is "below" it: the warning must print
  summary = train(c, str(tmp_path), stage=1, progress=False)
  rows = [json.loads(line) for line in open(tmp_path / "metrics_stage1.jsonl")]
  val_steps = [r["step"] for r in rows if "val_moving_iou" in r]
  assert val_steps == [0, 2, 3] and summary["steps"] == 3
  assert all("watch_moving_recall" in r and "val_moving_precision" in r for r in rows if "val_moving_iou" in r)
  assert summary["start_val"]["val_moving_recall"] == rows[0]["val_moving_recall"]
  start_ok = summary["start_val"]["val_moving_recall"] > 0
  out = capsys.readouterr().out
  assert ("WARNING: validation moving recall fell from" in out) == start_ok
  assert (summary["warning"] is not None) == start_ok
  best = store._best_step(os.path.join(str(tmp_path), "stage1", "best"), [0, 2, 3])
  ious = {r["step"]: r["val_moving_iou"] for r in rows if "val_moving_iou" in r}
  assert best in ious and ious[best] == max(ious.values()) == summary["best_val_iou"]
  # overlapping split: one line before any step
  c.data.val_sequences = ("01",)
  with pytest.raises(DataError, match="in both data.train_sequences and data.val_sequences"):
    train(c, str(tmp_path / "other"), stage=1, progress=False)


@pytest.mark.slow
def test_select_last_validates_a_trained_on_sequence_and_keeps_the_last_step(stage1_workdir, tiny_root, tmp_path):
  """train.select_checkpoint='last': validation still runs (the collapse warning's input) on a
  sequence also trained on, no best checkpoint is written, and loading takes the last step."""
  import json
  from helpers import tiny_train_config
  from streammos_jax.checkpoint import store
  from streammos_jax.training.train_loop import train
  c = tiny_train_config(tiny_root, 3)
  c.train.init_from = stage1_workdir
  c.train.eval_every_steps = 2
  c.train.select_checkpoint = "last"
  c.data.val_sequences = ("01",)        # trained on too: allowed, it is only watched
  summary = train(c, str(tmp_path), stage=1, progress=False)
  rows = [json.loads(line) for line in open(tmp_path / "metrics_stage1.jsonl")]
  assert [r["step"] for r in rows if "val_moving_iou" in r] == [0, 2, 3]
  assert summary["best_step"] is None and summary["start_val"] is not None
  best_dir = tmp_path / "stage1" / "best"
  assert not best_dir.is_dir() or not [s for s in os.listdir(best_dir) if s.isdigit()]
  assert store.find_stage_dir(str(tmp_path)) == (1, os.path.join(str(tmp_path), "stage1", "latest", "3"))


def test_threshold_sweep_matches_validation_at_the_argmax_and_refuses_mini(stage1_workdir, tiny_root, tmp_path, capsys):
  """At 0.5 the sweep is the in-training validation's number; the summary counts known answers;
  mini's sequences are refused in one line."""
  import json
  from streammos_jax.checkpoint.loading import load_model
  from streammos_jax.data.frames import kitti_frames
  from streammos_jax.experiments import threshold_sweep
  from streammos_jax.segment import Segmenter
  from streammos_jax.training.validation import stream_metrics
  config, variables, _, _ = load_model(stage1_workdir)
  frames = list(kitti_frames(tiny_root, ["00"]))
  seg = Segmenter(config, variables, tta=False, variants=("raw",))
  got = threshold_sweep.sweep(seg, frames, (0.2, 0.5, 0.8))
  want = stream_metrics(config, variables, frames, "val")
  assert got[0.5]["iou"] == pytest.approx(want["val_moving_iou"])
  assert got[0.2]["recall"] >= got[0.5]["recall"] >= got[0.8]["recall"]   # a higher bar finds fewer
  summ = threshold_sweep.summary({"a": {0.5: {"iou": 0.2}, 0.7: {"iou": 0.3}},
                                  "b": {0.5: {"iou": 0.4}, 0.7: {"iou": 0.1}}})
  assert summ[0.7] == {"mean": pytest.approx(0.2), "worst": pytest.approx(0.1), "better": 1, "worse": 1}
  mini = tmp_path / "semantickitti-mini"
  mini.mkdir()
  assert threshold_sweep.main([stage1_workdir, "--data-root", str(mini), "--sequences", "04"]) == 2
  assert "the real mini set is for measuring only" in capsys.readouterr().err
  out_json = str(tmp_path / "sweep.json")
  assert threshold_sweep.main([stage1_workdir, "--data-root", tiny_root, "--sequences", "00",
                               "--thresholds", "0.7", "--json", out_json]) == 0
  assert "| **mean** |" in capsys.readouterr().out
  with open(out_json) as f:
    plain = json.load(f)
  assert sorted(plain["summary"]) == ["0.5", "0.7"]
  assert threshold_sweep.main([stage1_workdir, "--data-root", tiny_root, "--sequences", "00",
                               "--thresholds", "0.7", "--tta", "--json", out_json]) == 0
  with open(out_json) as f:
    flipped = json.load(f)["results"][stage1_workdir]
  want_tta = threshold_sweep.sweep(Segmenter(config, variables, tta=True, variants=("raw",)), frames, (0.5, 0.7))
  assert flipped["0.7"]["iou"] == pytest.approx(want_tta[0.7]["iou"])
  assert flipped["0.5"]["precision"] != plain["results"][stage1_workdir]["0.5"]["precision"]   # the flips ran
  with pytest.raises(SystemExit):
    threshold_sweep.main([stage1_workdir, "--data-root", tiny_root, "--thresholds", "1.5"])
