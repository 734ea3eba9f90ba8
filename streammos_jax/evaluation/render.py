"""Pictures for people who would rather look than read: BEV renders and IoU-over-time plots."""
from __future__ import annotations

import os

import numpy as np
from PIL import Image

# Colours (RGB) per point class in a BEV render.
COLOURS = {
    "static": (150, 150, 150),
    "tp": (40, 200, 40),     # moving, predicted moving
    "fp": (230, 40, 40),     # static, predicted moving
    "fn": (40, 90, 240),     # moving, predicted not moving
    "moving": (255, 140, 0),  # predicted moving, no ground truth
}


def bev_image(xyz_Nx3: np.ndarray, pred_N: np.ndarray, truth_N: np.ndarray | None, crop_min, crop_max,
              pixels: int = 512) -> np.ndarray:
  """uint8 [pixels, pixels, 3]: points seen from above, coloured by TP / FP / FN / static.

  Image rows follow -x (forward is up), columns follow -y (left is left).
  """
  img = np.full((pixels, pixels, 3), 255, np.uint8)
  finite = np.isfinite(xyz_Nx3).all(axis=1)
  x, y = xyz_Nx3[:, 0], xyz_Nx3[:, 1]
  inside = finite & (x >= crop_min[0]) & (x < crop_max[0]) & (y >= crop_min[1]) & (y < crop_max[1])
  r = ((crop_max[0] - x[inside]) / (crop_max[0] - crop_min[0]) * pixels).astype(int).clip(0, pixels - 1)
  c = ((crop_max[1] - y[inside]) / (crop_max[1] - crop_min[1]) * pixels).astype(int).clip(0, pixels - 1)
  pred = pred_N[inside]
  if truth_N is None:
    kinds = [("static", pred != 2), ("moving", pred == 2)]
  else:
    t = truth_N[inside]
    kinds = [("static", (pred != 2) & (t != 2)), ("fp", (pred == 2) & (t != 2)),
             ("fn", (pred != 2) & (t == 2)), ("tp", (pred == 2) & (t == 2))]
  for name, m in kinds:  # later kinds drawn on top
    rr, cc = r[m], c[m]
    for dr in (0, 1):
      for dc in (0, 1):
        img[(rr + dr).clip(0, pixels - 1), (cc + dc).clip(0, pixels - 1)] = COLOURS[name]
  return img


def save_bev(path: str, *args, **kwargs) -> None:
  os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
  Image.fromarray(bev_image(*args, **kwargs)).save(path)


def save_curve_plot(path: str, series: dict[str, tuple[np.ndarray, np.ndarray]], xlabel: str, ylabel: str,
                    title: str, logy: bool = False) -> None:
  """A line plot of named (x, y) series, as PNG."""
  import matplotlib
  matplotlib.use("Agg")
  import matplotlib.pyplot as plt
  os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
  fig, ax = plt.subplots(figsize=(6.4, 3.6), dpi=110)
  for name, (xs, ys) in series.items():
    ax.plot(xs, ys, marker="o", markersize=2.5, linewidth=1.2, label=name)
  ax.set_xlabel(xlabel)
  ax.set_ylabel(ylabel)
  ax.set_title(title)
  if logy:
    ax.set_yscale("log")
  ax.grid(alpha=0.3)
  if len(series) > 1:
    ax.legend()
  fig.tight_layout()
  fig.savefig(path)
  plt.close(fig)
