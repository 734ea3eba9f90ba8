"""Every config key, declared once: its type and, for a string switch, its allowed values.

The values live in the config files (configs/streammos_v.py holds every key; the others change
deltas); this table says what a value may be. `validate` checks a whole config once, where it
enters (a config file, a checkpoint's saved config, a command line's overrides), so code reads
keys without checking them again. Modules that branch on a switch take its choices from here
(`choices("model.fusion")`), so a new choice is added in one place.
"""
from __future__ import annotations

import ast
import numbers
from typing import Any

from streammos_jax.errors import ConfigError


class Kind:
  """A value's type: `problem(value)` says what is wrong with it (None: nothing)."""
  text = "a value"
  plural = "values"

  def problem(self, value: Any) -> str | None:
    raise NotImplementedError

  def parse(self, text: str) -> Any:
    """A command line's text as a value of this kind (checked after)."""
    try:
      return ast.literal_eval(text)
    except (ValueError, SyntaxError):
      return text


class Int(Kind):
  text, plural = "an integer", "integers"

  def problem(self, value):
    ok = isinstance(value, numbers.Integral) and not isinstance(value, bool)
    return None if ok else f"expected {self.text}"


class Float(Kind):
  text, plural = "a number", "numbers"

  def problem(self, value):
    ok = isinstance(value, numbers.Real) and not isinstance(value, bool)
    return None if ok else f"expected {self.text}"


class Bool(Kind):
  text = "True or False"
  WORDS = {"true": True, "false": False, "1": True, "0": False, "yes": True, "no": False}

  def problem(self, value):
    ok = isinstance(value, bool) or type(value).__name__ == "bool_"   # numpy's bool too
    return None if ok else f"expected {self.text}"

  def parse(self, text):
    return self.WORDS.get(text.strip().lower(), text)


class Str(Kind):
  text, plural = "a string", "strings"

  def problem(self, value):
    return None if isinstance(value, str) else f"expected {self.text}"

  def parse(self, text):
    value = super().parse(text)
    return value if isinstance(value, str) else text


class Choice(Str):
  """A string switch with a fixed list of values."""

  def __init__(self, *values: str):
    self.values = tuple(values)
    self.text = "one of " + ", ".join(repr(v) for v in values)

  def problem(self, value):
    return None if isinstance(value, str) and value in self.values else f"expected {self.text}"


class Seq(Kind):
  """A tuple (a saved config's list too) of `of`, of length `n` when given."""

  def __init__(self, of: Kind, n: int | None = None):
    self.of, self.n = of, n
    self.text = f"a tuple of {n if n else ''} {of.plural}".replace("  ", " ")
    self.plural = "tuples"

  def problem(self, value):
    if not isinstance(value, (tuple, list)):
      return f"expected {self.text}"
    if self.n is not None and len(value) != self.n:
      return f"expected {self.text} (got {len(value)})"
    for v in value:
      p = self.of.problem(v)
      if p:
        return f"expected {self.text}: an element {v!r}: {p}"
    return None

  def parse(self, text):
    text = text.strip()
    if text.startswith(("(", "[")):
      return super().parse(text)
    return tuple(self.of.parse(t) for t in text.split(",") if t.strip()) if text else ()


class Union(Kind):
  """None or one of `kinds` (model.scan_unroll)."""

  def __init__(self, *kinds: Kind, none: bool = True):
    self.kinds, self.none = kinds, none
    self.text = " or ".join((["None"] if none else []) + [k.text for k in kinds])

  def problem(self, value):
    if value is None and self.none:
      return None
    return None if any(k.problem(value) is None for k in self.kinds) else f"expected {self.text}"


INT, FLOAT, BOOL, STR = Int(), Float(), Bool(), Str()
SEQUENCES = Seq(STR)
SIMULATOR_PRESETS = ("small", "small_memory", "hdl64", "livox", "kitti")   # synthetic/simulate.DATASETS

SCHEMA: dict[str, Kind] = {
    "name": STR,
    "seed": INT,
    "cpu_library": Choice("eigen", "xla_default"),
    # Geometry shared by the data layer and the network.
    "grid.crop_min": Seq(FLOAT, 3),
    "grid.crop_max": Seq(FLOAT, 3),
    "grid.bev_size": INT,
    "sensor.fov_up_deg": FLOAT,
    "sensor.fov_down_deg": FLOAT,
    "sensor.rv_height": INT,
    "sensor.rv_width": INT,
    # Data.
    "data.root": STR,
    "data.synthetic_preset": Choice(*SIMULATOR_PRESETS),
    "data.train_sequences": SEQUENCES,
    "data.val_sequences": SEQUENCES,
    "data.test_sequences": SEQUENCES,
    "data.num_past_frames": INT,
    "data.frame_step": INT,
    "data.points_per_frame": INT,
    "data.eval_points": INT,
    "data.run_length": INT,
    "data.train_frame_list": Choice("authors", "all"),
    "data.frame_list_file": STR,
    "data.missing_sequences": Choice("warn", "error"),
    "data.val_root": STR,
    "data.watch_root": STR,
    "data.watch_sequences": SEQUENCES,
    "data.require_movers": BOOL,
    "data.mix_root": STR,
    "data.mix_sequences": SEQUENCES,
    "data.mix_fraction": FLOAT,
    "data.window_order": Choice("newest_first", "oldest_first"),
    "data.sequence_start": Choice("future", "repeat"),
    "data.num_workers": INT,
    "data.prefetch": INT,
    "data.augment.enabled": BOOL,
    "data.augment.order": Choice("authors", "ours"),
    "data.augment.jitter_std": FLOAT,
    "data.augment.shift": Seq(FLOAT, 3),
    "data.augment.scale": Seq(FLOAT, 2),
    "data.augment.flip_p": FLOAT,
    "data.augment.yaw_deg": FLOAT,
    "data.augment.copy_paste_max": INT,
    "data.augment.copy_paste_frame_dt": FLOAT,
    "data.augment.copy_paste_style": Choice("authors", "ours"),
    "data.augment.copy_paste_speeds": Seq(FLOAT, 3),
    "data.augment.copy_paste_bank": Choice("full", "sampled"),
    "data.augment.copy_paste_draw": Choice("class", "kind"),
    "data.augment.copy_paste_min_points": INT,
    "data.augment.copy_paste_min_speeds": Seq(FLOAT, 3),
    "data.augment.copy_paste_moving_p": FLOAT,
    "data.augment.paste_placement": Choice("anywhere", "same_range"),
    "data.augment.paste_shadow": BOOL,
    "data.augment.paste_shadow_rv": Seq(INT, 2),
    "data.augment.instance_bank": STR,
    "data.augment.instance_bank_share": FLOAT,
    # The network.
    "model.point_channels": INT,
    "model.widths": Seq(INT, 3),
    "model.views": Choice("series", "parallel", "bev", "rv"),
    "model.acb": BOOL,
    "model.acb_kernels": Seq(Seq(INT, 2), 2),
    "model.fusion": Choice("none", "add", "concat", "cross_attn", "deform"),
    "model.fusion_layers": INT,
    "model.heads": INT,
    "model.sample_points": INT,
    "model.ffn": INT,
    "model.decoder": Seq(INT),
    "model.head_hidden": Seq(INT),
    "model.dropout": FLOAT,
    "model.head2": BOOL,
    "model.aux_mem_next": BOOL,
    "model.freeze_stage1": BOOL,
    "model.scan_unroll": Union(BOOL, INT),
    "model.acb_final_relu": BOOL,
    "model.grid_align_corners": BOOL,
    "model.cell_rounding": Choice("trunc", "floor"),
    "model.bn_running_var": Choice("unbiased", "biased"),
    "model.scatter_ties": Choice("all", "split"),
    # Training.
    "train.batch_size": INT,
    "train.replicas": INT,
    "train.epoch_steps": Choice("authors", "drop_last"),
    "train.epochs": FLOAT,
    "train.lr": FLOAT,
    "train.init_from": STR,
    "train.momentum": FLOAT,
    "train.nesterov": BOOL,
    "train.weight_decay": FLOAT,
    "train.warmup_fraction": FLOAT,
    "train.decay_every_epochs": FLOAT,
    "train.decay_factor": FLOAT,
    "train.loss": Choice("ohem", "weighted_ce"),
    "train.lovasz_weight": FLOAT,
    "train.ohem_top": FLOAT,
    "train.ohem_weight": FLOAT,
    "train.aux_weight": FLOAT,
    "train.hide_past_frames": FLOAT,
    "train.max_steps": INT,
    "train.log_every": INT,
    "train.checkpoint_every": INT,
    "train.eval_every_epochs": FLOAT,
    "train.val_frames": INT,
    "train.eval_every_steps": INT,
    "train.validate_start": BOOL,
    "train.collapse_ratio": FLOAT,
    "train.select_checkpoint": Choice("best", "last"),
    "train.keep_checkpoints": INT,
    "stage2.epochs": FLOAT,
    "stage2.batch_size": INT,
    "stage2.decay_every_epochs": FLOAT,
    "stage2.frozen_mode": Choice("train", "inference"),
    # Evaluation and the long-term voting.
    "eval.split": Choice("train", "val", "test"),
    "eval.tta": BOOL,
    "eval.raw_label": Choice("argmax3", "static_moving"),
    "eval.moving_threshold": FLOAT,
    "eval.feature_memory_reset": Choice("never", "sequence"),
    "eval.feature_memory_reset_every": INT,
    "eval.vote_frames": INT,
    "eval.vote_stores": Choice("raw", "refined"),
    "eval.voxel_size": Seq(FLOAT, 3),
    "eval.ibv_counts": Choice("raw", "voted"),
    "eval.dbscan_eps": FLOAT,
    "eval.dbscan_min_samples": INT,
    "eval.min_cluster_points": INT,
    "eval.box_bottom_raise": FLOAT,
    "eval.input_voxel": FLOAT,
    "eval.input_stride": INT,
}


def choices(key: str) -> tuple[str, ...]:
  """The allowed values of a string switch."""
  kind = SCHEMA[key]
  assert isinstance(kind, Choice), key
  return kind.values


def leaf_keys(config, prefix: str = "") -> dict[str, Any]:
  """{dotted key: value} of a ConfigDict's leaves (a group is a node with .items())."""
  out = {}
  for k, v in config.items():
    if hasattr(v, "items") and not isinstance(v, (str, bytes)):
      out.update(leaf_keys(v, f"{prefix}{k}."))
    else:
      out[prefix + k] = v
  return out


def problems(config) -> list[str]:
  """Every way `config` departs from the schema, a short phrase each."""
  leaves = leaf_keys(config)
  lost = sorted(set(SCHEMA) - set(leaves))
  out = [f"lacks config key(s) {', '.join(lost)} (start from configs/streammos_v.py's get_config())"] if lost else []
  out += [f"unknown key {k}" for k in sorted(set(leaves) - set(SCHEMA))]
  for key, kind in SCHEMA.items():
    if key in leaves:
      p = kind.problem(leaves[key])
      if p:
        out.append(f"{key}={leaves[key]!r}: {p}")
  return out


def validate(config, source: str):
  """One-line ConfigError naming `source`, the key, the value and what is allowed."""
  found = problems(config)
  if found:
    more = f" (and {len(found) - 1} more)" if len(found) > 1 else ""
    raise ConfigError(f"{source}: {found[0]}{more}")
  return config


def parse_value(key: str, text: str) -> Any:
  """A command line's `KEY=TEXT` value as the key's kind (ConfigError naming it when wrong)."""
  if key not in SCHEMA:
    raise ConfigError(f"unknown config key '{key}'")
  kind = SCHEMA[key]
  value = kind.parse(text)
  if isinstance(value, list):
    value = tuple(value)
  p = kind.problem(value)
  if p:
    raise ConfigError(p)
  return value
