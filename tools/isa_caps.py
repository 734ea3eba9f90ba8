"""Runs the machine-sensitive tests (or the golden streams) as other CPUs would compute them.

    python tools/isa_caps.py test [--profiles native,avx2,sse4_2] [PYTEST ARGS]
    python tools/isa_caps.py softmax --out DIR [--profiles ...]

CI runs on whatever machine a session gets (Intel or AMD, with or without AVX-512), and float32
results differ between them in the last bits. Each profile below caps, on this CPU, every part
that picks its code by instruction set: XLA:CPU's generated code (`--xla_cpu_max_isa`: vector
width, fused multiply-adds, its exp / log / tanh approximations), the hand-written convolution
kernel (`STREAMMOS_KERNEL_MARCH`, model/cpu_kernels.py), NumPy's SIMD dispatch (its
transcendental functions on the host: the window's range-view angles) and numba's target (the
voting kernels). `test` runs the tests that compare numbers against a recording
(TESTS) under each profile and prints one line per profile; `softmax` records the four golden
streams of tests/record_segment_golden.py under each profile and prints how far their softmax
and labels move from the first profile's. A profile can only lower what the CPU has: on a CPU
without AVX-512, `native` and `avx2` are the same. Each profile's pytest output goes to
OUT/PROFILE.log.
"""
from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time

import numpy as np

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
TESTS = ["tests/test_authors_training_parity.py", "tests/test_segment_golden.py",
         "tests/test_authors_parity.py", "tests/test_speed_paths.py"]
_NPY_V4 = "X86_V4 AVX512_ICL AVX512_SPR"
PROFILES = {
    "native": {},
    "avx2": {"XLA_FLAGS": "--xla_cpu_max_isa=AVX2", "STREAMMOS_KERNEL_MARCH": "x86-64-v3",
             "NPY_DISABLE_CPU_FEATURES": _NPY_V4, "NUMBA_CPU_NAME": "haswell"},
    "avx": {"XLA_FLAGS": "--xla_cpu_max_isa=AVX", "STREAMMOS_KERNEL_MARCH": "sandybridge",
            "NPY_DISABLE_CPU_FEATURES": "X86_V3 " + _NPY_V4, "NUMBA_CPU_NAME": "sandybridge"},
    "sse4_2": {"XLA_FLAGS": "--xla_cpu_max_isa=SSE4_2", "STREAMMOS_KERNEL_MARCH": "x86-64-v2",
               "NPY_DISABLE_CPU_FEATURES": "X86_V3 " + _NPY_V4, "NUMBA_CPU_NAME": "nehalem"},
    # one part at a time (which one moves a number)
    "xla_avx2": {"XLA_FLAGS": "--xla_cpu_max_isa=AVX2"},
    "xla_sse4_2": {"XLA_FLAGS": "--xla_cpu_max_isa=SSE4_2"},
    "kernel_v2": {"STREAMMOS_KERNEL_MARCH": "x86-64-v2"},
    "no_kernel": {"STREAMMOS_CPU_KERNELS": "0"},
    "numpy_v3": {"NPY_DISABLE_CPU_FEATURES": _NPY_V4},
    "numpy_v2": {"NPY_DISABLE_CPU_FEATURES": "X86_V3 " + _NPY_V4},
}
DEFAULT = "native,avx2,avx,sse4_2"


def _env(profile: str) -> dict:
  env = dict(os.environ)
  for k, v in PROFILES[profile].items():
    env[k] = (env.get(k, "") + " " + v).strip() if k == "XLA_FLAGS" else v
  return env


def run_tests(profiles: list[str], pytest_args: list[str], log_dir: str | None) -> int:
  args = pytest_args or ["-s", *TESTS]
  worst = 0
  for p in profiles:
    t0 = time.time()
    done = subprocess.run([sys.executable, "-m", "pytest", "-p", "no:cacheprovider", "-rs", *args],
                          cwd=REPO, env=_env(p), capture_output=True, text=True)
    if log_dir:
      os.makedirs(log_dir, exist_ok=True)
      with open(os.path.join(log_dir, f"{p}.log"), "w") as f:
        f.write(done.stdout + done.stderr)
    tail = [l for l in done.stdout.splitlines() if l.strip()][-1:] or ["(no output)"]
    print(f"{p:>10}: {tail[0]}  ({time.time() - t0:.0f} s)", flush=True)
    if done.returncode:
      fails = [l for l in done.stdout.splitlines() if l.startswith(("FAILED", "ERROR"))]
      print("\n".join("            " + l[:200] for l in fails), flush=True)
    worst = max(worst, done.returncode)
  return worst


def run_softmax(profiles: list[str], out: str) -> int:
  """The golden streams under each profile, compared with the first."""
  for p in profiles:
    d = os.path.join(out, p)
    if not os.path.isfile(os.path.join(d, "done")):
      os.makedirs(d, exist_ok=True)
      done = subprocess.run([sys.executable, os.path.join(REPO, "tests", "record_segment_golden.py"),
                             os.path.join(d, "golden.npz"), "--dump", d], cwd=REPO, env=_env(p),
                            capture_output=True, text=True)
      if done.returncode:
        sys.exit(f"{p}: the recording failed: {done.stderr.strip().splitlines()[-1:]}")
      open(os.path.join(d, "done"), "w").close()
  sys.path.insert(0, os.path.join(REPO, "tests"))
  from record_segment_golden import CASES, lead
  base = profiles[0]
  print(f"against {base}: max |softmax difference| (motion, movable); labels that differ "
        f"(raw, movable; V, VI); the largest lead (on {base}) of a raw / movable label that differs")
  for p in profiles[1:]:
    for case in CASES:
      a_path, b_path = (os.path.join(out, q, f"{case}.npz") for q in (base, p))
      if not (os.path.isfile(a_path) and os.path.isfile(b_path)):
        continue
      a, b = np.load(a_path), np.load(b_path)
      n = sum(1 for k in a.files if k.endswith("/probs"))
      dp = dm = 0.0
      flips = {"raw": 0, "movable": 0, "V": 0, "VI": 0, "written": 0}
      worst_lead = {"raw": 0.0, "movable": 0.0}
      for k in range(n):
        dp = max(dp, float(np.abs(a[f"{k}/probs"] - b[f"{k}/probs"]).max()))
        if f"{k}/movable_probs" in a.files:
          dm = max(dm, float(np.abs(a[f"{k}/movable_probs"] - b[f"{k}/movable_probs"]).max()))
        for name in flips:
          if f"{k}/{name}" in a.files:
            diff = a[f"{k}/{name}"] != b[f"{k}/{name}"]
            flips[name] += int(diff.sum())
            if name in worst_lead and diff.any():
              probs = a[f"{k}/probs" if name == "raw" else f"{k}/movable_probs"]
              worst_lead[name] = max(worst_lead[name], float(lead(probs[diff], "argmax3").max()))
      print(f"{p:>10} {case:>8}: |dp| {dp:.1e} / {dm:.1e}; differ raw {flips['raw']} movable "
            f"{flips['movable']}, V {flips['V']} VI {flips['VI']} written {flips['written']}; "
            f"lead of a differing label {worst_lead['raw']:.1e} / {worst_lead['movable']:.1e}")
  return 0


def main(argv=None) -> int:
  ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
  ap.add_argument("what", choices=["test", "softmax"])
  ap.add_argument("--profiles", default=DEFAULT, help=f"comma-separated, of {', '.join(PROFILES)}")
  ap.add_argument("--out", default="/tmp/streammos-isa-caps",
                  help="softmax: where the streams go; test: where each profile's pytest output goes")
  args, rest = ap.parse_known_args(argv)
  profiles = args.profiles.split(",")
  bad = [p for p in profiles if p not in PROFILES]
  if bad:
    ap.error(f"unknown profile(s) {', '.join(bad)}; known: {', '.join(PROFILES)}")
  return run_tests(profiles, rest, args.out) if args.what == "test" else run_softmax(profiles, args.out)


if __name__ == "__main__":
  sys.exit(main())
