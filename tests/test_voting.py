"""Known-answer tests for long-term memory, voxel voting and instance voting (SPEC 7)."""
import numpy as np
import pytest

from streammos_jax.voting import long_term as voting

VS = (0.2, 0.2, 0.2)
LO, HI = (-10.0, -10.0, -4.0), (10.0, 10.0, 2.0)


def _pts(center, n, rng, spread=0.02):
  return (np.asarray(center, np.float32) + rng.uniform(-spread, spread, size=(n, 3))).astype(np.float32)


def _pose(yaw, t):
  c, s = np.cos(yaw), np.sin(yaw)
  p = np.eye(4)
  p[:3, :3] = [[c, -s, 0], [s, c, 0], [0, 0, 1]]
  p[:3, 3] = t
  return p


def test_voxel_history_outvotes_current():
  rng = np.random.default_rng(0)
  a = _pts((1.1, 1.1, 0.1), 2, rng)    # voxel A: 2 current static
  b = _pts((3.1, 3.1, 0.1), 3, rng)    # voxel B: 3 current moving
  cur = np.concatenate([a, b])
  lab = np.array([1, 1, 2, 2, 2], np.int32)
  mem_xyz = [_pts((1.1, 1.1, 0.1), 2, rng), _pts((1.1, 1.1, 0.1), 1, rng)]   # 3 moving votes for A
  mem_lab = [np.array([2, 2]), np.array([2])]
  out = voting.voxel_vote(cur, lab, mem_xyz, mem_lab, VS, LO, HI)
  np.testing.assert_array_equal(out, [2, 2, 2, 2, 2])
  assert out.dtype == lab.dtype
  # Memory static votes in voxel B: 3 moving vs 4 static -> static.
  out = voting.voxel_vote(cur, lab, [_pts((3.1, 3.1, 0.1), 4, rng)], [np.ones(4, np.int32)], VS, LO, HI)
  np.testing.assert_array_equal(out, [1, 1, 1, 1, 1])


def test_voxel_ties_go_to_static_and_zero_does_not_vote():
  rng = np.random.default_rng(1)
  cur = _pts((0.1, 0.1, 0.1), 4, rng)
  lab = np.array([2, 2, 1, 0], np.int32)          # 2 moving, 1 static, 1 unknown (no vote)
  mem = [_pts((0.1, 0.1, 0.1), 3, rng)]
  out = voting.voxel_vote(cur, lab, mem, [np.array([1, 0, 0])], VS, LO, HI)  # 2 vs 2 -> static
  np.testing.assert_array_equal(out, [1, 1, 1, 1])
  out = voting.voxel_vote(cur, lab, mem, [np.array([0, 0, 0])], VS, LO, HI)  # 2 vs 1 -> moving
  np.testing.assert_array_equal(out, [2, 2, 2, 2])


def test_voxel_outside_crop_and_unvoted_keep_labels():
  cur = np.array([[20.0, 0, 0], [20.0, 0, 0], [0.5, 0.5, 0.5], [0.55, 0.55, 0.55]], np.float32)
  lab = np.array([2, 1, 0, 0], np.int32)
  mem = [np.array([[20.0, 0, 0]] * 5, np.float32)]   # outside the crop: no vote
  out = voting.voxel_vote(cur, lab, mem, [np.full(5, 1)], VS, LO, HI)
  np.testing.assert_array_equal(out, lab)
  # Memory points in voxels without current points change nothing; no memory is fine too.
  out = voting.voxel_vote(cur, lab, [np.array([[5.0, 5, 0]], np.float32)], [np.array([2])], VS, LO, HI)
  np.testing.assert_array_equal(out, lab)
  np.testing.assert_array_equal(voting.voxel_vote(cur, lab, [], [], VS, LO, HI), lab)


@pytest.mark.parametrize("dense", [True, False])
def test_voxel_vote_matches_loop_reference(dense, monkeypatch):
  if not dense:  # the sparse (searchsorted) path used for very fine grids
    monkeypatch.setattr(voting, "_DENSE_LIMIT", 0)
  rng = np.random.default_rng(3)
  cur = rng.uniform(-1, 1, size=(400, 3)).astype(np.float32)
  lab = rng.integers(0, 3, size=400)
  mem = [rng.uniform(-1, 1, size=(300, 3)).astype(np.float32) for _ in range(3)]
  mlab = [rng.integers(0, 3, size=300) for _ in range(3)]
  out = voting.voxel_vote(cur, lab, mem, mlab, VS, LO, HI)
  key = lambda p: tuple(np.floor((p.astype(np.float64) - np.array(LO)) / np.array(VS)).astype(int))
  votes = {}
  for p, l in zip(np.concatenate([cur] + mem), np.concatenate([lab] + mlab)):
    if l:
      votes.setdefault(key(p), [0, 0, 0])[l] += 1
  for p, l, o in zip(cur, lab, out):
    v = votes.get(key(p))
    expect = l if v is None else (2 if v[2] > v[1] else 1)
    assert o == expect


def _car(center, rng, n=40, size=(1.0, 0.6, 0.5)):
  return (np.asarray(center) + rng.uniform(0, 1, size=(n, 3)) * np.asarray(size)).astype(np.float32)


def test_instance_turned_moving_by_history():
  rng = np.random.default_rng(0)
  car = _car((2.0, 0.0, 0.0), rng)                          # 40 points, dense cluster
  ground = np.column_stack([rng.uniform(1.5, 3.5, 30), rng.uniform(-0.5, 1, 30), np.zeros(30)]).astype(np.float32)
  cur = np.concatenate([car, ground])
  lab = np.array([2] * 10 + [1] * 30 + [1] * 30, np.int32)  # cluster mostly static now
  movable = np.array([2] * 40 + [1] * 30)
  mem = [_car((2.0, 0.0, 0.0), rng, n=40)]                  # history: moving inside the box
  out = voting.instance_vote(cur, lab, movable, mem, [np.full(40, 2)])
  # Box votes: current 10 moving + 30 static (car; ground lies below the raised bottom) plus
  # memory points above the raised bottom, all moving: 2 x moving > static.
  np.testing.assert_array_equal(out[:40], 2)
  np.testing.assert_array_equal(out[40:], 1)
  # Without history: only the current car points above the raised bottom vote, 1 in 4 moving
  # (ground points lie below the raised bottom) -> static.
  out = voting.instance_vote(cur, lab, movable, [], [])
  np.testing.assert_array_equal(out[:40], 1)


def test_instance_two_to_one_rule_and_tie():
  rng = np.random.default_rng(1)
  car = _car((0.0, 0.0, -1.0), rng, n=60, size=(1.0, 1.0, 0.0))  # flat: z all equal
  car[:, 2] = np.where(np.arange(60) < 30, -1.0, 0.0)               # 30 at z=-1 (below raised bottom)
  car[30:, :2] = car[:30, :2]                                        # same footprint, 30 at z=0
  movable = np.full(60, 2)
  lab = np.zeros(60, np.int32)
  lab[30:40] = 2   # 10 moving votes in the box (z >= -0.8)
  lab[40:60] = 1   # 20 static votes
  out = voting.instance_vote(car, lab, movable, [], [], eps=1.5, min_samples=5)
  np.testing.assert_array_equal(out, 1)                              # 2 x 10 = 20, not > 20: static
  lab[40] = 2      # now 11 moving, 19 static: 22 > 19 -> moving
  out = voting.instance_vote(car, lab, movable, [], [], eps=1.5, min_samples=5)
  np.testing.assert_array_equal(out, 2)


def test_instance_small_cluster_left_alone():
  rng = np.random.default_rng(2)
  small = _car((0.0, 0.0, 0.0), rng, n=30)                   # exactly 30: not more than 30
  lab = np.full(30, 1, np.int32)
  mem = [_car((0.0, 0.0, 0.0), rng, n=200)]
  out = voting.instance_vote(small, lab, np.full(30, 2), mem, [np.full(200, 2)])
  np.testing.assert_array_equal(out, lab)
  # Non-movable points are never clustered.
  out = voting.instance_vote(small, lab, np.full(30, 1), mem, [np.full(200, 2)], min_cluster_points=5)
  np.testing.assert_array_equal(out, lab)


def test_memory_pose_transform_and_limit():
  rng = np.random.default_rng(0)
  world = rng.uniform(-5, 5, size=(20, 3))
  poses = [_pose(0.3 * k, (k * 1.0, 0.5 * k, 0.1 * k)) for k in range(5)]
  to_local = lambda pose, pw: (np.linalg.inv(pose) @ np.c_[pw, np.ones(len(pw))].T).T[:, :3]
  mem = voting.LongTermMemory(3)
  for k, pose in enumerate(poses):
    mem.push(to_local(pose, world), np.full(20, k), pose)
  assert len(mem) == 3
  xyz_list, lab_list = mem.get(poses[-1])
  assert [int(l[0]) for l in lab_list] == [2, 3, 4]          # the last 3, oldest first
  expect = to_local(poses[-1], world)
  for xyz in xyz_list:
    np.testing.assert_allclose(xyz, expect, atol=1e-4)
  mem.reset()
  assert len(mem) == 0 and mem.get(poses[0]) == ([], [])
  none = voting.LongTermMemory(0)
  none.push(world, np.ones(20), poses[0])
  assert len(none) == 0
