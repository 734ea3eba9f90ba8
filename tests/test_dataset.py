"""Dataset windows, training runs, augmentation, copy-paste and the deterministic loader."""
from __future__ import annotations

import numpy as np
import pytest

from conftest import CAR_SPEED, DT, N_STATIC
from streammos_jax.data import augment, loader
from streammos_jax.data.dataset import SemanticKittiSequences, eval_pad_size


@pytest.fixture()
def ds(tiny_root, tiny_config):
  return SemanticKittiSequences(tiny_root, ["00", "01", "02"], tiny_config)


def _no_aug(cfg):
  cfg.data.augment.enabled = False
  return cfg


def test_frames_and_runs(ds):
  assert len(ds.frames) == 15 and ds.frames[0] == ("00", 0) and ds.frames[-1] == ("02", 3)
  # run_length 2 (tiny): S - T + 1 runs per sequence.
  assert ds.num_train_samples == 5 + 4 + 3


def test_eval_window_alignment_and_shapes(ds, tiny_config):
  w = ds.window("00", 4, "eval")
  F, P = tiny_config.data.num_past_frames + 1, tiny_config.data.eval_points
  assert w["feats_FxPx7"].shape == (F, P, 7) and w["feats_FxPx7"].dtype == np.float32
  assert w["valid_FxP"].shape == (F, P) and w["mos_P"].shape == (P,)
  assert w["num_points"] == N_STATIC + 80 and w["has_labels"]
  n = w["valid_FxP"][0].sum()
  np.testing.assert_array_equal(w["index_P"][:n], np.arange(n))
  assert (w["index_P"][n:] == -1).all()
  # Static points are identical across the frames once aligned into frame 4.
  for f in range(1, F):
    np.testing.assert_allclose(w["feats_FxPx7"][f, :N_STATIC, :3],
                               w["feats_FxPx7"][0, :N_STATIC, :3], atol=1e-4)
  # The moving car is displaced by its motion, the parked car is not.
  car0 = w["feats_FxPx7"][0, N_STATIC + 40:N_STATIC + 80, :3]
  car1 = w["feats_FxPx7"][1, N_STATIC + 40:N_STATIC + 80, :3]
  assert np.linalg.norm((car0 - car1).mean(0)) == pytest.approx(CAR_SPEED * DT, rel=0.05)
  np.testing.assert_array_equal(np.unique(w["mos_P"][:n]), [1, 2])
  assert (w["mos_P"][N_STATIC + 40:n] == 2).all() and (w["movable_P"][N_STATIC:n] == 2).all()


def test_sequence_start_repeats_earliest(ds):
  w = ds.window("01", 0, "eval")
  for f in range(1, w["feats_FxPx7"].shape[0]):
    np.testing.assert_array_equal(w["feats_FxPx7"][f], w["feats_FxPx7"][0])
  w1 = ds.window("01", 1, "eval")
  np.testing.assert_array_equal(w1["feats_FxPx7"][2], w1["feats_FxPx7"][1])


def test_nonfinite_and_unlabelled(ds):
  w = ds.window("02", 3, "eval")  # 7 NaN points appended, no labels for frame 3
  assert w["num_points"] == N_STATIC + 80 + 7 and not w["has_labels"]
  assert (w["mos_P"] == 0).all() and (w["movable_P"] == 0).all()
  assert np.isfinite(w["feats_FxPx7"]).all()
  idx = w["index_P"][w["valid_FxP"][0]]
  assert idx.max() < N_STATIC + 80  # NaN points never reach the network (they get label 0)
  w0 = ds.window("02", 0, "eval")
  assert w0["has_labels"] and (w0["mos_P"] == 2).sum() == 40


def test_eval_pad_size_buckets():
  assert eval_pad_size(10, 4096) == eval_pad_size(4096, 4096) == 4096   # eval_points: the first bucket
  assert [eval_pad_size(n, 32_768) for n in (32_769, 49_152, 49_153, 98_305, 118_754)] == [
      49_152, 49_152, 65_536, 131_072, 131_072]
  assert eval_pad_size(170_000, 160_000) == 196_608
  sizes = [eval_pad_size(n, 100) for n in range(1, 5000)]
  assert all(s >= max(n, 100) and (n <= 100 or s < 1.5 * n + 1) for n, s in zip(range(1, 5000), sizes))
  assert len(set(sizes)) == 13   # 100, 128, 192, 256, 384, ..., 4096, 6144


def test_eval_window_larger_than_eval_points(tiny_root, tiny_config):
  """A scan larger than data.eval_points is padded to the next bucket, never refused; every frame
  of the window shares that size and the points are the same as with a large eval_points."""
  tiny_config.data.eval_points = 100
  small = SemanticKittiSequences(tiny_root, ["00"], tiny_config).window("00", 2, "eval")
  assert small["feats_FxPx7"].shape == (3, 384, 7) and small["index_P"].shape == (384,)  # 380 points
  tiny_config.data.eval_points = 1024
  big = SemanticKittiSequences(tiny_root, ["00"], tiny_config).window("00", 2, "eval")
  n = big["valid_FxP"].sum(1)
  np.testing.assert_array_equal(small["valid_FxP"].sum(1), n)
  np.testing.assert_array_equal(small["feats_FxPx7"], big["feats_FxPx7"][:, :384])
  np.testing.assert_array_equal(small["index_P"], big["index_P"][:384])
  forced = SemanticKittiSequences(tiny_root, ["00"], tiny_config).window("00", 2, "eval", pad_to=2000)
  assert forced["feats_FxPx7"].shape == (3, 2000, 7)
  with pytest.raises(ValueError, match="pad_to=300"):
    SemanticKittiSequences(tiny_root, ["00"], tiny_config).window("00", 2, "eval", pad_to=300)


def test_train_window_resamples(ds, tiny_config):
  w = ds.window("00", 3, "train", rng=np.random.default_rng(0))
  P = tiny_config.data.points_per_frame
  assert w["feats_FxPx7"].shape == (3, P, 7) and w["valid_FxP"].all()
  assert set(np.unique(w["mos_P"])) <= {1, 2} and "index_P" not in w


def test_train_sample_shapes_and_shared_draw(ds, tiny_config, monkeypatch):
  calls = []
  orig = augment.draw_geometric
  monkeypatch.setattr(augment, "draw_geometric", lambda *a: calls.append(1) or orig(*a))
  s = ds.train_sample(3, np.random.default_rng(1))
  T, F, P = tiny_config.data.run_length, 3, tiny_config.data.points_per_frame
  assert s["feats_TxFxPx7"].shape == (T, F, P, 7) and s["valid_TxFxP"].shape == (T, F, P)
  assert s["mos_TxP"].shape == (T, P) and s["movable_TxP"].dtype == np.int32
  assert len(calls) == 1
  lo, hi = np.array(tiny_config.grid.crop_min), np.array(tiny_config.grid.crop_max)
  xyz = s["feats_TxFxPx7"][..., :3]
  # data.augment.order='authors' (the default): the crop comes first, so augmented points may
  # leave it by at most the shift and scale; with 'ours' the crop is applied after augmentation.
  reach = (np.abs(np.r_[lo, hi]).max() + np.linalg.norm(tiny_config.data.augment.shift)) * 1.06
  assert np.isfinite(xyz).all() and (np.linalg.norm(xyz[..., :2], axis=-1) <= reach * np.sqrt(2)).all()


def test_train_sample_crop_after_augmentation_in_our_order(tiny_root, tiny_config):
  tiny_config.data.augment.order = "ours"
  ds = SemanticKittiSequences(tiny_root, ["00", "01"], tiny_config)
  s = ds.train_sample(3, np.random.default_rng(1))
  lo, hi = np.array(tiny_config.grid.crop_min), np.array(tiny_config.grid.crop_max)
  xyz = s["feats_TxFxPx7"][..., :3]
  assert (xyz >= lo).all() and (xyz < hi).all()


def test_geometric_draw_applied_to_all_frames_and_windows(tiny_root, tiny_config):
  tiny_config.grid.crop_min = (-500.0, -500.0, -500.0)
  tiny_config.grid.crop_max = (500.0, 500.0, 500.0)
  ds = SemanticKittiSequences(tiny_root, ["00"], tiny_config)
  draw = augment.draw_geometric(np.random.default_rng(3), tiny_config.data.augment)
  draw.jitter_std = 0.0
  plain = ds._build_run("00", [2, 3], np.random.default_rng(0), None, [])   # same resampling draws
  aug = ds._build_run("00", [2, 3], np.random.default_rng(0), draw, [])
  n = plain["valid_FxP"][0, 0].sum()
  want = plain["feats_FxPx7"][..., :n, :3] @ draw.matrix_4x4[:3, :3].T + draw.matrix_4x4[:3, 3]
  np.testing.assert_allclose(aug["feats_FxPx7"][..., :n, :3], want, atol=1e-3)
  # Ranges are recomputed in augmented coordinates.
  np.testing.assert_allclose(aug["feats_FxPx7"][..., :n, 4],
                             np.linalg.norm(want, axis=-1), atol=1e-3)


@pytest.mark.parametrize("order", ["authors", "ours"])
def test_geometric_draw_ranges(tiny_config, order):
  cfg = tiny_config.data.augment
  cfg.order = order
  for seed in range(20):
    d = augment.draw_geometric(np.random.default_rng(seed), cfg)
    r = d.matrix_4x4[:3, :3]
    scale = np.cbrt(abs(np.linalg.det(r)))
    assert cfg.scale[0] <= scale <= cfg.scale[1]
    # authors: xyz' = R F s (xyz + t), so the shift is drawn before the linear part
    shift = np.linalg.solve(r, d.matrix_4x4[:3, 3]) if order == "authors" else d.matrix_4x4[:3, 3]
    assert (np.abs(shift) <= np.array(cfg.shift) + 1e-9).all()
    np.testing.assert_allclose(r.T @ r, scale ** 2 * np.eye(3), atol=1e-9)
    assert d.order == order


def test_object_bank_and_speed_labels(ds):
  bank = ds.object_bank
  assert bank is ds.object_bank  # cached
  assert len(bank) > 0 and {o.static_id for o in bank.objects} == {10}  # car 10 and 252 -> 10
  assert augment.speed_label(1.0) == 2 and augment.speed_label(0.29) == 1
  assert augment.speed_label(0.5) == 0


def test_paste_shift_and_occlusion(tiny_config):
  sensor = tiny_config.sensor
  # Background: a wall at x = 20 m behind the object, and a point in front at x = 3 m.
  yz = np.stack(np.meshgrid(np.linspace(-2, 2, 60), np.linspace(-1.5, 0.5, 30)), -1).reshape(-1, 2)
  wall = np.c_[np.full(len(yz), 20.0), yz]
  bg = np.r_[wall, [[3.0, 0.0, -0.5]]]
  n_bg = bg.shape[0]
  obj_xyz = np.c_[np.full(200, 10.0), np.random.default_rng(0).uniform(-0.5, 0.5, (200, 2))]
  obj = augment.PastedObject(obj_xyz, np.ones(200, np.float32), np.array([4.0, 0.0]), 2, 2)
  xyz, rem, mos, mov, ind = augment.paste_into_frame(
      bg, np.zeros(n_bg, np.float32), np.ones(n_bg, np.int32), np.ones(n_bg, np.int32), [obj],
      np.eye(4), 2, 0.1, sensor)
  pasted = mos == 2
  # In the frame 2 before the reference the object sits at -v * 2 * dt.
  np.testing.assert_allclose(xyz[pasted, 0].mean(), 10.0 - 0.8, atol=1e-6)
  # Wall points behind the object are gone, others kept; the near point stays.
  wall_left = xyz[~pasted & (xyz[:, 0] > 19)]
  behind = (np.abs(wall[:, 1]) < 0.8) & (np.abs(wall[:, 2]) < 0.8)
  assert len(wall_left) < len(wall) - behind.sum() // 2 and len(wall_left) > 0
  assert np.any(np.all(np.isclose(xyz, [3.0, 0.0, -0.5]), axis=1))
  assert (mov[pasted] == 2).all() and pasted.sum() > 150 and (ind[pasted] == -1).all()


def test_copy_paste_in_train_sample(tiny_root, tiny_config):
  tiny_config.data.augment.copy_paste_max = 6
  tiny_config.data.augment.jitter_std = 0.0
  ds = SemanticKittiSequences(tiny_root, ["00"], tiny_config)
  seq, last = ds._runs[2]
  positions = [last - 1, last]
  objs = augment.plan_copy_paste(ds.object_bank, ds._frame(seq, last).xyz_Nx3,
                                 ds._frame(seq, last).sem_N, 6, ds.grid, 0.3,
                                 np.random.default_rng(0))
  assert len(objs) >= 1
  run = ds._build_run(seq, positions, np.random.default_rng(0), None, objs)
  base = ds._build_run(seq, positions, np.random.default_rng(0), None, [])
  assert not np.array_equal(run["feats_FxPx7"], base["feats_FxPx7"])
  # pasted objects are movable vehicles: more movable points are sampled with them than without
  assert (run["movable_P"] == 2).sum() > (base["movable_P"] == 2).sum()
  s = ds.train_sample(2, np.random.default_rng(5))
  assert s["feats_TxFxPx7"].shape[0] == 2


def test_loader_deterministic_resume(ds, tiny_config):
  full = loader.TrainLoader(ds, batch_size=2, seed=7, num_workers=2, prefetch=2)
  assert full.steps_per_epoch == ds.num_train_samples // 2
  batches = [next(full) for _ in range(8)]  # crosses an epoch boundary (6 steps per epoch)
  full.close()
  b = batches[0]
  T, F, P = tiny_config.data.run_length, 3, tiny_config.data.points_per_frame
  assert b["feats_BxTxFxPx7"].shape == (2, T, F, P, 7) and b["feats_BxTxFxPx7"].dtype == np.float32
  assert b["valid_BxTxFxP"].dtype == bool and b["mos_BxTxP"].shape == (2, T, P)
  assert b["mos_BxTxP"].dtype == np.int32 and b["movable_BxTxP"].dtype == np.int32
  assert full.wait_seconds >= 0.0
  with loader.TrainLoader(ds, batch_size=2, seed=7, start_step=5, num_workers=1) as resumed:
    for k in (5, 6, 7):
      r = next(resumed)
      for key in b:
        np.testing.assert_array_equal(r[key], batches[k][key])
  other = loader.TrainLoader(ds, batch_size=2, seed=8, num_workers=1)
  assert not np.array_equal(next(other)["feats_BxTxFxPx7"], b["feats_BxTxFxPx7"])
  other.close()
  e0 = [i for i, _ in full.batch_plan(0)] + [i for s in range(1, 6) for i, _ in full.batch_plan(s)]
  assert sorted(e0) == list(range(12))  # an epoch is a permutation


def test_prefetch_order_poll_errors_and_close():
  import threading
  gate = threading.Event()

  def gen():
    yield 0
    gate.wait(5)
    yield 1
    raise KeyError("bad scan")

  ahead = loader.Prefetch(gen(), depth=2)
  assert ahead.get() == 0
  assert ahead.get(block=False) is loader.EMPTY   # 1 is not there yet: polling does not wait
  gate.set()
  assert ahead.get() == 1
  with pytest.raises(KeyError, match="bad scan"):
    ahead.get()
  ahead.close()
  long = loader.Prefetch(iter(range(100)), depth=2)
  assert long.get() == 0
  long.close()                                      # stopping early shuts the thread down
  assert not long._thread.is_alive()
  assert [loader.Prefetch(iter([7])).get() for _ in range(1)] == [7]


def test_loader_process_backend_matches_threads(ds):
  with loader.TrainLoader(ds, batch_size=2, seed=3, start_step=1, num_workers=1,
                          backend="process") as ld:
    got = next(ld)
  sync = loader.TrainLoader(ds, batch_size=2, seed=3, num_workers=1)
  want = sync.make_batch(1)
  sync.close()
  for key in want:
    np.testing.assert_array_equal(got[key], want[key])


def test_sequence_start_future_mirrors_the_run(tiny_root, tiny_config):
  """`data.sequence_start='future'` (the authors' data_StreamMOS.py): runs also end on the first
  frames, and there each window's "past" is the frames after it, stacked so that a newest-first
  run starts at the run's own frame; 'repeat' (ours) keeps runs from frame T - 1 on."""
  T, N = tiny_config.data.run_length, tiny_config.data.num_past_frames
  need = T - 1 + N
  cfg = tiny_config.copy_and_resolve_references()
  cfg.data.sequence_start = "future"
  fut = SemanticKittiSequences(tiny_root, ["00", "01", "02"], cfg)
  rep = SemanticKittiSequences(tiny_root, ["00", "01", "02"], tiny_config)
  lengths = {s: len(fut._seqs[s].indices) for s in fut.sequences}
  assert all(n > need for n in lengths.values())
  assert fut.num_train_samples == sum(lengths.values())
  assert rep.num_train_samples == sum(n - T + 1 for n in lengths.values())
  assert ("00", 0) in fut._runs and ("00", 0) not in rep._runs
  for last in range(need):
    positions, mirrored = fut.run_positions("00", last)
    assert mirrored and positions == [last + k for k in range(T - 1, -1, -1)]
    assert positions[-1] == last         # the window a newest-first run feeds first
    assert [fut._history("00", positions[-1], n, True) for n in range(N + 1)] == \
        list(range(last, last + N + 1))
  assert fut.run_positions("00", need) == ([need - k for k in range(T - 1, -1, -1)], False)
  assert rep.run_positions("00", 1) == ([max(1 - k, 0) for k in range(T - 1, -1, -1)], False)
  # The scans a mirrored run reads: its frame and the T - 1 + N after it.
  read = []
  orig = fut._frame
  fut._frame = lambda seq, idx: read.append(idx) or orig(seq, idx)
  fut.train_sample(fut._runs.index(("00", 0)), np.random.default_rng(0))
  assert sorted(set(read)) == list(range(0, need + 1))
  bad = tiny_config.copy_and_resolve_references()
  bad.data.sequence_start = "past"
  from streammos_jax.config import validate
  with pytest.raises(ValueError, match="data.sequence_start='past': expected one of 'future', 'repeat'"):
    validate(bad, "config")


def test_frame_step_spaces_window_frames(tiny_root, tiny_config):
  """`data.frame_step` 2: a window of frame t holds t, t-2, t-4 (train and eval), the earliest
  repeated at a start; the moving car shifts twice as far between two of its frames."""
  cfg = tiny_config.copy_and_resolve_references()
  cfg.data.frame_step = 2
  two = SemanticKittiSequences(tiny_root, ["00"], cfg)
  N = cfg.data.num_past_frames
  assert [two._history("00", 4, n, False) for n in range(N + 1)] == [4 - 2 * n for n in range(N + 1)]
  assert [two._history("00", 1, n, False) for n in range(N + 1)] == [1] + [0] * N
  w1 = SemanticKittiSequences(tiny_root, ["00"], tiny_config).window("00", 4, "eval")
  w2 = two.window("00", 4, "eval")
  car = slice(N_STATIC + 40, N_STATIC + 80)
  shift = lambda w: np.linalg.norm((w["feats_FxPx7"][0, car, :3] - w["feats_FxPx7"][1, car, :3]).mean(0))
  assert shift(w2) == pytest.approx(2 * shift(w1), rel=0.05)
  np.testing.assert_array_equal(w2["feats_FxPx7"][0], w1["feats_FxPx7"][0])
