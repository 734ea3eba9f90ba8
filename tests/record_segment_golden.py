"""Records tests/data/segment_golden.npz: the labels today's frame loop gives (run before a change).

    python tests/record_segment_golden.py tests/data/segment_golden.npz

Recorded at commit 8f65ef4 with that commit's `evaluation.run.evaluate` and
`pipeline.runner.run_pipeline`, before the frame loops became one `Segmenter` (the test,
tests/test_segment_golden.py, runs today's code on the same inputs). The network is the small
config with head 2 and the seeded non-degenerate random variables of record_speed_golden.py; the
cases (CASES) are:
- `sim`: the simulator's small preset, sequences 04 (val) and 05, 10 frames each, written here
  with seed 0 (the feature memory runs on from 04 into 05, eval.reset_memory 'never');
- `sim_tta`: sequence 04, 6 frames, with 4-flip test-time augmentation;
- `mini`: the real mini scans (sequences 04, 05, 07) of ../shared;
- `pipeline`: the pipeline on the real sample (poses from its file).
Simulated labels are kept as arrays; real ones as SHA-256 digests and class counts only (labels of
KITTI scans stay out of the repo). The simulated scans' digests are kept too, so that a machine
whose simulator output differs in the last bit is told so instead of failing on the labels.
"""
from __future__ import annotations

import hashlib
import os
import sys
import tempfile

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, REPO)
sys.path.insert(0, os.path.join(REPO, "tests"))

import numpy as np  # noqa: E402

SHARED = os.path.join(REPO, "..", "shared", "data")
SIM_CASES = {"sim": (("04", "05"), 10, False), "sim_tta": (("04",), 6, True)}
MINI = (os.path.join(SHARED, "semantickitti-mini"), ("04", "05", "07"))
SAMPLE = os.path.join(SHARED, "semantickitti-sample", "sequences", "00")


def digest(a: np.ndarray) -> str:
  return hashlib.sha256(np.ascontiguousarray(a).tobytes()).hexdigest()


# Added to the output biases of the two heads so that the random network calls about 8 % of the
# simulated points unknown, 57 % static and 35 % moving (5 / 60 / 35 % unknown / static / movable):
# labels of every class, for the voting to work on (measured on the first 4 windows of sim 04).
HEAD_BIAS_SHIFT = {"motion_head": (-2.08, 0.0, -50.08), "movable_head": (-21.87, 0.0, 13.98)}


def small_model():
  """(config, variables): configs/small.py with head 2, record_speed_golden's variables and the
  head-bias shifts above."""
  from configs import small as small_cfg
  from record_speed_golden import small_variables
  from streammos_jax.model.dummy import random_window
  cfg = small_cfg.get_config()
  cfg.model.head2 = True
  v = small_variables(cfg, random_window(cfg, 1, 8192, seed=0))
  params = dict(v["params"])
  for head, shift in HEAD_BIAS_SHIFT.items():
    dense = dict(params[head]["Dense_2"])
    dense["bias"] = (np.asarray(dense["bias"]) + np.asarray(shift, np.float32)).astype(np.float32)
    params[head] = {**params[head], "Dense_2": dense}
  return cfg, {"params": params, "batch_stats": v["batch_stats"]}


def write_sim(root: str) -> None:
  from streammos_jax.synthetic.simulate import generate
  generate(root, preset="small", seed=0, frames=10, sequences=["04", "05"], workers=1)


def scan_digests(root: str, seqs, frames: int) -> list[str]:
  return [digest(np.fromfile(os.path.join(root, "sequences", s, "velodyne", f"{i:06d}.bin"), np.uint8))
          for s in seqs for i in range(frames)]


def record_eval(cfg, variables, root: str, seqs, max_frames: int, tta: bool) -> list[dict]:
  from streammos_jax.data.dataset import SemanticKittiSequences
  from streammos_jax.evaluation.run import evaluate
  frames: list[dict] = []
  ds = SemanticKittiSequences(root, list(seqs), cfg)
  ds.frames = [f for f in ds.frames if f[1] < max_frames] if max_frames > 0 else ds.frames
  evaluate(cfg, variables, ds, tta=tta, progress=False,
           on_frame=lambda res, labels: frames.append({v: np.asarray(x, np.uint8) for v, x in labels.items()}))
  return frames


def main(path: str) -> None:
  cfg, variables = small_model()
  out: dict[str, np.ndarray] = {}
  with tempfile.TemporaryDirectory() as tmp:
    write_sim(tmp)
    out["sim/scan_sha"] = np.array(scan_digests(tmp, ("04", "05"), 10))
    for case, (seqs, n, tta) in SIM_CASES.items():
      for k, labels in enumerate(record_eval(cfg, variables, tmp, seqs, n, tta)):
        for v, x in labels.items():
          out[f"{case}/{k}/{v}"] = x
  if os.path.isdir(MINI[0]):
    for k, labels in enumerate(record_eval(cfg, variables, MINI[0], MINI[1], -1, False)):
      for v, x in labels.items():
        out[f"mini/{k}/{v}"] = np.array([digest(x)] + [str(int((x == c).sum())) for c in range(3)])
  if os.path.isdir(SAMPLE):
    from streammos_jax.data import kitti_io
    from streammos_jax.pipeline.runner import run_pipeline
    with tempfile.TemporaryDirectory() as tmp:
      run_pipeline(SAMPLE, cfg.copy_and_resolve_references(), variables, tmp, progress=False)
      names = sorted(os.listdir(os.path.join(tmp, "predictions")))
      for k, name in enumerate(names):
        lab = np.fromfile(os.path.join(tmp, "predictions", name), np.uint32)
        out[f"pipeline/{k}"] = np.array([name, digest(lab)] + [str(int((lab == c).sum())) for c in (0, 9, 251)])
  counts = {c: sum(1 for k in out if k.startswith(c + "/")) for c in ("sim", "sim_tta", "mini", "pipeline")}
  np.savez_compressed(path, **out)
  print(f"wrote {path}: {counts}")


if __name__ == "__main__":
  main(sys.argv[1])
