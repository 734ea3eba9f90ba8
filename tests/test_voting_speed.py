"""The fast voting gives exactly the labels of the frozen reference (tests/reference_voting.py).

Streams of frames through LongTermMemory -> voxel_vote -> instance_vote (on the voxel-voted and
on the raw labels), once with the reference and once with streammos_jax.voting.long_term, on the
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
from conftest import REPO_ROOT, SHARED, sample_root  # noqa: E402

from streammos_jax.data import kitti_io, label_maps  # noqa: E402
from helpers import fake_predictions  # noqa: E402
from streammos_jax.voting import long_term as voting  # noqa: E402
from streammos_jax.voting.dbscan import dbscan_labels  # noqa: E402

PAPER = dict(voxel_size=(100.0 / 512, 100.0 / 512, 0.2), crop_min=(-50.0, -50.0, -4.0), crop_max=(50.0, 50.0, 2.0))
SMALL = dict(voxel_size=(0.5, 0.5, 0.2), crop_min=(-32.0, -32.0, -4.0), crop_max=(32.0, 32.0, 2.0))
MINI = os.path.join(SHARED, "data", "semantickitti-mini")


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
  # The memory's read-only arrays and writable copies of them, boxes inside and reaching outside
  # the crop (once a shortcut of the NumPy version): same labels.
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


def test_voxel_hash_table_growth(monkeypatch):
  """Grids over _DENSE_LIMIT cells use a hash table; one too small for the frame's voxels is
  doubled until they fit (here from 16 cells), and shrinks back later: same labels throughout."""
  rng = np.random.default_rng(7)
  vs, lo, hi = (0.2, 0.2, 0.2), (-5.0, -5.0, -2.0), (5.0, 5.0, 2.0)
  cur = rng.uniform(-6, 6, size=(4000, 3)).astype(np.float32)
  lab = rng.integers(0, 3, size=4000).astype(np.int32)
  mem = [rng.uniform(-6, 6, size=(n, 3)).astype(np.float32) for n in (3000, 100)]
  mlab = [rng.integers(0, 3, size=len(m)) for m in mem]
  want = ref.voxel_vote(cur, lab, mem, mlab, vs, lo, hi)
  monkeypatch.setattr(voting, "_DENSE_LIMIT", 0)
  monkeypatch.setattr(voting, "_TABLE_MIN", 16)
  monkeypatch.setattr(voting._local, "hash_size", 16, raising=False)
  for _ in range(2):   # grows, then starts from the grown size
    np.testing.assert_array_equal(voting.voxel_vote(cur, lab, mem, mlab, vs, lo, hi), want)
  np.testing.assert_array_equal(voting.voxel_vote(cur[:50], lab[:50], mem, mlab, vs, lo, hi),
                                ref.voxel_vote(cur[:50], lab[:50], mem, mlab, vs, lo, hi))
  assert voting._local.hash_size < 1024                # shrunk for the small frame
  monkeypatch.undo()
  np.testing.assert_array_equal(voting.voxel_vote(cur, lab, mem, mlab, vs, lo, hi), want)  # dense again


def test_memory_buffers_reused_only_when_released():
  """get() reuses the float32 buffers of arrays nobody holds any more, never of held ones."""
  rng = np.random.default_rng(8)
  mem, mem_ref = voting.LongTermMemory(2), ref.LongTermMemory(2)
  for k in range(2):
    xyz = rng.uniform(-5, 5, size=(500 + 100 * k, 3))
    for m in (mem, mem_ref):
      m.push(xyz, np.full(len(xyz), 1), np.eye(4))
  poses = [np.eye(4), np.eye(4)]
  poses[1][:3, 3] = (1.0, -2.0, 0.5)
  held, _ = mem.get(poses[0])
  column = held[0][:, 1]                               # a derived view keeps its buffer too
  kept = [a.copy() for a in held]
  for pose in poses * 3:
    got, _ = mem.get(pose)
    for a, b in zip(got, mem_ref.get(pose)[0]):
      np.testing.assert_array_equal(a, b)
  for a, b in zip(held, kept):
    np.testing.assert_array_equal(a, b)                # untouched by the later get() calls
  del held
  np.testing.assert_array_equal(column, kept[0][:, 1])
  assert len(mem._pool) <= 4


def test_box_votes_match_brute_force():
  """Owner-grid box votes against a direct count: overlapping boxes, empty ones (bottom above
  the top), bounds equal to point coordinates, NaN and far-away points, labels 0 and 3."""
  from streammos_jax.voting.boxes import box_votes
  rng = np.random.default_rng(9)
  pts = rng.uniform(-20, 20, size=(20000, 3)).astype(np.float32)
  pts[:10] = np.nan
  pts[10:20] = 1e30
  lab = rng.integers(0, 4, size=len(pts))
  centre = rng.uniform(-15, 15, size=(40, 3))
  lo = centre - rng.uniform(0.1, 4, size=(40, 3))
  hi = centre + rng.uniform(0.1, 4, size=(40, 3))
  lo[:5] = pts[20:25].astype(np.float64)               # bounds on points: inclusive
  hi[:5] = lo[:5] + 2
  hi[5:10] = pts[25:30].astype(np.float64)
  lo[5:10] = hi[5:10] - 2
  lo[10:15, 2] = hi[10:15, 2] + 0.1                    # empty
  sets = [(pts[:7000], lab[:7000]), (np.asfortranarray(pts[7000:]), lab[7000:].astype(np.int16))]
  mv, st = box_votes(lo, hi, sets)
  inside = np.all((pts[:, None, :] >= lo[None]) & (pts[:, None, :] <= hi[None]), axis=2)
  np.testing.assert_array_equal(mv, (inside & (lab == 2)[:, None]).sum(axis=0))
  np.testing.assert_array_equal(st, (inside & (lab == 1)[:, None]).sum(axis=0))
  assert np.all(inside[np.arange(20, 30), np.arange(10)])  # each on its own bound
  assert mv[10:15].sum() + st[10:15].sum() == 0


def test_dbscan_matches_sklearn_more():
  """Our DBSCAN against scikit-learn: tall columns of cells, a line, all-equal points, large
  min_samples, coordinates far from the origin, points on cell borders, the int64-overflow
  fallback (tiny eps over a wide extent)."""
  rng = np.random.default_rng(11)
  cases = []
  for seed in range(4):
    r = np.random.default_rng(seed)
    pts = np.concatenate([c + r.normal(scale=s, size=(300, 3)) * [1, 1, 6] for c, s in
                          zip(r.uniform(-3, 3, size=(6, 3)), r.uniform(0.05, 0.4, size=6))])
    cases += [(pts.astype(np.float32), 0.3, 5), (pts.astype(np.float32), 0.25, 20)]
  line = np.zeros((200, 3), np.float32)
  line[:, 2] = np.arange(200, dtype=np.float32) * np.float32(0.1)   # spacing 0.1: a chain
  side = 0.3 / np.sqrt(3.0) * (1 - 1e-7)
  border = (np.arange(300).reshape(100, 3) % 7 * side).astype(np.float32)
  cases += [(line, 0.1, 3), (line, 0.09999, 2), (np.ones((100, 3), np.float32), 0.3, 50),
            ((rng.normal(size=(500, 3)) + 1e4).astype(np.float32), 0.4, 4), (border, 0.3, 3),
            (np.array([[0, 0, 0], [1e6, 1e6, 1e6], [0, 0, 1e-7]] * 30, np.float32), 1e-9, 3)]
  for pts, eps, ms in cases:
    np.testing.assert_array_equal(dbscan_labels(pts, eps, ms), DBSCAN(eps=eps, min_samples=ms).fit_predict(pts),
                                  err_msg=f"eps={eps} min_samples={ms} n={len(pts)}")


@pytest.mark.slow
def test_numba_kernels_cached(tmp_path):
  """The compiled kernels go to the on-disk cache (NUMBA_CACHE_DIR here): a second process loads
  them instead of compiling, with the same labels."""
  import json
  import subprocess
  script = (
    "import json, numpy as np\n"
    "from streammos_jax.voting import long_term as voting\n"
    "from streammos_jax.voting import kernels as K, kernels_dbscan as D\n"
    "rng = np.random.default_rng(0)\n"
    "xyz = rng.uniform(-3, 3, size=(400, 3)).astype(np.float32)\n"
    "lab = rng.integers(0, 3, size=400).astype(np.int32)\n"
    "mem = voting.LongTermMemory(2)\n"
    "mem.push(xyz, lab, np.eye(4)); mem.push(xyz + 0.1, lab, np.eye(4))\n"
    "mx, ml = mem.get(np.eye(4))\n"
    "v = voting.voxel_vote(xyz, lab, mx, ml, (0.2, 0.2, 0.2), (-2, -2, -2), (2, 2, 2))\n"
    "i = voting.instance_vote(xyz, v, np.full(400, 2), mx, ml, eps=0.6, min_samples=3)\n"
    "fns = [K.shift_to_f32, K.voxel_keys, K.current_slots, K.voter_keys, K.count_dense, D.dbscan, K.box_votes]\n"
    "print(json.dumps(dict(hits=sum(sum(f.stats.cache_hits.values()) for f in fns),\n"
    "                      misses=sum(sum(f.stats.cache_misses.values()) for f in fns),\n"
    "                      labels=np.concatenate([v, i]).tolist())))\n")
  env = dict(os.environ, NUMBA_CACHE_DIR=str(tmp_path / "numba"))
  runs = [json.loads(subprocess.run([sys.executable, "-c", script], env=env, cwd=REPO_ROOT, check=True,
                                    capture_output=True, text=True).stdout.splitlines()[-1]) for _ in range(2)]
  assert runs[0]["misses"] > 0 and runs[0]["hits"] == 0            # compiled, written to the cache
  assert runs[1]["misses"] == 0 and runs[1]["hits"] == runs[0]["misses"]   # loaded from it
  assert runs[0]["labels"] == runs[1]["labels"]
  assert any((tmp_path / "numba").rglob("*.nbi"))


def test_memory_transform_paths(monkeypatch):
  """Both memory transforms give the reference's bits: the compiled one (used when
  _fused_transform_ok finds it equal to BLAS on this machine) and the BLAS fallback."""
  rng = np.random.default_rng(12)
  poses = []
  for k in range(4):
    c, s = np.cos(0.4 * k + 0.1), np.sin(0.4 * k + 0.1)
    p = np.eye(4)
    p[:3, :3] = [[c, -s, 0.01 * k], [s, c, 0], [-0.01 * k, 0, 1]]
    p[:3, 3] = rng.normal(scale=30, size=3)
    poses.append(p)
  clouds = [rng.normal(scale=25, size=(3000, 3)).astype(np.float32) for _ in poses]
  mem_ref = ref.LongTermMemory(3)
  for xyz, p in zip(clouds, poses):
    mem_ref.push(xyz, np.ones(len(xyz), np.int32), p)
  want = mem_ref.get(poses[-1])[0]
  print("compiled memory transform in use:", voting._fused_transform_ok())
  for fused in (voting._fused_transform_ok(), False):
    monkeypatch.setattr(voting, "_fused_transform_ok", lambda: fused)
    mem = voting.LongTermMemory(3)
    for xyz, p in zip(clouds, poses):
      mem.push(xyz, np.ones(len(xyz), np.int32), p)
    for a, b in zip(mem.get(poses[-1])[0], want):
      np.testing.assert_array_equal(a, b)
