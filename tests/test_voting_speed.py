"""The fast voting gives exactly the labels of the frozen reference (tests/reference_voting.py).

Streams of frames through LongTermMemory -> voxel_vote -> instance_vote (on the voxel-voted and
on the raw labels), once with the reference and once with streammos_jax.evaluation.voting, on the
simulator's frames, on real scans when ../shared is present (read in place, skipped otherwise),
and on hand-made edge cases; plus our DBSCAN against scikit-learn's.
"""
import os
import sys

import numpy as np
import pytest
from sklearn.cluster import DBSCAN

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import reference_voting as ref  # noqa: E402
from conftest import REPO_ROOT, sample_root  # noqa: E402

from streammos_jax.data import kitti_io, label_maps  # noqa: E402
from streammos_jax.evaluation import voting  # noqa: E402
from streammos_jax.evaluation.dbscan import dbscan_labels  # noqa: E402

PAPER = dict(voxel_size=(100.0 / 512, 100.0 / 512, 0.2), crop_min=(-50.0, -50.0, -4.0), crop_max=(50.0, 50.0, 2.0))
SMALL = dict(voxel_size=(0.5, 0.5, 0.2), crop_min=(-32.0, -32.0, -4.0), crop_max=(32.0, 32.0, 2.0))
MINI = os.path.join(REPO_ROOT, "..", "shared", "data", "semantickitti-mini")


def fake_predictions(xyz, truth, movable, crop, rng, blobs=0):
  """Network-like labels from the truth: 3 % flips, unknown points voted at random, 0 outside the
  crop (or 2 % dropped), and `blobs` random extra movable clusters."""
  lo, hi = np.float32(crop["crop_min"]), np.float32(crop["crop_max"])
  seen = np.all((xyz >= lo) & (xyz < hi), axis=1) & (rng.random(len(xyz)) > 0.02)
  raw, mov = truth.astype(np.int32), movable.astype(np.int32)
  raw[raw == 0] = rng.integers(1, 3, size=int((raw == 0).sum()))
  mov[mov == 0] = 1
  for lab in (raw, mov):
    flip = rng.random(len(xyz)) < 0.03
    lab[flip] = 3 - lab[flip]
  for _ in range(blobs):
    near = np.linalg.norm(xyz - xyz[rng.integers(len(xyz))], axis=1) < rng.uniform(0.5, 2.0)
    mov[near], raw[near] = 2, rng.integers(1, 3)
  raw[~seen], mov[~seen] = 0, 0
  return raw, mov


def assert_stream_identical(frames, crop, M=8, stores="raw"):
  """frames: (xyz, raw, movable, pose) tuples; both implementations see the same stream."""
  mem_new, mem_ref = voting.LongTermMemory(M), ref.LongTermMemory(M)
  n_changed = 0
  for t, (xyz, raw, mov, pose) in enumerate(frames):
    outs = []
    for lib, mem in ((ref, mem_ref), (voting, mem_new)):
      mx, ml = mem.get(pose)
      v = lib.voxel_vote(xyz, raw, mx, ml, crop["voxel_size"], crop["crop_min"], crop["crop_max"])
      vi = lib.instance_vote(xyz, v, mov, mx, ml)
      i = lib.instance_vote(xyz, raw, mov, mx, ml)
      outs.append((mx, ml, v, vi, i))
      seen = raw > 0
      mem.push(xyz[seen], (raw if stores == "raw" else vi)[seen], pose)
    (rx, rl, *r), (nx, nl, *n) = outs
    assert len(rx) == len(nx)
    for a, b in zip(rx, nx):
      np.testing.assert_array_equal(a, b)   # the memory transform, bit for bit
    for a, b in zip(rl, nl):
      np.testing.assert_array_equal(a, b)
    for name, a, b in zip(("V", "VI", "I"), r, n):
      assert a.dtype == b.dtype, name
      np.testing.assert_array_equal(a, b, err_msg=f"frame {t} {name}")
    n_changed += int((r[0] != raw).sum() + (r[1] != r[0]).sum())
  assert n_changed > 0  # the streams exercise the votes


def test_simulated_stream_identical(tmp_path):
  from streammos_jax.synthetic.simulate import generate
  generate(str(tmp_path), preset="small", seed=3, frames=5, sequences=["04"], workers=1)
  sd = kitti_io.sequence_dir(str(tmp_path), "04")
  poses = kitti_io.read_poses(sd)
  rng = np.random.default_rng(0)
  frames = []
  for t in range(5):
    xyz = kitti_io.read_scan(kitti_io.scan_path(sd, t))[:, :3]
    rl = kitti_io.read_labels(kitti_io.label_path(sd, t), len(xyz))
    raw, mov = fake_predictions(xyz, label_maps.mos_lut(rl), label_maps.movable_lut(rl), SMALL, rng, blobs=3)
    frames.append((xyz, raw, mov, poses[t]))
  assert_stream_identical(frames, SMALL, M=3)
  assert_stream_identical(frames, SMALL, M=2, stores="refined")


def _real_frames(root, seq, indices, rng):
  sd = kitti_io.sequence_dir(root, seq)
  poses = kitti_io.read_poses(sd)
  frames = []
  for t in indices:
    xyz = kitti_io.read_scan(kitti_io.scan_path(sd, t))[:, :3]
    lp = kitti_io.label_path(sd, t)
    rl = kitti_io.read_labels(lp, len(xyz)) if os.path.isfile(lp) else np.full(len(xyz), 40, np.uint32)
    raw, mov = fake_predictions(xyz, label_maps.mos_lut(rl), label_maps.movable_lut(rl), PAPER, rng)
    frames.append((xyz, raw, mov, poses[t]))
  return frames


@pytest.mark.skipif(sample_root() is None, reason="../shared/data/semantickitti-sample not found")
def test_real_sample_stream_identical():
  frames = _real_frames(sample_root(), "00", range(3), np.random.default_rng(1))
  assert_stream_identical(frames, PAPER)


@pytest.mark.skipif(not os.path.isdir(os.path.join(MINI, "sequences", "07")),
                    reason="../shared/data/semantickitti-mini not found")
def test_real_mini_stream_identical():
  frames = _real_frames(MINI, "07", range(2), np.random.default_rng(2))  # many parked cars
  assert_stream_identical(frames, PAPER, stores="refined")


def _both(fn, *args, **kw):
  a = getattr(ref, fn)(*args, **kw)
  b = getattr(voting, fn)(*args, **kw)
  assert a.dtype == b.dtype
  np.testing.assert_array_equal(a, b)
  return b


def test_edge_cases_identical(monkeypatch):
  rng = np.random.default_rng(5)
  vs, lo, hi = (0.2, 0.2, 0.2), (-5.0, -5.0, -2.0), (5.0, 5.0, 2.0)
  cur = rng.uniform(-6, 6, size=(3000, 3)).astype(np.float32)   # some outside the crop
  cur[:5] = np.nan
  lab = rng.integers(0, 3, size=3000).astype(np.int16)          # label-0 points included
  mem = [rng.uniform(-6, 6, size=(n, 3)).astype(np.float32) for n in (0, 500, 2000)]
  mlab = [rng.integers(0, 4, size=len(m)) for m in mem]          # 3: not a vote
  _both("voxel_vote", cur, lab, mem, mlab, vs, lo, hi)
  _both("voxel_vote", cur, lab, [], [], vs, lo, hi)                   # empty memory
  _both("voxel_vote", cur[:0], lab[:0], mem, mlab, vs, lo, hi)        # empty frame
  _both("voxel_vote", cur + 100, lab, mem, mlab, vs, lo, hi)          # all outside the crop
  _both("voxel_vote", cur, lab.astype(np.float64), mem, [m.astype(np.float32) for m in mlab], vs, lo, hi)
  tie = np.zeros((4, 3), np.float32) + 0.05
  _both("voxel_vote", tie, np.array([1, 2, 0, 0]), [tie[:2]], [np.array([1, 2])], vs, lo, hi)
  monkeypatch.setattr(voting, "_DENSE_LIMIT", 0)                     # the searchsorted path
  _both("voxel_vote", cur, lab, mem, mlab, vs, lo, hi)
  monkeypatch.undo()
  # Instance voting: blobs of movable points, a memory, no movable points, too few, ties.
  centres = rng.uniform(-4, 4, size=(6, 3))
  blobs = np.concatenate([c + rng.normal(scale=0.3, size=(80, 3)) for c in centres]).astype(np.float32)
  xyz = np.concatenate([blobs, cur[5:]])
  lab = rng.integers(0, 3, size=len(xyz)).astype(np.int32)
  mov = np.where(np.arange(len(xyz)) < len(blobs), 2, rng.integers(0, 3, size=len(xyz)))
  mem = [xyz[::3] + np.float32(0.01), xyz[1::2]]
  mlab = [rng.integers(0, 3, size=len(m)) for m in mem]
  for kw in ({}, dict(eps=0.5, min_samples=3, min_cluster_points=10), dict(bottom_raise=0.0)):
    _both("instance_vote", xyz, lab, mov, mem, mlab, **kw)
    _both("instance_vote", xyz, lab, mov, [], [], **kw)
  _both("instance_vote", xyz, lab, np.ones_like(mov), mem, mlab)            # no movable point
  _both("instance_vote", xyz, lab, (np.arange(len(xyz)) < 30) * 2, mem, mlab)  # 30: too few
  # M = 0 keeps nothing; an empty memory hands back empty lists.
  for lib in (ref, voting):
    m = lib.LongTermMemory(0)
    m.push(xyz, lab, np.eye(4))
    assert len(m) == 0 and m.get(np.eye(4)) == ([], [])
  with pytest.raises(ValueError):
    voting.voxel_vote(cur, lab[:3000], mem, mlab[:1], vs, lo, hi)
  # voxel_vote leaves the memory's voxel columns for instance_vote on the same read-only arrays;
  # boxes that reach outside that crop, or other arrays, take the general path: same labels.
  memories = {lib: lib.LongTermMemory(3) for lib in (ref, voting)}
  for t in range(3):
    for lib, m in memories.items():
      m.push(xyz + np.float32(0.05 * t), np.roll(lab, t), np.eye(4))
  for crop in ((vs, lo, hi), (vs, (-2.0, -2.0, -2.0), (2.0, 2.0, 2.0))):
    got = {}
    for lib, m in memories.items():
      mx, ml = m.get(np.eye(4))
      v = lib.voxel_vote(xyz, lab, mx, ml, *crop)
      got[lib] = (v, lib.instance_vote(xyz, v, mov, mx, ml), lib.instance_vote(xyz, lab, mov, mx, ml))
      if lib is voting:
        assert all(not a.flags.writeable for a in mx + ml)
        other = [np.array(a) for a in mx]
        voting.voxel_vote(xyz, lab, other, ml, *crop)                 # remembers nothing
        got[lib] += (voting.instance_vote(xyz, v, mov, mx, ml),)
    for a, b in zip(got[ref] + (got[ref][1],), got[voting]):
      np.testing.assert_array_equal(a, b)


def test_count_labels_separate():
  """count_labels_N: the current frame's votes come from it, the output starts from labels_N."""
  rng = np.random.default_rng(0)
  car = (np.array([2.0, 0.0, 0.0]) + rng.uniform(0, 1, size=(40, 3)) * [1.0, 0.6, 0.5]).astype(np.float32)
  lab = np.full(40, 1, np.int32)                 # labels to refine: static
  raw = np.full(40, 2, np.int32)                 # labels that vote: moving
  mov = np.full(40, 2)
  np.testing.assert_array_equal(voting.instance_vote(car, lab, mov, [], []), 1)
  np.testing.assert_array_equal(voting.instance_vote(car, lab, mov, [], [], count_labels_N=lab), 1)
  np.testing.assert_array_equal(voting.instance_vote(car, lab, mov, [], [], count_labels_N=raw), 2)
  with pytest.raises(ValueError):
    voting.instance_vote(car, lab, mov, [], [], count_labels_N=raw[:5])


def test_dbscan_matches_sklearn():
  rng = np.random.default_rng(0)
  lattice = np.stack(np.meshgrid(np.arange(10), np.arange(10), np.arange(3)), -1).reshape(-1, 3)
  lattice = lattice.astype(np.float32)                         # distances exactly eps: ties
  cases = [(lattice, 1.0, 3), (lattice, 2.0, 7), (np.r_[lattice, lattice[:40]], np.sqrt(2.0), 5),
           (lattice[rng.random(len(lattice)) < 0.4], 1.5, 4)]
  blobs = np.concatenate([c + rng.normal(scale=s, size=(400, 3)) for c, s in
                          zip(rng.uniform(-5, 5, size=(8, 3)), rng.uniform(0.05, 0.6, size=8))])
  cases += [(blobs.astype(np.float32), 0.3, 5), (blobs.astype(np.float32), 0.5, 10),
            (rng.normal(size=(40, 3)).astype(np.float32), 0.5, 3)]     # small: scikit-learn itself
  for pts, eps, ms in cases:
    np.testing.assert_array_equal(dbscan_labels(pts, eps, ms), DBSCAN(eps=eps, min_samples=ms).fit_predict(pts))
