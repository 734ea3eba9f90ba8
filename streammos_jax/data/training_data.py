"""What one training stage reads: the sequences a folder has, the frame list, a second data set mixed in.

A SemanticKITTI folder may hold only part of the benchmark (`../shared/data/semantickitti-train`
has 6 of its 10 training sequences, 10 scans each). `open_training_data` keeps the configured
sequences the folder has and says in one line which it lacks (`data.missing_sequences = "warn"`;
"error" stops instead), says how many frames of the authors' stage-1 list the folder holds, and,
with `data.mix_fraction > 0`, mixes the runs of a second folder (`data.mix_root`, e.g. the
simulator next to real scans) into every epoch at that fraction (`MixedRuns`).
"""
from __future__ import annotations

import dataclasses
import os

import numpy as np

from streammos_jax.data import frame_list, kitti_io, label_maps
from streammos_jax.data.dataset import SemanticKittiSequences

@dataclasses.dataclass
class ValidationSet:
  """Frames of `root/sequences/<seq>` validated in training under metric names `<prefix>_...`."""
  prefix: str          # "val" (selects the best checkpoint, train.select_checkpoint) | "watch" (reported only)
  root: str
  sequences: tuple[str, ...]
  max_frames: int = -1


@dataclasses.dataclass
class TrainingData:
  train: "SemanticKittiSequences | MixedRuns"
  val: SemanticKittiSequences | None      # None: no validation sequence in the folder
  lines: list[str]                        # one-line reports for the log
  validation_sets: list[ValidationSet] = dataclasses.field(default_factory=list)


class MixedRuns:
  """The training runs of `primary` with those of `mix` making up `mix_fraction` of every epoch.

  An epoch holds E = max(n_mix / f, n_primary / (1 - f)) samples, round(E * f) of them from `mix`:
  the larger side's runs once each, the smaller side's cycled (every repeat gets its own
  augmentation draw, as the loader seeds each position of an epoch apart). So E depends only on
  the larger side: with the simulator as the larger side, the epoch and the learning-rate
  schedule stay the same whatever the number of real scans (the learning curve relies on it).
  """

  def __init__(self, primary, mix, mix_fraction: float):
    f = float(mix_fraction)
    if not 0.0 < f < 1.0:
      raise ValueError(f"data.mix_fraction={mix_fraction!r}; expected 0 < fraction < 1 (0: no mix)")
    self.primary, self.mix, self.mix_fraction = primary, mix, f
    self.data_cfg = primary.data_cfg
    n_p, n_m = primary.num_train_samples, mix.num_train_samples
    if n_p == 0 or n_m == 0:
      raise ValueError("MixedRuns: both data sets need training runs "
                       f"(primary {n_p}, mix {n_m})")
    total = int(np.ceil(max(n_m / f, n_p / (1.0 - f))))
    self.num_mix = int(round(total * f))
    self.num_primary = total - self.num_mix

  @property
  def num_train_samples(self) -> int:
    return self.num_primary + self.num_mix

  def source_of(self, i: int) -> tuple[str, int]:
    """('primary' | 'mix', run index) of sample i."""
    if i < self.num_primary:
      return "primary", i % self.primary.num_train_samples
    return "mix", (i - self.num_primary) % self.mix.num_train_samples

  def train_sample(self, i: int, rng: np.random.Generator) -> dict:
    which, j = self.source_of(int(i))
    return (self.primary if which == "primary" else self.mix).train_sample(j, rng)


def mix_fraction(config) -> float:
  """`data.mix_fraction`: the share of every epoch's samples from `data.mix_root` (0: no mix)."""
  return float(config.data.mix_fraction)


def training_roots(config) -> list[str]:
  """The folders training reads: `data.root`, `data.mix_root` when a mix is configured, and
  `data.watch_root` when set."""
  roots = [config.data.root] + ([config.data.mix_root] if mix_fraction(config) > 0 else [])
  watch = config.data.watch_root
  return roots + ([watch] if watch and watch not in roots else [])


def split_root(config, split: str) -> str:
  """The folder of a split's sequences: `data.val_root` for val and test when set (configs/kitti_real.py
  trains on real scans and validates on the simulator), else `data.root`."""
  if split in ("val", "test") and config.data.val_root:
    return config.data.val_root
  return config.data.root


def _with_root(config, root: str):
  """A copy of `config` reading `root`."""
  c = config.copy_and_resolve_references()
  with c.unlocked():
    c.data.root = root
  return c


def present_sequences(root: str, sequences, what: str, policy: str) -> tuple[list[str], str | None]:
  """The `sequences` that `root/sequences/` holds, and a line naming the absent ones (or None)."""
  seqs = [str(s) for s in sequences]
  have = [s for s in seqs if os.path.isdir(os.path.join(root, "sequences", s))]
  absent = [s for s in seqs if s not in have]
  if not absent:
    return have, None
  if policy == "error" or (not have and what in ("train", "mix")):
    raise kitti_io.DataError(
        f"{os.path.join(root, 'sequences')}: {what} sequence(s) {', '.join(absent)} not found"
        + ("" if have else " (none of data." + f"{what}_sequences is there)"))
  return have, (f"{os.path.join(root, 'sequences')}: {what} sequence(s) {', '.join(absent)} not found"
                + (f"; using {', '.join(have)}" if have else ""))


def _frame_list_line(config, runs: dict[str, set[int]], ds: SemanticKittiSequences) -> str:
  listed = sum(len(v) for v in runs.values())
  held = sum(len(runs.get(s, set()) & set(ds.sequence_frames(s))) for s in ds.sequences)
  return (f"data.train_frame_list={config.data.train_frame_list!r}: {listed:,} frames listed, {held} of "
          f"them in {config.data.root} ({', '.join(ds.sequences)}); {ds.num_train_samples} training runs "
          "end on one")


def first_moving_frame(ds: SemanticKittiSequences) -> tuple[str, int] | None:
  """The first labelled frame of `ds` holding a moving point (labels 252-259), or None."""
  for seq, idx in ds.frames:
    raw = ds.raw_labels(seq, idx)
    if raw is not None and (label_maps.mos_lut(raw) == 2).any():
      return seq, idx
  return None


def _check_split(data, train_seqs: list[str], val_seqs: list[str], val_root: str,
                 selects: bool = True) -> None:
  """A validation sequence that is also trained on defeats the split when it chooses the
  checkpoint (`train.select_checkpoint` 'best'): one line. With 'last' it is only watched."""
  same_root = os.path.abspath(val_root) == os.path.abspath(data.root)
  both = sorted(set(train_seqs) & set(val_seqs)) if same_root else []
  if both and selects:
    raise kitti_io.DataError(f"{os.path.join(data.root, 'sequences')}: sequence(s) {', '.join(both)} "
                             "are in both data.train_sequences and data.val_sequences (a held-out split "
                             "must not train on its validation scans; train.select_checkpoint='last' "
                             "only watches them)")


def validation_sets(config, val_root: str, val_seqs: list[str], policy: str) -> tuple[list, list[str]]:
  """The selection set and the watched set (`data.watch_*`) of in-training validation."""
  sets, lines = [], []
  if val_seqs:
    sets.append(ValidationSet("val", val_root, tuple(val_seqs), int(config.train.val_frames)))
  watch = config.data.watch_root
  if watch:
    seqs, line = present_sequences(watch, config.data.watch_sequences, "watch", policy)
    lines += [line] if line else []
    if seqs:
      sets.append(ValidationSet("watch", watch, tuple(seqs), int(config.train.val_frames)))
  for s in sets:
    chooses = s.prefix == "val" and selects_best(config)
    lines.append(f"validation '{s.prefix}': {s.root} ({', '.join(s.sequences)})"
                 + (" selects the best checkpoint" if chooses else ", reported only")
                 + ("; the last checkpoint is the one used" if s.prefix == "val" and not chooses else ""))
  return sets, lines


def open_training_data(config, stage: int) -> TrainingData:
  """The stage's training runs and validation frames, with what was left out said in `lines`."""
  data = config.data
  policy = str(data.missing_sequences)
  lines = []
  seqs, line = present_sequences(data.root, data.train_sequences, "train", policy)
  lines += [line] if line else []
  runs = frame_list.train_frames(config) if stage == 1 else None
  train = SemanticKittiSequences(data.root, seqs, config, run_frames=runs)
  if data.require_movers and first_moving_frame(train) is None:
    n = sum(train.has_labels(*f) for f in train.frames)
    raise kitti_io.DataError(
        f"{os.path.join(data.root, 'sequences')}: the training sequences {', '.join(seqs)} hold no moving "
        f"point in their {n} labelled scans (labels 252-259): nothing to learn motion from (add "
        "sequences with movers, or set data.require_movers=False to train on copy-paste alone)")
  if runs is not None:
    lines.append(_frame_list_line(config, runs, train))
    if train.num_train_samples == 0:
      raise kitti_io.DataError(f"{data.root}: no training run ends on a frame of data.train_frame_list "
                               f"({config.data.train_frame_list!r}); use data.train_frame_list='all'")
  fraction = mix_fraction(config)
  if fraction > 0:
    mix_seqs, line = present_sequences(data.mix_root, data.mix_sequences, "mix", policy)
    lines += [line] if line else []
    mix = SemanticKittiSequences(data.mix_root, mix_seqs, _with_root(config, data.mix_root))
    mixed = MixedRuns(train, mix, fraction)
    lines.append(f"training mix: {mixed.num_primary} samples an epoch from {data.root} "
                 f"({train.num_train_samples} runs), {mixed.num_mix} from {data.mix_root} "
                 f"({mixed.mix.num_train_samples} runs)")
    train = mixed
  val_root = split_root(config, "val")
  val_seqs, line = present_sequences(val_root, data.val_sequences, "val", policy)
  _check_split(data, seqs, val_seqs, val_root, selects_best(config))
  val = None
  if val_seqs:
    val = SemanticKittiSequences(val_root, val_seqs, _with_root(config, val_root))
  else:
    line = (line or f"{val_root}: no data.val_sequences") + (
        "; in-training validation is skipped and the latest checkpoint is the one used")
  lines += [line] if line else []
  sets, set_lines = validation_sets(config, val_root, val_seqs, policy)
  train_bank_check(train, config)
  return TrainingData(train, val, lines + set_lines, sets)


def selects_best(config) -> bool:
  """Whether the val set chooses the checkpoint (`train.select_checkpoint`), else the last step's."""
  return config.train.select_checkpoint == "best"


def train_bank_check(train, config) -> None:
  """An instance bank folder (`data.augment.instance_bank`) is read now: a bad one stops here, in
  one line, before any step."""
  if config.data.augment.instance_bank and config.data.augment.copy_paste_max > 0:
    primary = train.primary if isinstance(train, MixedRuns) else train
    primary.object_bank   # builds (and checks) the bank once
