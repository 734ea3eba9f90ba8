"""The simulator's "memory" mover profile (small_memory preset) and its statistics
(memory.stats): the default profile's output is unchanged, the memory profile has more slow,
stop-and-go and reappearing movers, the statistics give known answers on a hand-built sequence,
ensure_generated writes a missing synthetic_memory root, and the CLI names a missing root."""
from __future__ import annotations

import hashlib
import os

import numpy as np
import pytest

from configs import small
from streammos_jax.data import kitti_io
from streammos_jax.synthetic import simulate, world
from streammos_jax.synthetic.memory import movers as memory_movers
from streammos_jax.synthetic.memory import stats as memory_stats

# sha256 of small's sequence 05, 5 frames, seed 0, computed from the code before the memory
# profile existed: the default profile must keep writing exactly these bytes.
SMALL_05_SHA256 = {
    "calib.txt": "94ae1d528e959f67b0835a48f411abb7607eccee93c23a6e4e1d06923192cb9f",
    "poses.txt": "57ee3d2d97cf2bad84a880856ff4c2daefcfb80ccbf9c9f1270a4b9f0f706621",
    "times.txt": "68630956d07e51e157a0231854060a215a09550b61a37609632069bfb9aa2738",
    "labels/000000.label": "b4882099f638965edb40928be338925091d0fda2a24b4f76dacb891917c7d5c6",
    "labels/000001.label": "0d8ae82f8b8d2c97a397a87c273eb7c90d0ce4b275efcee650bbfbc25bd50651",
    "labels/000002.label": "390c84d194d1821e7662c581f8d03596f231b378a4a723ce22931e7bb6055e99",
    "labels/000003.label": "96f10a99e4fa3a98324dad5f247e4e06e83e6254688c268d83065f30808190cf",
    "labels/000004.label": "daac4145337e60604f6be990b1c964b7b76378c8cfca09daed1dc08ca21722cb",
    "velodyne/000000.bin": "b7bb897eab5dac72d7ed73c79999054eb1102dad89657d50322d4a2cd75c259b",
    "velodyne/000001.bin": "31f0ce6ca103e0bb289938b4f4ae7966bbf13623c7497a67c52edba55a78afd7",
    "velodyne/000002.bin": "b9e6bee01f8ba80721ac6d0ae3e8f9c4714627dae306aa8dc7be741411c566e5",
    "velodyne/000003.bin": "a16ca605465c673762113aed7e141a9feb03ac54082548e7c02b1f685ee8dc9b",
    "velodyne/000004.bin": "131577b843847eb39ac20cd18f8a3df59b9d15df1869a154956a8f31f8bfaf0d",
}
FRAMES = 40


def _hashes(seq_dir: str) -> dict[str, str]:
  out = {}
  for sub, _, files in os.walk(seq_dir):
    for f in files:
      p = os.path.join(sub, f)
      out[os.path.relpath(p, seq_dir)] = hashlib.sha256(open(p, "rb").read()).hexdigest()
  return out


@pytest.fixture(scope="module")
def roots(tmp_path_factory) -> dict[str, str]:
  """small and small_memory, sequence 04, FRAMES frames each."""
  base = tmp_path_factory.mktemp("memory")
  out = {}
  for preset in ("small", "small_memory"):
    out[preset] = str(base / preset)
    simulate.generate(out[preset], preset, seed=0, frames=FRAMES, sequences=["04"], workers=1)
  return out


def test_default_profile_writes_the_same_bytes(tmp_path):
  simulate.generate(str(tmp_path), "small", seed=0, frames=5, sequences=["05"], workers=1)
  assert _hashes(str(tmp_path / "sequences" / "05")) == SMALL_05_SHA256


def test_memory_profile_differs_and_is_prefix_stable(tmp_path, roots):
  simulate.generate(str(tmp_path), "small_memory", seed=0, frames=5, sequences=["05"], workers=1)
  got = _hashes(str(tmp_path / "sequences" / "05"))
  assert got.keys() == SMALL_05_SHA256.keys()
  assert got["calib.txt"] == SMALL_05_SHA256["calib.txt"]
  assert all(got[k] != v for k, v in SMALL_05_SHA256.items() if k.startswith("labels/"))
  # A shorter sequence is a prefix of a longer one (traffic and walkers are causal).
  simulate.generate(str(tmp_path / "short"), "small_memory", seed=0, frames=3, sequences=["04"],
                    workers=1)
  short = _hashes(str(tmp_path / "short" / "sequences" / "04"))
  long = _hashes(os.path.join(roots["small_memory"], "sequences", "04"))
  for k in ("labels/000002.label", "velodyne/000002.bin"):
    assert short[k] == long[k]
  with pytest.raises(ValueError, match="movers profile"):
    world.build_world(np.random.default_rng(0), 5, movers="nope")


def test_memory_world_has_more_slow_and_stop_and_go_agents():
  """Ground truth of the same seed: more moving agents under 2.5 m/s and more
  moving -> static -> moving transitions, default traffic kept in the ego's lane."""
  out = {}
  for movers in memory_movers.PROFILES:
    w = world.build_world(np.random.default_rng([0, 4, 0]), 100, movers=movers)
    sp = w.agents.speed
    moving = sp >= world.MOVING_SPEED
    out[movers] = (int((moving & (sp < 2.5)).sum()),
                   int(memory_stats.stop_and_go(moving).sum()), w.ego_speed)
  assert out["memory"][0] > 2 * out["default"][0]
  assert out["memory"][1] > 3 * out["default"][1]
  np.testing.assert_allclose(out["memory"][2], out["default"][2])


def test_memory_root_has_more_slow_and_reappearing_movers(roots):
  stats = {p: memory_stats.root_stats(r)[0]["val"] for p, r in roots.items()}
  d, m = stats["small"], stats["small_memory"]
  assert d["method"] == m["method"] == "truth"
  share = lambda a, k, n: a[k] / a[n]
  assert share(m, "slow_pts", "mov_pts_t2") > 1.5 * share(d, "slow_pts", "mov_pts_t2")
  assert share(m, "reappear", "reappear_if") > 0.02 > 5 * share(d, "reappear", "reappear_if")
  assert 0.03 < m["moving"] / m["points"] < 0.2


def test_ped_speed_ramps_and_holds():
  hold = memory_movers.hold_array([[(1.0, 2.0)], (np.inf, np.inf)])
  assert hold.shape == (2, 1, 2)
  tt = np.array([0.0, 0.75, 1.5, 2.5, 3.5])
  v = memory_movers.ped_speed(tt, np.array([1.0, 0.8]), hold, np.array([[1.0, 0.5], [1.0, 1.0]]))
  np.testing.assert_allclose(v[:, 0], [1.0, 0.5, 0.0, 0.5, 1.0])
  np.testing.assert_allclose(v[:, 1], 0.8)


def _tiny_root(root: str) -> None:
  """14 frames, identity poses, no synthetic.json: a slow person (inst 1, 12 points, 0.08 m per
  frame) moving in 0-4, 7, 10-13, static in 5-6, unseen in 8-9; a fast car (inst 2, 20 points,
  1 m per frame) moving throughout; 50 road points."""
  seq = os.path.join(root, "sequences", "00")
  rng = np.random.default_rng(0)
  for t in range(14):
    parts = [(np.c_[rng.uniform(-5, 5, 50), rng.uniform(-5, 5, 50), np.zeros(50)], 40, 0)]
    if t not in (8, 9):
      off = rng.normal(0, 0.1, (12, 3))
      off -= off.mean(axis=0)
      parts.append((np.array([10 + 0.08 * t, 0.0, 0.0]) + off, 30 if t in (5, 6) else 254, 1))
    off = rng.normal(0, 0.3, (20, 3))
    off -= off.mean(axis=0)
    parts.append((np.array([30.0 + t, 5.0, 0.0]) + off, 252, 2))
    xyz = np.concatenate([p for p, _, _ in parts])
    lab = np.concatenate([np.full(len(p), s | (i << 16), np.uint32) for p, s, i in parts])
    kitti_io.write_scan(kitti_io.scan_path(seq, t),
                        np.c_[xyz, np.zeros(len(xyz))].astype(np.float32))
    kitti_io.write_labels(kitti_io.label_path(seq, t), lab)
  kitti_io.write_poses(os.path.join(seq, "poses.txt"), np.tile(np.eye(4), (14, 1, 1)))
  kitti_io.write_calib(os.path.join(seq, "calib.txt"), np.eye(4))


def test_stats_known_answer_on_a_hand_built_sequence(tmp_path):
  _tiny_root(str(tmp_path))
  stats, _ = memory_stats.root_stats(str(tmp_path))
  a = stats["all"]
  assert a["method"] == "points" and a["frames"] == 14
  assert a["points"] == 14 * 70 + 12 * 12 and a["moving"] == 10 * 12 + 14 * 20
  # t >= 2, moving and seen at t and t-2: person 2, 3, 4, 7, 12, 13; car 2..13.
  assert (a["mov_if"], a["slow_if"]) == (18, 6)
  assert (a["mov_pts_t2"], a["slow_pts"], a["very_slow_pts"]) == (312, 72, 72)
  assert (a["movers"], a["transitions"]) == (2, 1)
  # t >= 3 with >= 10 moving points: person 3, 4, 7, 10-13; car 3..13; the person at 10 is back.
  assert (a["reappear_if"], a["reappear"]) == (18, 1)


def test_cli_table_and_missing_root(tmp_path, capsys):
  _tiny_root(str(tmp_path / "tiny"))
  assert memory_stats.main(["--root", str(tmp_path / "tiny")]) == 0
  out = capsys.readouterr().out
  assert "| root | split |" in out and "| all |" in out and "wall time" in out
  missing = str(tmp_path / "absent")
  assert memory_stats.main(["--root", str(tmp_path / "tiny"), "--root", missing]) == 2
  err = capsys.readouterr().err.strip()
  assert len(err.splitlines()) == 1 and missing in err


def test_ensure_generated_writes_a_missing_synthetic_memory_root(tmp_path, monkeypatch):
  calls = []
  monkeypatch.setattr(simulate, "generate", lambda root, preset, seed: calls.append((root, preset)))
  c = small.get_config()
  with c.unlocked():
    c.data.root = str(tmp_path / "data" / "synthetic_memory")
    c.data.synthetic_preset = "small_memory"
  simulate.ensure_generated(c)
  assert calls == [(c.data.root, "small_memory")]
  with c.unlocked():
    c.data.synthetic_preset = "small"      # the default world into the memory preset's folder: refused
  with pytest.raises(kitti_io.DataError, match="synthetic_memory: this folder holds the simulator's 'small_memory'"):
    simulate.ensure_generated(c)
  assert len(calls) == 1
  with c.unlocked():
    c.data.root = str(tmp_path / "semantickitti")
  with pytest.raises(kitti_io.DataError, match="semantickitti: no sequences/"):
    simulate.ensure_generated(c)
  assert simulate.DATASETS["small_memory"].sequences == simulate.DATASETS["small"].sequences
  assert simulate.DATASETS["small_memory"].sensor == "small"
