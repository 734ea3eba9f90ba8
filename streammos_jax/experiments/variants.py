"""The paper's ablation tables as data: each variant is config overrides, not code.

A variant names the overrides it applies to the base config (`config.apply_overrides` strings), whether
it needs stage 2 (head 2 + instance voting), which evaluation output it reports, and the paper's
SemanticKITTI val moving IoU (SPEC 8; None where the paper gives only an ordering, see `paper_note`).

Reported outputs: 'raw' (network), 'V' (voxel voting, StreamMOS-V), 'VI' (voxel + instance voting,
StreamMOS-VI), 'I' (instance voting on the raw labels without voxel voting: the component table's
"+IBV instead"; computed by the runner, see runner.instance_only_tap).

Variants whose overrides differ only in the `eval` group train the same network: the runner trains
it once and reuses it (e.g. every voting-window variant, component +MVE and +VBV, the default rows
of the multi-view / fusion / frames / BEV / run-length tables).

BEV size: the paper's 512 x 512 over a 100 m crop (0.195 m cells) is our small config's 128 x 128
over 64 m (0.5 m cells); 64 / 128 / 192 here stand for coarser / the paper's best / finer. The
voting voxel stays at the config's 0.5 m for all three, so only the network's grid changes.
"""
from __future__ import annotations

import dataclasses

OUTPUTS = ("raw", "V", "VI", "I")


@dataclasses.dataclass(frozen=True)
class Variant:
  """One row of a table."""
  name: str
  overrides: tuple[str, ...]
  report: str = "V"                 # raw | V | VI | I
  stage2: bool = False
  paper_iou: float | None = None    # SemanticKITTI val moving IoU (%), SPEC 8
  paper_note: str = ""
  kind: str = "network"             # network | baseline (the non-learned distance baseline)
  default: bool = False             # the table's full-model row (the reference for eval-only tables)

  def __post_init__(self):
    if self.report not in OUTPUTS:
      raise ValueError(f"variant {self.name}: report must be one of {OUTPUTS}, got {self.report!r}")
    if self.report in ("VI", "I") and not self.stage2:
      raise ValueError(f"variant {self.name}: report {self.report} needs stage2=True")


_BEV_ONLY = ("model.views=bev", "model.acb=False")

COMPONENT = (
    Variant("baseline", (), report="V", kind="baseline",
            paper_note="non-learned distance baseline (ours; not in the paper)"),
    Variant("a1", ("model.fusion=none",) + _BEV_ONLY, report="raw", paper_iou=67.1,
            paper_note="A1: no TF, no MVE (BEV only), no voting"),
    Variant("tf", ("model.fusion=deform",) + _BEV_ONLY, report="raw", paper_iou=73.2,
            paper_note="+TF (deformable temporal fusion)"),
    Variant("mve", (), report="raw", paper_iou=77.1, paper_note="+MVE (series + ACB)"),
    Variant("vbv", (), report="V", paper_iou=78.3, default=True, paper_note="+VBV = StreamMOS-V"),
    Variant("ibv", (), report="I", stage2=True, paper_iou=81.3, paper_note="+IBV instead of VBV"),
    Variant("vbv_ibv", (), report="VI", stage2=True, paper_iou=81.6,
            paper_note="+VBV +IBV = StreamMOS-VI"),
)

MULTIVIEW = (
    Variant("rv", ("model.views=rv", "model.acb=False"), paper_iou=70.3, paper_note="RV only"),
    Variant("bev", _BEV_ONLY, paper_iou=74.2, paper_note="BEV only"),
    Variant("series", ("model.views=series", "model.acb=False"), paper_iou=77.5,
            paper_note="BEV + RV in series"),
    Variant("parallel", ("model.views=parallel", "model.acb=False"), paper_iou=74.8,
            paper_note="BEV + RV in parallel"),
    Variant("series_acb", (), paper_iou=78.3, default=True, paper_note="series + ACB (StreamMOS-V)"),
)

FUSION = (
    Variant("none", ("model.fusion=none",), paper_iou=72.1, paper_note="no temporal fusion"),
    Variant("cross_attn", ("model.fusion=cross_attn",), paper_iou=73.0, paper_note="cross-attention"),
    Variant("concat", ("model.fusion=concat",), paper_iou=74.8, paper_note="concatenation"),
    Variant("add", ("model.fusion=add",), paper_iou=75.6, paper_note="addition"),
    Variant("deform", (), paper_iou=78.3, default=True, paper_note="deformable attention (StreamMOS-V)"),
)

VOTING = tuple(
    Variant(f"m{m}", (f"eval.vote_frames={m}",), default=(m == 8),
            paper_note={0: "no long-term memory", 8: "paper's M (gains up to 8, little after)"}.get(m, ""))
    for m in (0, 2, 4, 8, 12))

FRAMES = tuple(
    Variant(f"frames{n + 1}", (f"data.num_past_frames={n}",), default=(n == 2),
            paper_note="paper: 3 frames best" if n == 2 else f"N = {n} past frames")
    for n in (0, 1, 2, 4))

BEV = tuple(
    Variant(f"bev{s}", (f"grid.bev_size={s}",), default=(s == 128),
            paper_note={64: "1.0 m cells (coarser)", 128: "0.5 m cells = the paper's 512 (best there)",
                        192: "0.33 m cells (finer)"}[s])
    for s in (64, 128, 192))

RUNLENGTH = tuple(
    Variant(f"t{t}", (f"data.run_length={t}",), default=(t == 3),
            paper_note="released code's T = 3" if t == 3 else f"T = {t} windows per sample")
    for t in (1, 2, 3, 5, 8))

TABLES: dict[str, tuple[Variant, ...]] = {
    "component": COMPONENT, "multiview": MULTIVIEW, "fusion": FUSION, "voting": VOTING,
    "frames": FRAMES, "bev": BEV, "runlength": RUNLENGTH,
}

# Tables whose variants change only the evaluation (one trained network for all rows).
EVAL_ONLY = ("voting",)


def table(name: str) -> tuple[Variant, ...]:
  """The variants of a table; ValueError naming the tables for an unknown one."""
  if name not in TABLES:
    raise ValueError(f"unknown table {name!r}; one of: {', '.join(TABLES)}")
  return TABLES[name]


def select(variants: tuple[Variant, ...], names: list[str] | None) -> tuple[Variant, ...]:
  """The variants named in `names` (all when None), in table order."""
  if not names:
    return variants
  known = {v.name for v in variants}
  bad = [n for n in names if n not in known]
  if bad:
    raise ValueError(f"unknown variant(s) {', '.join(bad)}; this table has: {', '.join(sorted(known))}")
  return tuple(v for v in variants if v.name in names)
