"""Records tests/data/segment_golden.npz: the Segmenter's labels with what tells a float32 tie.

    python tests/record_segment_golden.py tests/data/segment_golden.npz [--dump DIR]

The network is the small config with head 2 and the seeded non-degenerate random variables of
record_speed_golden.py (plus HEAD_BIAS_SHIFT), on four streams (CASES):
- `sim`: the simulator's small preset, sequences 04 (val) and 05, 10 frames each, written here
  with seed 0 (the feature memory runs on from 04 into 05, `eval.feature_memory_reset` 'never');
- `sim_tta`: sequence 04, 6 frames, with 4-flip test-time augmentation;
- `mini`: the real mini scans (sequences 04, 05, 07) of ../shared;
- `pipeline`: the pipeline on the real sample (poses from its file), its written `.label` files.

Per frame it keeps, besides the labels, the points whose label is a float32 tie: those where the
winning class of the motion softmax (raw) or of the movable softmax (VI's instances) leads the
runner-up by at most MARGIN, with the label the recording gave them. Everywhere else a machine
must give the recorded raw label; the test (tests/test_segment_golden.py) forces the recorded
labels at the tie points and then asks for every raw / V / VI label bit for bit, so that a
machine whose float32 breaks a tie the other way passes, and any other change fails.
Simulated labels are kept as arrays; real ones as SHA-256 digests and class counts only (labels
of KITTI scans stay out of the repo). The simulated scans' digests are kept too, so that a
machine whose simulator output differs in the last bit is told so instead of failing on the labels.
`--dump DIR` also writes every frame's probabilities (for comparing machines: tools/isa_caps.py).
"""
from __future__ import annotations

import contextlib
import hashlib
import json
import os
import platform
import subprocess
import sys
import tempfile
from unittest import mock

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, REPO)
sys.path.insert(0, os.path.join(REPO, "tests"))

import numpy as np  # noqa: E402

SHARED = os.path.join(os.environ.get("STREAMMOS_SHARED") or os.path.join(REPO, "..", "shared"), "data")
SIM_CASES = {"sim": (("04", "05"), 10, False), "sim_tta": (("04",), 6, True)}
MINI = (os.path.join(SHARED, "semantickitti-mini"), ("04", "05", "07"))
SAMPLE = os.path.join(SHARED, "semantickitti-sample", "sequences", "00")
CASES = ("sim", "sim_tta", "mini", "pipeline")

# The tie margin, in softmax probability: the winning class leads the runner-up by at most this.
# Measured (tools/isa_caps.py softmax; native AVX-512 against avx2 / avx / sse4_2 profiles of one
# AMD EPYC): the motion and movable softmax of the same streams differ between instruction sets by
# at most 3.8e-5 per point, and every label that differed led by at most 1.8e-5; MARGIN is 13x
# that difference. 0.008 % (mini, pipeline) to 0.27 % (sim_tta) of the points lie inside it;
# MAX_TIE_SHARE bounds that share per case.
MARGIN = 5e-4
MAX_TIE_SHARE = 5e-3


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


def lead(probs_NxK: np.ndarray, raw_label: str) -> np.ndarray:
  """How far each point's winning class leads the runner-up among the classes its label is taken
  from (`eval.raw_label`); inf where the network saw no point (its label is 0 by construction)."""
  p = probs_NxK if raw_label == "argmax3" else probs_NxK[:, 1:]
  top2 = np.sort(p, axis=-1)[:, -2:]
  out = (top2[:, 1] - top2[:, 0]).astype(np.float64)
  out[~probs_NxK.any(-1)] = np.inf
  return out


class Tap:
  """A predictor that records each scan's softmax and, given the golden ties of a case, puts the
  golden labels on the tie points (counting where this machine's float32 broke a tie otherwise)."""

  def __init__(self, inner, raw_label: str, ties: list[dict] | None = None):
    self.inner, self.raw_label, self.ties = inner, raw_label, ties
    self.frames: list[dict] = []

  def __getattr__(self, name):
    return getattr(self.inner, name)

  def collect(self, handle):
    pred = self.inner.collect(handle)
    k = len(self.frames)
    rec = {"probs": pred.probs_Nx3, "movable_probs": pred.movable_probs_Nx3,
           "raw": pred.raw_N.copy(), "movable": None if pred.movable_N is None else pred.movable_N.copy()}
    if self.ties is not None:
      if k >= len(self.ties):
        raise AssertionError(f"the stream has more frames than the golden ({len(self.ties)})")
      t = self.ties[k]
      for name, labels in (("raw", pred.raw_N), ("movable", pred.movable_N)):
        idx = t[f"tie_{name}"]
        rec[f"flips_{name}"] = int((labels[idx] != t[f"tie_{name}_labels"]).sum())
        labels[idx] = t[f"tie_{name}_labels"]
    self.frames.append(rec)
    return pred


def ties_of(frame: dict, raw_label: str) -> dict:
  """The tie points of one recorded frame and the labels the recording gave them."""
  out = {}
  for name, probs_key in (("raw", "probs"), ("movable", "movable_probs")):
    idx = np.flatnonzero(lead(frame[probs_key], raw_label) <= MARGIN).astype(np.int32)
    out[f"tie_{name}"] = idx
    out[f"tie_{name}_labels"] = frame[name][idx].astype(np.int32)
  return out


@contextlib.contextmanager
def tapped(cfg, ties: list[dict] | None):
  """Every Segmenter made inside (also the pipeline's own) runs its network through one Tap."""
  from streammos_jax.pipeline import runner
  from streammos_jax.segment import Segmenter
  from streammos_jax.segment.network import NetworkPredictor
  taps: list[Tap] = []

  class TappedSegmenter(Segmenter):
    def __init__(self, config, variables=None, *, tta=None, **kw):
      inner = NetworkPredictor(config, variables, bool(config.eval.tta) if tta is None else bool(tta))
      taps.append(Tap(inner, config.eval.raw_label, ties))
      super().__init__(config, predictor=taps[-1], tta=tta, **kw)

  with mock.patch.object(runner, "Segmenter", TappedSegmenter):
    yield TappedSegmenter, taps


def run_case(case: str, model, sim_root: str | None, ties: list[dict] | None = None, out_dir=None):
  """(per-frame labels, taps' frames) of one case; labels are {variant: uint8} or, for the
  pipeline, (file name, uint32 labels as written)."""
  from streammos_jax.data.frames import kitti_frames
  from streammos_jax.pipeline.runner import run_pipeline
  cfg, variables = model
  with tapped(cfg, ties) as (seg_cls, taps):
    if case == "pipeline":
      with (tempfile.TemporaryDirectory() if out_dir is None else contextlib.nullcontext(out_dir)) as tmp:
        run_pipeline(SAMPLE, cfg.copy_and_resolve_references(), variables, str(tmp), progress=False,
                     warn=lambda msg: None)
        names = sorted(os.listdir(os.path.join(tmp, "predictions")))
        labels = [(n, np.fromfile(os.path.join(tmp, "predictions", n), np.uint32)) for n in names]
    else:
      if case == "mini":
        frames, tta = kitti_frames(*MINI), None
      else:
        seqs, n, tta = SIM_CASES[case]
        frames = (f for s in seqs for f in kitti_frames(sim_root, [s], n))
      seg = seg_cls(cfg, variables, tta=tta)
      labels = [lab for _, lab in seg.stream(frames)]
  assert len(taps) == 1, len(taps)
  return labels, taps[0].frames


def _machine() -> dict:
  cpu = next((l.split(":", 1)[1].strip() for l in open("/proc/cpuinfo") if l.startswith("model name")), "")
  flags = next((l for l in open("/proc/cpuinfo") if l.startswith("flags")), "")
  try:
    commit = subprocess.run(["git", "-C", REPO, "rev-parse", "--short", "HEAD"], capture_output=True,
                            text=True).stdout.strip()
  except OSError:
    commit = ""
  return {"cpu": cpu, "avx512f": " avx512f" in flags, "machine": platform.machine(), "commit": commit,
          "margin": MARGIN, "xla_flags": os.environ.get("XLA_FLAGS", "")}


def record(model, sim_root: str | None, dump: str | None = None) -> dict[str, np.ndarray]:
  """The golden arrays of every case whose data is here."""
  cfg = model[0]
  out: dict[str, np.ndarray] = {"meta/json": np.array(json.dumps(_machine()))}
  if sim_root:
    out["sim/scan_sha"] = np.array(scan_digests(sim_root, ("04", "05"), 10))
  for case in CASES:
    if (case.startswith("sim") and not sim_root) or (case == "mini" and not os.path.isdir(MINI[0])) \
        or (case == "pipeline" and not os.path.isdir(SAMPLE)):
      continue
    labels, frames = run_case(case, model, sim_root)
    for k, (lab, fr) in enumerate(zip(labels, frames)):
      for key, x in ties_of(fr, cfg.eval.raw_label).items():
        out[f"{case}/{k}/{key}"] = x
      if case == "pipeline":
        name, x = lab
        out[f"pipeline/{k}"] = np.array([name, digest(x)] + [str(int((x == c).sum())) for c in (0, 9, 251)])
      for v, x in ({} if case == "pipeline" else lab).items():
        out[f"{case}/{k}/{v}"] = (x if case.startswith("sim") else
                                  np.array([digest(x)] + [str(int((x == c).sum())) for c in range(3)]))
    if dump:
      np.savez_compressed(os.path.join(dump, f"{case}.npz"),
                          **{f"{k}/{key}": v for k, fr in enumerate(frames) for key, v in fr.items()
                             if v is not None},
                          **({f"{k}/{v}": x for k, lab in enumerate(labels) for v, x in lab.items() if v != "raw"}
                             if case != "pipeline" else {f"{k}/written": x for k, (_, x) in enumerate(labels)}))
  return out


def tie_summary(golden, case: str) -> tuple[int, int, int]:
  """(frames, tie points raw, tie points movable) of a case in a golden file."""
  n = sum(1 for k in golden.files if k.startswith(f"{case}/") and k.endswith("/tie_raw"))
  raw = sum(golden[f"{case}/{k}/tie_raw"].size for k in range(n))
  mov = sum(golden[f"{case}/{k}/tie_movable"].size for k in range(n))
  return n, raw, mov


def golden_ties(golden, case: str) -> list[dict]:
  n = tie_summary(golden, case)[0]
  keys = ("tie_raw", "tie_raw_labels", "tie_movable", "tie_movable_labels")
  return [{key: golden[f"{case}/{k}/{key}"] for key in keys} for k in range(n)]


def main(argv: list[str]) -> None:
  path = argv[0]
  dump = argv[argv.index("--dump") + 1] if "--dump" in argv else None
  if dump:
    os.makedirs(dump, exist_ok=True)
  model = small_model()
  with tempfile.TemporaryDirectory() as tmp:
    write_sim(tmp)
    out = record(model, tmp, dump)
  np.savez_compressed(path, **out)
  written = np.load(path)
  counts = {c: tie_summary(written, c) for c in CASES}
  print(f"wrote {path}: (frames, raw ties, movable ties) {counts}")


if __name__ == "__main__":
  main(sys.argv[1:])
