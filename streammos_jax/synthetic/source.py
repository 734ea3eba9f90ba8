"""The simulator as a frame source: `simulated_frames(preset, sequences, seed, frames)`.

Yields the scans, labels and LiDAR poses that `simulate.generate` would write, one Frame at a
time and nothing written to disk; both run `simulate.sequence_frames`, so they cannot drift
apart.
"""
from __future__ import annotations

from typing import Iterator

from streammos_jax.data.frames import Frame
from streammos_jax.synthetic import simulate


def simulated_frames(preset: str = "small", sequences: list[str] | None = None, seed: int = 0,
                     frames: int | None = None, pose_noise: float = 0.0) -> Iterator[Frame]:
  """The frames of each of the preset's sequences (or of `sequences`) in turn; `frames`
  overrides every sequence's length and pose_noise (m/frame) adds the drift generate writes.
  Poses are LiDAR poses relative to frame 0, labels raw uint32. Preset and sequences are checked
  here (ValueError), before the first frame is simulated."""
  ds, _, jobs = simulate.preset_jobs(preset, frames, sequences)

  def stream() -> Iterator[Frame]:
    for seq, n in jobs.items():
      poses, sweeps, _ = simulate.sequence_frames(seq, n, ds.sensor, seed, pose_noise, movers=ds.movers)
      for t, points, labels in sweeps:
        yield Frame(seq, t, points, poses[t].copy(), labels, f"{t:06d}")

  return stream()
