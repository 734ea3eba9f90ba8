"""Training augmentation (SPEC 6): one geometric draw per sample, and copy-paste of objects.

The geometric draw (yaw, flips, scale, shift) is one 4x4 matrix applied to every frame of every
window of a sample in that window's current coordinates, plus per-point jitter. Copy-paste takes
object instances from a bank built from the training sequences, places them at free ground
positions of the run's newest frame with a speed v, and draws them into every frame of the run
(in frame n before the newest, shifted by -v * n * dt), removing the background points they
occlude (range-view pixel test from that frame's sensor origin).
"""
from __future__ import annotations

import dataclasses
import threading
import types

import numpy as np
from scipy import ndimage

from streammos_jax.data import label_maps

GROUND_IDS = (40, 44, 48, 49, 60, 72)
VEHICLE_IDS = (10, 13, 16, 18, 20)
TWO_WHEELER_IDS = (11, 15, 31, 32)
MAX_SPEED = {"vehicle": 12.0, "two_wheeler": 7.0, "person": 2.5}   # ours
AUTHORS_MAX_SPEED = (15.0, 8.0, 3.0)   # vehicle, two-wheeler, person: |v| ~ U(0, max) [code]
KINDS = ("vehicle", "two_wheeler", "person")
MOVING_MIN_SPEED = 1.0   # |v| >= 1 m/s: moving
STATIC_MAX_SPEED = 0.3   # |v| < 0.3 m/s: static; in between: ignored (0)
STATIC_TO_MOVING = {s: m for m, s in label_maps.MOVING_TO_STATIC.items()}


# ----------------------------------------------------------------------------- geometric

@dataclasses.dataclass
class GeomDraw:
  """One geometric augmentation: xyz' = M[:3, :3] @ xyz + M[:3, 3], plus per-point jitter.

  order 'authors' [code]: the window is cropped first, then each point gets jitter n and
  xyz' = R F s (xyz + n + t) (shift, scale, flips, yaw in that order), so augmented points may
  leave the crop (the network's projections drop them). 'ours': xyz' = s F R xyz + t, then the
  crop, then jitter clipped into the crop.
  """
  matrix_4x4: np.ndarray
  jitter_std: float
  order: str = "ours"


def identity_draw() -> GeomDraw:
  return GeomDraw(np.eye(4), 0.0)


def draw_geometric(rng: np.random.Generator, aug_cfg) -> GeomDraw:
  """Draws yaw U(+-yaw_deg), flips (p = flip_p each), scale U(scale), shift U(+-shift);
  composed in `aug_cfg.order` (default the authors')."""
  order = aug_cfg.order
  yaw = np.deg2rad(rng.uniform(-aug_cfg.yaw_deg, aug_cfg.yaw_deg))
  c, s = np.cos(yaw), np.sin(yaw)
  rot = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])
  flip = np.diag([-1.0 if rng.random() < aug_cfg.flip_p else 1.0,
                  -1.0 if rng.random() < aug_cfg.flip_p else 1.0, 1.0])
  scale = rng.uniform(aug_cfg.scale[0], aug_cfg.scale[1])
  shift = rng.uniform(-1.0, 1.0, 3) * np.asarray(aug_cfg.shift, np.float64)
  m = np.eye(4)
  if order == "authors":
    m[:3, :3] = scale * rot @ flip
    m[:3, 3] = m[:3, :3] @ shift
  else:
    m[:3, :3] = scale * flip @ rot
    m[:3, 3] = shift
  return GeomDraw(m, float(aug_cfg.jitter_std), order)


def apply_geometric(xyz_Nx3: np.ndarray, draw: GeomDraw, rng: np.random.Generator | None
                    ) -> np.ndarray:
  """Applies jitter then the draw's matrix; returns float64 [N, 3]."""
  xyz = np.asarray(xyz_Nx3, np.float64)
  if draw.jitter_std > 0 and rng is not None:
    xyz = xyz + rng.normal(0.0, draw.jitter_std, xyz.shape)
  return xyz @ draw.matrix_4x4[:3, :3].T + draw.matrix_4x4[:3, 3]


def transform(xyz_Nx3: np.ndarray, m_4x4: np.ndarray) -> np.ndarray:
  """Applies a 4x4 rigid transform to [N, 3] points (float64)."""
  return np.asarray(xyz_Nx3, np.float64) @ m_4x4[:3, :3].T + m_4x4[:3, 3]


# ----------------------------------------------------------------------------- object bank

@dataclasses.dataclass
class BankObject:
  """An instance's points, centred in x/y with its lowest point at z = 0."""
  xyz_Kx3: np.ndarray
  remission_K: np.ndarray
  static_id: int      # semantic id of the static class
  kind: str           # vehicle | two_wheeler | person
  heading: float      # principal x/y axis angle (rad)
  radius: float       # x/y half extent (m)
  source_xyz: np.ndarray | None = None   # where it was scanned: centre x, y and lowest z (sensor frame)
  base_lift: float = 0.0                 # its lowest point above the ground it stood on (m)


def object_heading(xyz_Kx3: np.ndarray) -> float:
  """The principal x/y axis angle of a centred object (rad)."""
  cov = np.cov(xyz_Kx3[:, :2].T) if xyz_Kx3.shape[0] > 2 else np.eye(2)
  w, v = np.linalg.eigh(cov)
  return float(np.arctan2(v[1, -1], v[0, -1]))


def _ground_z(xyz_Nx3: np.ndarray, ground_N: np.ndarray, centre_2: np.ndarray, radius: float) -> float | None:
  """Median height of the ground points within `radius` (x/y) of `centre_2`, or None."""
  g = xyz_Nx3[ground_N]
  near = np.sum((g[:, :2] - centre_2) ** 2, axis=1) <= radius * radius
  return float(np.median(g[near, 2])) if near.sum() >= 3 else None


def _kind(static_id: int) -> str:
  if static_id in VEHICLE_IDS:
    return "vehicle"
  if static_id in TWO_WHEELER_IDS:
    return "two_wheeler"
  return "person"


def extract_objects(points_Nx4: np.ndarray, labels_N: np.ndarray, min_points: int
                    ) -> list[BankObject]:
  """Objects of the copy-paste classes (instance id > 0) in one labelled scan."""
  sem = label_maps.semantic(labels_N)
  inst = label_maps.instance(labels_N)
  sel = label_maps.COPY_PASTE_LUT[sem] & (inst > 0) & np.all(np.isfinite(points_Nx4), axis=1)
  out = []
  if not sel.any():
    return out
  keys = sem[sel] * (1 << 16) + inst[sel]
  idx_sel = np.nonzero(sel)[0]
  ground = np.isin(sem, GROUND_IDS) & np.all(np.isfinite(points_Nx4), axis=1)
  for key in np.unique(keys):
    idx = idx_sel[keys == key]
    if idx.size < min_points:
      continue
    pts = points_Nx4[idx].astype(np.float64)
    centre = np.array([*pts[:, :2].mean(axis=0), pts[:, 2].min()])
    xyz = pts[:, :3] - centre
    heading = object_heading(xyz)
    sid = int(key >> 16)
    sid = label_maps.MOVING_TO_STATIC.get(sid, sid)
    radius = float(np.max(np.linalg.norm(xyz[:, :2], axis=1)))
    g = _ground_z(points_Nx4[:, :3], ground, centre[:2], radius + 1.5)
    lift = 0.0 if g is None else float(np.clip(centre[2] - g, 0.0, 0.5))
    out.append(BankObject(xyz.astype(np.float32), pts[:, 3].astype(np.float32), sid,
                          _kind(sid), heading, radius, centre, lift))
  return out


class ObjectBank:
  """Objects from the labelled frames of a dataset (evenly spaced frames, capped size), and
  `external` ones from an instance bank folder (data/instance_bank.py)."""

  def __init__(self, objects: list[BankObject], external: list[BankObject] | None = None):
    self.objects = objects
    self.external = list(external or [])

  def __len__(self) -> int:
    return len(self.objects) + len(self.external)

  @classmethod
  def build(cls, dataset, max_objects: int = 512, max_frames: int = 64, min_points: int = 20,
            max_radius: float = 6.0) -> "ObjectBank":
    """Objects from up to `max_frames` labelled frames, at most `max_objects` of them; either
    limit <= 0 means all (the authors' full bank: every instance of the training sequences)."""
    labelled = [f for f in dataset.frames if dataset.has_labels(*f)]
    if not labelled:
      return cls([])
    n_frames = len(labelled) if max_frames <= 0 else min(max_frames, len(labelled))
    pick = np.unique(np.linspace(0, len(labelled) - 1, n_frames).round().astype(int))
    objects = []
    for j in pick:
      seq, idx = labelled[j]
      objs = extract_objects(dataset.scan(seq, idx), dataset.raw_labels(seq, idx), min_points)
      objects.extend(o for o in objs if o.radius <= max_radius)
    if 0 < max_objects < len(objects):
      keep = np.linspace(0, len(objects) - 1, max_objects).round().astype(int)
      objects = [objects[k] for k in keep]
    return cls(objects)


class LazyBank:
  """Builds the bank once, on first use, thread-safely."""

  def __init__(self, dataset):
    self._dataset = dataset
    self._bank = None
    self._lock = threading.Lock()

  def get(self) -> ObjectBank:
    with self._lock:
      if self._bank is None:
        aug = self._dataset.data_cfg.augment
        full = aug.copy_paste_bank == "full"   # 'full' [code] | 'sampled' (ours)
        bank = ObjectBank.build(self._dataset, max_objects=-1 if full else 512,
                                max_frames=-1 if full else 64,
                                min_points=int(aug.copy_paste_min_points))
        if aug.instance_bank:
          from streammos_jax.data.instance_bank import load_instance_bank   # it imports this module
          bank.external = load_instance_bank(aug.instance_bank, int(aug.copy_paste_min_points))
        self._bank = bank
      return self._bank


# ----------------------------------------------------------------------------- placement

@dataclasses.dataclass
class PastedObject:
  """An object placed in the reference (newest) frame's sensor coordinates at time 0."""
  xyz_Kx3: np.ndarray       # float64, placed
  remission_K: np.ndarray
  velocity_2: np.ndarray    # m/s in reference x/y
  mos: int                  # 0 / 1 / 2
  movable: int              # 2
  kind: str = "vehicle"     # vehicle | two_wheeler | person


def speed_label(speed: float) -> int:
  """MOS class from |v|: moving >= 1 m/s, static < 0.3 m/s, ignored (0) between."""
  if speed >= MOVING_MIN_SPEED:
    return 2
  if speed < STATIC_MAX_SPEED:
    return 1
  return 0


@dataclasses.dataclass(frozen=True)
class PasteStyle:
  """How objects and speeds are drawn, and where objects go (config `data.augment`; docs/DEVIATIONS.md).

  authors [code]: a class uniformly among the classes present, then an object of it; every
  object gets |v| ~ U(0, max_speed[kind]) with max (15, 8, 3) m/s. Their classes are the eight
  folders of their bank (car, truck, other-vehicle; bicycle, bicyclist, motorcycle, motorcyclist;
  person), so `balance="class"` draws over semantic classes; `"kind"` (configs/small.py's
  measured recipe) over the three kinds. Ours: an object uniformly from the bank; a speed
  U(0, (12, 7, 2.5)) with probability 0.6, else 0 (parked objects too).

  Switches beyond both: `min_speed` (|v| ~ U(min, max) per kind), `external_p` (the share of
  objects drawn from the instance bank, by kind), `placement` "anywhere" (the authors': any free
  ground point, the object turned at random) or "same_range" (turned about the sensor's axis, so
  it keeps the range, elevation, density and ring pattern it was scanned at, its base on the
  local ground), and `shadow` (the scene behind an object removed along the sensor's rays).
  """
  max_speed: tuple = AUTHORS_MAX_SPEED
  moving_p: float = 1.0
  balance: str = "class"        # class [code] | kind | object (ours: uniform over the bank)
  min_speed: tuple = (0.0, 0.0, 0.0)
  external_p: float = 0.0
  placement: str = "anywhere"   # anywhere [code] | same_range
  shadow: bool = True

  @classmethod
  def from_config(cls, aug_cfg) -> "PasteStyle":
    extra = {"min_speed": tuple(aug_cfg.copy_paste_min_speeds), "placement": aug_cfg.paste_placement,
             "external_p": float(aug_cfg.instance_bank_share) if aug_cfg.instance_bank else 0.0,
             "shadow": bool(aug_cfg.paste_shadow)}
    if aug_cfg.copy_paste_style == "ours":
      return cls(tuple(MAX_SPEED[k] for k in KINDS), 0.6, "object", **extra)
    return cls(tuple(aug_cfg.copy_paste_speeds), float(aug_cfg.copy_paste_moving_p),
               aug_cfg.copy_paste_draw, **extra)


def _draw_object(bank: ObjectBank, style: PasteStyle, rng: np.random.Generator) -> BankObject:
  objects = bank.objects
  if bank.external and style.external_p > 0 and (not objects or rng.random() < style.external_p):
    objects = bank.external
    kinds = sorted({o.kind for o in objects})     # the instance bank: a kind, then an object of it
    members = [o for o in objects if o.kind == kinds[rng.integers(len(kinds))]]
    return members[rng.integers(len(members))]
  if style.balance == "object":
    return objects[rng.integers(len(objects))]
  key = (lambda o: o.static_id) if style.balance == "class" else (lambda o: o.kind)
  groups = sorted({key(o) for o in objects})
  group = groups[rng.integers(len(groups))]
  members = [o for o in objects if key(o) == group]
  return members[rng.integers(len(members))]


def _ground_heights(xyz_Nx3, ground_N, lo, shape, cell) -> np.ndarray:
  """Mean ground height per BEV cell (NaN where a cell has no ground point)."""
  c = np.floor((xyz_Nx3[ground_N, :2] - lo) / cell).astype(int)
  ok = np.all((c >= 0) & (c < shape), axis=1)
  flat = c[ok, 0] * shape[1] + c[ok, 1]
  n = np.bincount(flat, minlength=shape[0] * shape[1])
  z = np.bincount(flat, xyz_Nx3[ground_N][ok, 2], minlength=shape[0] * shape[1])
  with np.errstate(invalid="ignore", divide="ignore"):
    return (z / n).reshape(shape)


def _local_ground(heights, centre_2, lo, cell, reach: int = 2) -> float | None:
  """Median of the ground cells within `reach` cells of `centre_2`, or None."""
  i, j = np.floor((centre_2 - lo) / cell).astype(int)
  patch = heights[max(i - reach, 0):i + reach + 1, max(j - reach, 0):j + reach + 1]
  vals = patch[np.isfinite(patch)]
  return float(np.median(vals)) if vals.size else None


def plan_copy_paste(bank: ObjectBank, ref_xyz_Nx3: np.ndarray, ref_sem_N: np.ndarray | None,
                    num_objects: int, grid, max_shift: float, rng: np.random.Generator,
                    cell: float = 0.5, tries: int = 12, style: PasteStyle | None = None
                    ) -> list[PastedObject]:
  """Places up to num_objects bank objects at free ground positions of the reference frame.

  A position is free when no obstacle (non-ground) point lies within the object's radius along
  its path (start and the farthest past position, max_shift = max speed displacement).
  `style` (default: the authors') chooses how objects and speeds are drawn.
  """
  style = style or PasteStyle()
  if num_objects <= 0 or len(bank) == 0 or ref_xyz_Nx3.shape[0] == 0:
    return []
  xyz = ref_xyz_Nx3
  if ref_sem_N is not None and np.isin(ref_sem_N, GROUND_IDS).sum() > 100:
    ground = np.isin(ref_sem_N, GROUND_IDS)
  else:
    z_low = np.percentile(xyz[:, 2], 10)
    ground = xyz[:, 2] < z_low + 0.25
  lo = np.asarray(grid.crop_min[:2], np.float64)
  hi = np.asarray(grid.crop_max[:2], np.float64)
  r_xy = np.linalg.norm(xyz[:, :2], axis=1)
  cand = np.nonzero(ground & (r_xy > 4.0) & np.all(xyz[:, :2] > lo + 2, axis=1)
                    & np.all(xyz[:, :2] < hi - 2, axis=1))[0]
  if cand.size == 0:
    return []
  shape = np.ceil((hi - lo) / cell).astype(int)
  occ = np.zeros(shape, bool)
  obst = xyz[~ground]
  oc = np.floor((obst[:, :2] - lo) / cell).astype(int)
  ok = np.all((oc >= 0) & (oc < shape), axis=1)
  occ[oc[ok, 0], oc[ok, 1]] = True

  def footprint(center_2, radius):
    c0 = np.floor((center_2 - radius - lo) / cell).astype(int)
    c1 = np.floor((center_2 + radius - lo) / cell).astype(int) + 1
    c0 = np.clip(c0, 0, shape)
    c1 = np.clip(c1, 0, shape)
    return slice(c0[0], c1[0]), slice(c0[1], c1[1])

  heights = _ground_heights(xyz, ground, lo, shape, cell) if style.placement == "same_range" else None
  out = []
  for _ in range(num_objects):
    obj = _draw_object(bank, style, rng)
    k = KINDS.index(obj.kind)
    yaw = rng.uniform(-np.pi, np.pi)
    direction = obj.heading + yaw + (np.pi if rng.random() < 0.5 else 0.0)
    vmax = style.max_speed[k]
    speed = rng.uniform(style.min_speed[k], vmax) if rng.random() < style.moving_p else 0.0
    for attempt in range(tries):
      if heights is not None and obj.source_xyz is not None:
        turn = yaw if attempt == 0 else rng.uniform(-np.pi, np.pi)   # about the sensor's axis
        placed = _same_range(obj, turn, heights, lo, hi, cell)
        if placed is None:
          continue
        placed, g = placed
        direction = (rng.uniform(-np.pi, np.pi) if obj.kind == "person"
                     else obj.heading + turn + (np.pi if rng.random() < 0.5 else 0.0))
      else:
        g = xyz[cand[rng.integers(cand.size)]]
        placed = None
      vel = speed * np.array([np.cos(direction), np.sin(direction)])
      end = g[:2] - vel * max_shift
      rad = obj.radius + 0.2
      s0, s1 = footprint(g[:2], rad), footprint(end, rad)
      if occ[s0].any() or occ[s1].any():
        continue
      occ[s0] = True
      occ[s1] = True
      if placed is None:
        c, s = np.cos(yaw), np.sin(yaw)
        rot = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])
        placed = obj.xyz_Kx3.astype(np.float64) @ rot.T + np.array([g[0], g[1], g[2]])
      out.append(PastedObject(placed, obj.remission_K, vel, speed_label(speed), 2, obj.kind))
      break
  return out


def _same_range(obj: BankObject, turn: float, heights, lo, hi, cell):
  """The object turned by `turn` about the sensor's z axis, its base on the local ground there:
  (points [K, 3], its new centre on the ground [3]), or None where it leaves the crop or has no
  ground under it."""
  c, s = np.cos(turn), np.sin(turn)
  rot = np.array([[c, -s], [s, c]])
  centre = rot @ obj.source_xyz[:2]
  if np.hypot(*centre) <= 4.0 or np.any(centre < lo + 2) or np.any(centre > hi - 2):
    return None
  ground = _local_ground(heights, centre, lo, cell)
  if ground is None:
    return None
  xy = (obj.xyz_Kx3[:, :2].astype(np.float64) + obj.source_xyz[:2]) @ rot.T
  z = obj.xyz_Kx3[:, 2:3].astype(np.float64) + ground + obj.base_lift
  return np.concatenate([xy, z], axis=1), np.array([centre[0], centre[1], ground])


# ----------------------------------------------------------------------------- drawing

def _rv_pixels(xyz_Nx3: np.ndarray, sensor) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
  """(row, col, range) of points in a range image of sensor.rv_height x sensor.rv_width."""
  h, w = int(sensor.rv_height), int(sensor.rv_width)
  up, down = np.deg2rad(sensor.fov_up_deg), np.deg2rad(sensor.fov_down_deg)
  r = np.linalg.norm(xyz_Nx3, axis=1)
  elev = np.arcsin(np.clip(xyz_Nx3[:, 2] / np.maximum(r, 1e-6), -1.0, 1.0))
  row = np.clip(np.floor((up - elev) / ((up - down) / h)), 0, h - 1).astype(np.int64)
  col = np.floor((np.pi - np.arctan2(xyz_Nx3[:, 0], xyz_Nx3[:, 1])) / (2 * np.pi / w))
  col = np.mod(col, w).astype(np.int64)
  return row, col, r


def paste_into_frame(xyz_Nx3, remission_N, mos_N, movable_N, objects: list[PastedObject],
                     frame_from_ref_4x4: np.ndarray, frames_before_ref: int, dt: float, sensor,
                     margin: float = 0.3, index_N: np.ndarray | None = None, shadow: bool = True,
                     shadow_rv: tuple[int, int] = (0, 0)):
  """Draws the objects into one frame (its sensor coordinates), removing occluded points.

  `shadow` False keeps the scene behind the objects (a probe of whether a network looks for the
  shadow); `shadow_rv` (rows, columns; 0: the sensor's range view) is the range image the
  occlusion test runs in, e.g. (64, 2048) for an HDL-64E's rings and azimuth steps.

  In the frame `frames_before_ref` frames before the reference, an object sits at -v * n * dt.
  Background points behind an object's range-view pixel (3x3 dilated) are removed; object points
  behind a nearer background point are dropped. Returns (xyz, remission, mos, movable, index)
  with index = index_N for kept background points and -1 for pasted ones.
  """
  if index_N is None:
    index_N = np.arange(xyz_Nx3.shape[0], dtype=np.int32)
  if not objects:
    return xyz_Nx3, remission_N, mos_N, movable_N, index_N
  if shadow_rv[0] > 0 and shadow_rv[1] > 0:
    sensor = types.SimpleNamespace(rv_height=int(shadow_rv[0]), rv_width=int(shadow_rv[1]),
                                   fov_up_deg=sensor.fov_up_deg, fov_down_deg=sensor.fov_down_deg)
  h, w = int(sensor.rv_height), int(sensor.rv_width)
  obj_xyz, obj_rem, obj_mos, obj_mov = [], [], [], []
  for o in objects:
    shift = np.zeros(3)
    shift[:2] = -o.velocity_2 * frames_before_ref * dt
    obj_xyz.append(transform(o.xyz_Kx3 + shift, frame_from_ref_4x4))
    obj_rem.append(o.remission_K)
    obj_mos.append(np.full(o.xyz_Kx3.shape[0], o.mos, np.int32))
    obj_mov.append(np.full(o.xyz_Kx3.shape[0], o.movable, np.int32))
  oxyz = np.concatenate(obj_xyz)
  orow, ocol, orng = _rv_pixels(oxyz, sensor)
  obj_img = np.full((h, w), np.inf)
  np.minimum.at(obj_img, (orow, ocol), orng)
  obj_img = ndimage.minimum_filter(obj_img, size=3, mode="wrap")
  brow, bcol, brng = _rv_pixels(xyz_Nx3, sensor)
  keep_bg = ~(brng > obj_img[brow, bcol] + margin) if shadow else np.ones(brng.shape, bool)
  bg_img = np.full((h, w), np.inf)
  np.minimum.at(bg_img, (brow[keep_bg], bcol[keep_bg]), brng[keep_bg])
  keep_obj = ~(bg_img[orow, ocol] < orng - margin)
  return (np.concatenate([xyz_Nx3[keep_bg], oxyz[keep_obj].astype(xyz_Nx3.dtype)]),
          np.concatenate([remission_N[keep_bg], np.concatenate(obj_rem)[keep_obj]]),
          np.concatenate([mos_N[keep_bg], np.concatenate(obj_mos)[keep_obj]]),
          np.concatenate([movable_N[keep_bg], np.concatenate(obj_mov)[keep_obj]]),
          np.concatenate([index_N[keep_bg], np.full(int(keep_obj.sum()), -1, np.int32)]))
