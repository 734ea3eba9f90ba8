"""Pictures for people who would rather look than read: BEV renders and IoU-over-time plots."""
from __future__ import annotations

import os

import numpy as np
from PIL import Image

# Colours (RGB) per point class in a BEV render.
COLOURS = {
    "static": (150, 150, 150),
    "unknown": (215, 205, 170),  # ignored by the benchmark (truth 0), or not labelled by the network
    "tp": (40, 200, 40),     # moving, predicted moving
    "fp": (230, 40, 40),     # static, predicted moving
    "fn": (40, 90, 240),     # moving, predicted not moving
    "moving": (255, 140, 0),  # predicted moving, no ground truth (or truth ignored)
}
LEGEND_TEXT = {
    "tp": "TP moving", "fp": "FP (static called moving)", "fn": "FN (moving missed)",
    "static": "static", "unknown": "unknown / ignored", "moving": "predicted moving, unscored",
}


def point_kinds(pred_N: np.ndarray, truth_N: np.ndarray | None) -> list[tuple[str, np.ndarray]]:
  """(kind, mask) per colour class, in drawing order (later kinds drawn on top)."""
  moving = pred_N == 2
  if truth_N is None:
    return [("unknown", pred_N == 0), ("static", pred_N == 1), ("moving", moving)]
  t = truth_N
  return [("unknown", ~moving & (t == 0)), ("static", ~moving & (t == 1)), ("moving", moving & (t == 0)),
          ("fp", moving & (t == 1)), ("fn", ~moving & (t == 2)), ("tp", moving & (t == 2))]


def bev_image(xyz_Nx3: np.ndarray, pred_N: np.ndarray, truth_N: np.ndarray | None, crop_min, crop_max,
              pixels: int = 512, legend: bool = True, title: str | None = None) -> np.ndarray:
  """uint8 [pixels, pixels, 3]: points seen from above, coloured by TP / FP / FN / static / unknown.

  Image rows follow -x (forward is up), columns follow -y (left is left). `legend` draws the
  colour key (with the point count of each kind inside the crop) onto the picture's top-left.
  """
  img = np.full((pixels, pixels, 3), 255, np.uint8)
  finite = np.isfinite(xyz_Nx3).all(axis=1)
  x, y = xyz_Nx3[:, 0], xyz_Nx3[:, 1]
  inside = finite & (x >= crop_min[0]) & (x < crop_max[0]) & (y >= crop_min[1]) & (y < crop_max[1])
  r = ((crop_max[0] - x[inside]) / (crop_max[0] - crop_min[0]) * pixels).astype(int).clip(0, pixels - 1)
  c = ((crop_max[1] - y[inside]) / (crop_max[1] - crop_min[1]) * pixels).astype(int).clip(0, pixels - 1)
  kinds = point_kinds(pred_N[inside], None if truth_N is None else truth_N[inside])
  for name, m in kinds:  # later kinds drawn on top
    rr, cc = r[m], c[m]
    for dr in (0, 1):
      for dc in (0, 1):
        img[(rr + dr).clip(0, pixels - 1), (cc + dc).clip(0, pixels - 1)] = COLOURS[name]
  if legend:
    order = ["tp", "fp", "fn", "static", "unknown", "moving"]
    counts = {name: int(m.sum()) for name, m in kinds}
    if title and truth_N is None:
      title += " (no labels)"
    img = draw_legend(img, [(k, counts[k]) for k in order if k in counts], title)
  return img


def draw_legend(img: np.ndarray, entries: list[tuple[str, int]], title: str | None = None) -> np.ndarray:
  """The image with a key box (colour swatch, name, count per kind) drawn on its top-left corner."""
  from PIL import ImageDraw, ImageFont
  size = max(10, img.shape[0] // 40)
  try:
    font = ImageFont.load_default(size=size)
  except TypeError:   # Pillow < 10.1: fixed bitmap font
    font = ImageFont.load_default()
  lines = ([(None, title)] if title else []) + [(k, f"{LEGEND_TEXT[k]}: {n:,}") for k, n in entries]
  pil = Image.fromarray(img)
  draw = ImageDraw.Draw(pil)
  step, pad, sw = size + 4, 5, size
  width = max(draw.textlength(text, font=font) for _, text in lines) + sw + 3 * pad
  draw.rectangle([2, 2, 2 + width, 2 + pad + step * len(lines)], fill=(255, 255, 255), outline=(0, 0, 0))
  for i, (kind, text) in enumerate(lines):
    y0 = 2 + pad + i * step
    x_text = 2 + pad
    if kind is not None:
      draw.rectangle([2 + pad, y0 + 1, 2 + pad + sw - 2, y0 + sw - 1], fill=COLOURS[kind], outline=(0, 0, 0))
      x_text += sw + pad
    draw.text((x_text, y0), text, fill=(0, 0, 0), font=font)
  return np.asarray(pil)


def save_bev(path: str, *args, **kwargs) -> None:
  """bev_image(*args, **kwargs) written as a PNG (folders made as needed)."""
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
