"""Shared data fixtures: tiny synthetic SemanticKITTI sequences written with kitti_io."""
from __future__ import annotations

import os

import numpy as np
import pytest

from streammos_jax.data import kitti_io

REPO_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
# The real data and references beside the checkout (config/paths.py); a user sets it themselves.
os.environ.setdefault("STREAMMOS_SHARED", os.path.join(os.path.dirname(REPO_ROOT), "shared"))
SHARED = os.environ["STREAMMOS_SHARED"]


def pytest_configure(config):
  """One persistent XLA compilation cache for the session (and its subprocesses): the tests train
  the same tiny network several times, and compiling it once is what keeps the suite short."""
  import tempfile
  # Two CPU devices for the whole session (before JAX starts its backend): training runs data
  # parallel over both, and the data-parallel test compares that with one device.
  flags = os.environ.get("XLA_FLAGS", "")
  if "xla_force_host_platform_device_count" not in flags:
    os.environ["XLA_FLAGS"] = (flags + " --xla_force_host_platform_device_count=2").strip()
  import jax
  cache = os.environ.get("STREAMMOS_TEST_JAX_CACHE") or tempfile.mkdtemp(prefix="streammos-jax-cache-")
  os.environ["STREAMMOS_TEST_JAX_CACHE"] = cache     # pytest-xdist's workers start later and share it
  os.environ["JAX_COMPILATION_CACHE_DIR"] = cache
  os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"] = "0"
  os.environ["JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES"] = "0"
  jax.config.update("jax_compilation_cache_dir", cache)
  jax.config.update("jax_persistent_cache_min_compile_time_secs", 0)
  jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)

# With pytest-xdist (the README's `-n 2 --dist loadgroup`) every file runs on one worker, so its
# module fixtures are built once; the files that hold a paper-size network (several GB each) share
# one worker, so that two of them never run at once on this 24 GB machine.
PAPER_SIZE_FILES = ("test_authors_parity.py", "test_authors_training_parity.py", "test_real_training.py",
                    "test_real_table.py", "test_convert_torch.py")
# In the fast tier (`-m "not slow"`) the files that read the tiny trained checkpoints (the session
# fixtures stage1_workdir and two_stage_workdir below) share a worker too, so that the tiny
# training runs once, not on both workers (about 90 s); in the full suite their own heavy tests
# spread better file by file (the full suite took 16:07 grouped so, on a clean clone).
TINY_CHECKPOINT_FILES = ("test_evaluate.py", "test_pipeline.py", "test_segmenter.py", "test_bags.py",
                         "test_memory_research.py", "test_training.py", "test_real_table.py")


def pytest_collection_modifyitems(config, items):
  fast_tier = "not slow" in (config.getoption("markexpr") or "")
  for item in items:
    name = os.path.basename(str(item.fspath))
    group = ("tiny_checkpoint" if fast_tier and name in TINY_CHECKPOINT_FILES else
             "paper_size" if name in PAPER_SIZE_FILES else name)
    item.add_marker(pytest.mark.xdist_group(group))


# A realistic, non-identity LiDAR-to-camera transform (KITTI-like axes swap + offset).
TR_4x4 = np.array([[0.0, -1.0, 0.0, -0.01],
                   [0.0, 0.0, -1.0, -0.05],
                   [1.0, 0.0, 0.0, -0.29],
                   [0.0, 0.0, 0.0, 1.0]])
N_STATIC = 300
CAR_SPEED = 5.0  # m/s along world x
DT = 0.1


def lidar_pose(t: int) -> np.ndarray:
  """Ego pose of frame t in the world (LiDAR frame)."""
  yaw = 0.05 * t
  c, s = np.cos(yaw), np.sin(yaw)
  p = np.eye(4)
  p[:3, :3] = [[c, -s, 0], [s, c, 0], [0, 0, 1]]
  p[:3, 3] = [1.0 * t, 0.2 * t, 0.0]
  return p


def _box(rng, center, size, n):
  return center + (rng.random((n, 3)) - 0.5) * size


def write_sequence(seq_dir: str, num_frames: int, seed: int, labelled: int | None = None,
                   nan_points: int = 0) -> None:
  """World: ground + wall (static), a parked car (id 10, inst 2), a moving car (252, inst 1).

  Scan t holds the static points first (same order in every frame), then the cars.
  """
  rng = np.random.default_rng(seed)
  ground = np.c_[rng.uniform(-20, 20, (N_STATIC - 60, 2)), np.full(N_STATIC - 60, -1.7)]
  wall = _box(rng, np.array([8.0, 10.0, 0.0]), np.array([10.0, 0.2, 3.0]), 60)
  static_xyz = np.r_[ground, wall]
  static_lab = np.r_[np.full(N_STATIC - 60, 40), np.full(60, 50)].astype(np.uint32)
  parked = _box(rng, np.array([6.0, -4.0, -0.95]), np.array([4.0, 1.8, 1.5]), 40)
  car0 = _box(rng, np.array([-6.0, 3.0, -0.95]), np.array([4.0, 1.8, 1.5]), 40)
  lab = np.r_[static_lab, np.full(40, 10 | (2 << 16)), np.full(40, 252 | (1 << 16))]
  rem_all = rng.random(lab.size).astype(np.float32)
  poses_cam = []
  for t in range(num_frames):
    car = car0 + np.array([CAR_SPEED * DT * t, 0.0, 0.0])
    world = np.r_[static_xyz, parked, car]
    p = lidar_pose(t)
    local = (world - p[:3, 3]) @ p[:3, :3]
    pts = np.c_[local, rem_all].astype(np.float32)
    labels = lab.astype(np.uint32)
    if nan_points:
      pts = np.r_[pts, np.full((nan_points, 4), np.nan, np.float32)]
      labels = np.r_[labels, np.full(nan_points, 40, np.uint32)]
    kitti_io.write_scan(kitti_io.scan_path(seq_dir, t), pts)
    if labelled is None or t < labelled:
      kitti_io.write_labels(kitti_io.label_path(seq_dir, t), labels)
    poses_cam.append(p)
  cam = kitti_io.lidar_to_camera_poses(np.stack(poses_cam), TR_4x4)
  kitti_io.write_poses(os.path.join(seq_dir, "poses.txt"), cam)
  kitti_io.write_calib(os.path.join(seq_dir, "calib.txt"), TR_4x4)
  kitti_io.write_times(os.path.join(seq_dir, "times.txt"), np.arange(num_frames) * DT)


@pytest.fixture(scope="session")
def tiny_root(tmp_path_factory) -> str:
  """Root with sequences 00 (6 frames), 01 (5 frames), 02 (4 frames, labels for 0-1, NaNs)."""
  root = str(tmp_path_factory.mktemp("kitti"))
  write_sequence(os.path.join(root, "sequences", "00"), 6, seed=0)
  write_sequence(os.path.join(root, "sequences", "01"), 5, seed=1)
  write_sequence(os.path.join(root, "sequences", "02"), 4, seed=2, labelled=2, nan_points=7)
  return root


@pytest.fixture()
def tiny_config():
  """configs/tiny with a crop that holds the whole synthetic world."""
  from configs import tiny
  c = tiny.get_config()
  c.data.eval_points = 1024
  c.data.points_per_frame = 256
  return c


def sample_root() -> str | None:
  """The real SemanticKITTI sample (env STREAMMOS_SAMPLE or $STREAMMOS_SHARED/data/...), or None."""
  path = os.environ.get("STREAMMOS_SAMPLE") or os.path.join(
      os.environ["STREAMMOS_SHARED"], "data", "semantickitti-sample")
  return path if os.path.isdir(os.path.join(path, "sequences", "00")) else None


@pytest.fixture(scope="session")
def stage1_workdir(tiny_root, tmp_path_factory) -> str:
  """Two stage-1 steps of the tiny config on the tiny sequences, without interruption."""
  import sys
  sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
  from helpers import tiny_train_config
  from streammos_jax.training.train_loop import train
  workdir = str(tmp_path_factory.mktemp("stage1"))
  summary = train(tiny_train_config(tiny_root, 2), workdir, stage=1, progress=False)
  with open(os.path.join(workdir, "summary.json"), "w") as f:
    import json
    json.dump(summary, f)
  return workdir


@pytest.fixture(scope="session")
def two_stage_workdir(stage1_workdir, tiny_root, tmp_path_factory) -> str:
  """stage1_workdir copied, then two stage-2 steps on it."""
  import shutil
  from helpers import tiny_train_config
  from streammos_jax.training.train_loop import train
  workdir = str(tmp_path_factory.mktemp("two_stage") / "ckpt")
  shutil.copytree(stage1_workdir, workdir)
  train(tiny_train_config(tiny_root, 2), workdir, stage=2, progress=False)
  return workdir
