"""Records what the network computed before the CPU speed work (tests/test_speed_paths.py).

    cd <checkout of commit 2af36df> && python /path/to/tests/record_speed_golden.py OUT.npz

Run once, with the code from before the change (commit 2af36df: XLA:CPU's default libraries,
einsum bilinear gathers, per-frame first P2B), to write tests/data/speed_golden.npz. Two cases,
two streamed steps each (the second carries the first one's memory):
- `paper/`: configs/streammos_v.py with the authors' parity weights
  (../shared/reference/authors-parity/state_dict_stage1.npz, converted) on the two golden
  real-scan windows (20,000 points each, 19,500 real); motion logits of the real points and a
  crop of the memory (tokens 1536:2560).
- `small/`: configs/small.py with head 2, its seeded random init made non-degenerate (BN scale
  U(0.5, 1.5), bias / running mean N(0, 0.1^2), running variance U(0.5, 1.5)), on
  `random_window(cfg, 1, 8192, seed=k)`; motion and movable logits and the memory. The test
  remakes the variables with `small_variables` (same seeds); `small/fingerprint/...` (sum of
  absolute values and first entry per leaf) tells a changed initialiser from a changed network.
"""
from __future__ import annotations

import os
import sys

sys.path.insert(0, os.getcwd())

import jax  # noqa: E402
import numpy as np  # noqa: E402

REF = os.path.join(os.environ.get("STREAMMOS_SHARED") or os.path.join(os.getcwd(), "..", "shared"),
                   "reference", "authors-parity")


def _flat(tree, prefix: str) -> dict:
  return {prefix + "/".join(str(getattr(k, "key", k)) for k in path): np.asarray(v)
          for path, v in jax.tree_util.tree_flatten_with_path(tree)[0]}


def paper_window(cfg, golden, k: str) -> dict:
  """Our window of golden step `k` ('s0' / 's1'): 3 frames of 20,000 points, 19,500 real."""
  from streammos_jax.data.features import point_coords, point_features
  raw = golden[f"{k}/in/raw_points_xyzi"]
  feats = point_features(raw[:, :3], raw[:, 3], cfg.grid).reshape(3, -1, 7)
  coords = point_coords(raw[:, :3], cfg.grid, cfg.sensor).reshape(3, -1, 4)
  valid = np.zeros(feats.shape[:2], bool)
  valid[:, :19_500] = True
  return {"feats_BxFxPx7": feats[None], "valid_BxFxP": valid[None], "coords_BxFxPx4": coords[None]}


def paper(out: dict) -> None:
  from configs import streammos_v
  from streammos_jax.convert_torch import convert, load_state_dict
  from streammos_jax.model import streammos as model
  cfg = streammos_v.get_config()
  golden = np.load(os.path.join(REF, "golden_stage1.npz"))
  variables, _ = convert(load_state_dict(os.path.join(REF, "state_dict_stage1.npz")), cfg, stage=1)
  step = jax.jit(lambda v, m, w: model.stream_step(cfg, v["params"], v["batch_stats"], m, w, False))
  memory = model.initial_memory(variables["params"], cfg, 1)
  for k in ("s0", "s1"):
    o, memory, _ = step(variables, memory, paper_window(cfg, golden, k))
    out[f"paper/{k}/motion"] = np.asarray(o["motion_BxPx3"])[0, :19_500]
    out[f"paper/{k}/memory"] = np.asarray(memory)[0, 1536:1792]


def small_variables(cfg, window) -> dict:
  from streammos_jax.model import streammos as model
  v = model.init_variables(cfg, jax.random.PRNGKey(0), window)
  rs = np.random.RandomState(1)

  def perturb(path, x):
    name = str(getattr(path[-1], "key", path[-1]))
    x = np.asarray(x)
    if name == "scale":
      return rs.uniform(0.5, 1.5, x.shape).astype(x.dtype)
    if name in ("bias", "mean"):
      return (x + rs.normal(0, 0.1, x.shape)).astype(x.dtype)
    if name == "var":
      return rs.uniform(0.5, 1.5, x.shape).astype(x.dtype)
    return x
  return jax.tree_util.tree_map_with_path(perturb, {"params": v["params"],
                                                    "batch_stats": v["batch_stats"]})


def small(out: dict) -> None:
  from configs import small as small_cfg
  from streammos_jax.model import streammos as model
  from streammos_jax.model.dummy import random_window
  cfg = small_cfg.get_config()
  cfg.model.head2 = True
  windows = [random_window(cfg, 1, 8192, seed=k) for k in range(2)]
  variables = small_variables(cfg, windows[0])
  # The variables are remade by the test from the same seeds; a fingerprint of each leaf is kept
  # so that a changed initialiser is reported as such, not as a numeric difference.
  out.update({k.replace("small/var/", "small/fingerprint/"): np.asarray([np.abs(v).sum(), v.ravel()[0]])
              for k, v in _flat(variables, "small/var/").items()})
  step = jax.jit(lambda v, m, w: model.stream_step(cfg, v["params"], v["batch_stats"], m, w, False))
  memory = model.initial_memory(variables["params"], cfg, 1)
  for k, w in enumerate(windows):
    o, memory, _ = step(variables, memory, w)
    out[f"small/s{k}/motion"] = np.asarray(o["motion_BxPx3"])[0]
    out[f"small/s{k}/movable"] = np.asarray(o["movable_BxPx3"])[0]
    out[f"small/s{k}/memory"] = np.asarray(memory)[0]


if __name__ == "__main__":
  result: dict = {}
  paper(result)
  small(result)
  np.savez_compressed(sys.argv[1], **result)
  print(f"wrote {sys.argv[1]}: {len(result)} arrays, "
        f"{sum(v.nbytes for v in result.values()) / 2**20:.1f} MiB uncompressed")
