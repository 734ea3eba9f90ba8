"""Maps the authors' StreamMOS state_dict (torch names, NCHW) onto this project's Flax variables.

The authors' module tree (networks/multi_view_encoder.py `CENet_Transformer`, models/StreamMOS.py
`AttNet`) against ours (streammos_jax/model):

| torch prefix | ours |
|---|---|
| point_pre.layer.{0,1} | point_encoder (BN 7, conv 7->C, BN; conv C->C, BN) |
| bev_net.header_bev.{0..3} | mve1/bev: DownSample_0, ACB_0, BasicBlock_0, BasicBlock_1 (+CA) |
| bev_net.header_rv.{0..2} | mve1/rv: DownSample_0, BasicBlock_0, BasicBlock_1 |
| bev_net.res1_bev.{0..4} / res1_rv.{0..3} | mve2/bev / mve2/rv |
| bev_net.res2.{0..5} | layer3 |
| bev_net.deformattn_module.deformattn_layers.{i} | fusion/layer{i} (cross_attn, norm1, linear1/2, norm2) |
| bev_net.query_embed.weight | memory_embedding |
| bev_net.conv_1 / conv_2 | decoder0(_bn) / decoder1(_bn) |
| bev_net.aux_head{1,2,3} | aux_x0 / aux_x1 / aux_mem |
| point_post.merge_layer + pred_layer | motion_head (Dense_0, BN_0, Dense_1, BN_1, Dense_2) |
| refine.bf_point_post + refine.bf_pred_layer | movable_head (stage 2) |

Conversions: conv (O, I, kh, kw) -> (kh, kw, I, O); 1x1 conv / Linear -> (I, O); BN weight/bias
-> scale/bias, running_mean/var -> batch_stats mean/var. The deformable offsets are (x, y) pairs
in torch and (row, col) = (y, x) here, so sampling_offsets' outputs are swapped pairwise.
"""
from __future__ import annotations

import dataclasses
import re
from typing import Any

import numpy as np

# Entries the authors' forward never reads (README of reference/authors-parity): skipped.
UNUSED = (r"\.num_batches_tracked$", r"^bev_net\.up[12]\.", r"\.self_attn\.", r"\.normx\.")
# Modules registered twice (header_bev[1] / res1_bev[1] are replaced after construction).
ALIASES = {"bev_net.header_unbalance_conv.": "bev_net.header_bev.1.",
           "bev_net.res1_unbalance_conv.": "bev_net.res1_bev.1."}


class ConversionError(ValueError):
  """A state dict that does not fit the configured network."""


@dataclasses.dataclass
class Report:
  """What the conversion did with each entry of the state dict."""
  mapped: int = 0
  skipped_unused: list = dataclasses.field(default_factory=list)
  aliases: list = dataclasses.field(default_factory=list)
  unknown: list = dataclasses.field(default_factory=list)
  stripped_prefix: str = ""

  def summary(self) -> str:
    return (f"{self.mapped} entries mapped, {len(self.aliases)} aliases (identical to their "
            f"originals) and {len(self.skipped_unused)} unused entries skipped, "
            f"{len(self.unknown)} unknown" + (f"; prefix {self.stripped_prefix!r} removed"
                                              if self.stripped_prefix else ""))


def _bn(prefix: str, ours: str) -> list[tuple[str, str, str]]:
  return [(f"{prefix}.weight", f"params/{ours}/scale", "vec"),
          (f"{prefix}.bias", f"params/{ours}/bias", "vec"),
          (f"{prefix}.running_mean", f"batch_stats/{ours}/mean", "vec"),
          (f"{prefix}.running_var", f"batch_stats/{ours}/var", "vec")]


def _conv(prefix: str, ours: str) -> list[tuple[str, str, str]]:
  return [(f"{prefix}.weight", f"params/{ours}/kernel", "conv")]


def _downsample(t: str, o: str):
  return (_conv(f"{t}.conv_branch.0", f"{o}/DownSample_0/Conv_0")
          + _bn(f"{t}.conv_branch.1", f"{o}/DownSample_0/BatchNorm_0")
          + _conv(f"{t}.pool_branch.0", f"{o}/DownSample_0/Conv_1")
          + _bn(f"{t}.pool_branch.1", f"{o}/DownSample_0/BatchNorm_1"))


def _basic(t: str, o: str, attention: bool):
  rules = (_conv(f"{t}.layer.0", f"{o}/Conv_0") + _bn(f"{t}.layer.1", f"{o}/BatchNorm_0")
           + _conv(f"{t}.layer.3", f"{o}/Conv_1") + _bn(f"{t}.layer.4", f"{o}/BatchNorm_1"))
  if attention:
    for i, j in ((1, 0), (3, 1)):
      rules += [(f"{t}.channel_att.cnet.{i}.weight", f"params/{o}/ChannelAttention_0/Dense_{j}/kernel", "conv"),
                (f"{t}.channel_att.cnet.{i}.bias", f"params/{o}/ChannelAttention_0/Dense_{j}/bias", "vec")]
  return rules


def _acb(t: str, o: str):
  return (_conv(f"{t}.layer7x3.0", f"{o}/ACB_0/conv_h/Conv_0") + _bn(f"{t}.layer7x3.1", f"{o}/ACB_0/conv_h/BatchNorm_0")
          + _conv(f"{t}.layer3x7.0", f"{o}/ACB_0/conv_v/Conv_0") + _bn(f"{t}.layer3x7.1", f"{o}/ACB_0/conv_v/BatchNorm_0")
          + _conv(f"{t}.layer3x3.0", f"{o}/ACB_0/Conv_0") + _bn(f"{t}.layer3x3.1", f"{o}/ACB_0/BatchNorm_0"))


def _stage(t: str, o: str, n_blocks: int, acb: bool):
  """DownSample, [ACB], n_blocks BasicBlocks, BasicBlock + CA: torch Sequential indices."""
  rules = _downsample(f"{t}.0", o)
  idx = 1
  if acb:
    rules += _acb(f"{t}.1", o)
    idx = 2
  for j in range(n_blocks + 1):
    rules += _basic(f"{t}.{idx + j}", f"{o}/BasicBlock_{j}", attention=(j == n_blocks))
  return rules


def _point_head(post: str, pred: str, o: str):
  return (_conv(f"{post}.merge_layer.0", f"{o}/Dense_0") + _bn(f"{post}.merge_layer.1", f"{o}/BatchNorm_0")
          + _conv(f"{post}.merge_layer.3", f"{o}/Dense_1") + _bn(f"{post}.merge_layer.4", f"{o}/BatchNorm_1")
          + _conv(f"{pred}.pred_layer.0", f"{o}/Dense_2")
          + [(f"{pred}.pred_layer.0.bias", f"params/{o}/Dense_2/bias", "vec")])


def rules(head2: bool, fusion_layers: int = 2) -> list[tuple[str, str, str]]:
  """(torch key, our 'collection/path', conversion kind) for every entry the forward uses."""
  r = (_bn("point_pre.layer.0.layer.0", "point_encoder/BatchNorm_0")
       + _conv("point_pre.layer.0.layer.1", "point_encoder/Dense_0")
       + _bn("point_pre.layer.0.layer.2", "point_encoder/BatchNorm_1")
       + _conv("point_pre.layer.1.layer.0", "point_encoder/Dense_1")
       + _bn("point_pre.layer.1.layer.1", "point_encoder/BatchNorm_2"))
  r += _stage("bev_net.header_bev", "mve1/bev", 1, acb=True)
  r += _stage("bev_net.header_rv", "mve1/rv", 1, acb=False)
  r += _stage("bev_net.res1_bev", "mve2/bev", 2, acb=True)
  r += _stage("bev_net.res1_rv", "mve2/rv", 2, acb=False)
  r += _stage("bev_net.res2", "layer3", 4, acb=False)
  for i in range(fusion_layers):
    t, o = f"bev_net.deformattn_module.deformattn_layers.{i}", f"fusion/layer{i}"
    for name, kind in (("sampling_offsets", "offsets"), ("attention_weights", "dense"),
                       ("value_proj", "dense"), ("output_proj", "dense")):
      r += [(f"{t}.cross_attn.{name}.weight", f"params/{o}/DeformAttn_0/{name}/kernel", kind),
            (f"{t}.cross_attn.{name}.bias", f"params/{o}/DeformAttn_0/{name}/bias",
             "offsets_bias" if kind == "offsets" else "vec")]
    for tn, on in (("norm1", "LayerNorm_0"), ("norm2", "LayerNorm_1")):
      r += [(f"{t}.{tn}.weight", f"params/{o}/{on}/scale", "vec"), (f"{t}.{tn}.bias", f"params/{o}/{on}/bias", "vec")]
    for tn, on in (("linear1", "Dense_1"), ("linear2", "Dense_0")):  # FFN_0: Dense_1 is the inner layer
      r += [(f"{t}.{tn}.weight", f"params/{o}/FFN_0/{on}/kernel", "dense"),
            (f"{t}.{tn}.bias", f"params/{o}/FFN_0/{on}/bias", "vec")]
  r += [("bev_net.query_embed.weight", "params/memory_embedding", "copy")]
  for i in (1, 2):
    r += _conv(f"bev_net.conv_{i}.conv", f"decoder{i - 1}") + _bn(f"bev_net.conv_{i}.bn", f"decoder{i - 1}_bn")
  for i, o in ((1, "aux_x0"), (2, "aux_x1"), (3, "aux_mem")):
    r += [(f"bev_net.aux_head{i}.weight", f"params/{o}/kernel", "conv"), (f"bev_net.aux_head{i}.bias", f"params/{o}/bias", "vec")]
  r += _point_head("point_post", "pred_layer", "motion_head")
  if head2:
    r += _point_head("refine.bf_point_post", "refine.bf_pred_layer", "movable_head")
  return r


def _convert(arr: np.ndarray, kind: str) -> np.ndarray:
  a = np.asarray(arr, np.float32)
  if kind == "conv":      # (O, I, kh, kw) -> (kh, kw, I, O)
    return np.transpose(a, (2, 3, 1, 0))
  if kind == "dense":
    return a.T
  if kind == "offsets":   # Linear (L*K*2, I): swap (x, y) output pairs to (row, col)
    return a.reshape(-1, 2, a.shape[1])[:, ::-1].reshape(a.shape).T
  if kind == "offsets_bias":
    return a.reshape(-1, 2)[:, ::-1].reshape(-1)
  return a


def strip_prefix(sd: dict[str, Any]) -> tuple[dict[str, Any], str]:
  """Removes DDP's 'module.' (or any common wrapper) prefix."""
  for p in ("module.", "model."):
    if sd and all(k.startswith(p) for k in sd):
      return {k[len(p):]: v for k, v in sd.items()}, p
  return sd, ""


def convert_state_dict(sd: dict[str, Any], expected: dict[str, Any], head2: bool,
                       fusion_layers: int = 2) -> tuple[dict[str, Any], Report]:
  """State dict -> {'params', 'batch_stats'} shaped like `expected` (shapes checked), + report."""
  sd, prefix = strip_prefix(dict(sd))
  report = Report(stripped_prefix=prefix)
  table = rules(head2, fusion_layers)
  used = {t for t, _, _ in table}
  for k in sd:
    if k in used:
      continue
    alias = next((a for a in ALIASES if k.startswith(a)), None)
    if alias is not None:
      original = ALIASES[alias] + k[len(alias):]
      if original in sd and not np.array_equal(np.asarray(sd[original]), np.asarray(sd[k])):
        raise ConversionError(f"{k}: differs from the entry it aliases ({original})")
      report.aliases.append(k)
    elif any(re.search(p, k) for p in UNUSED) or (not head2 and k.startswith("refine.")):
      report.skipped_unused.append(k)
    else:
      report.unknown.append(k)
  flat_expected = _flatten(expected)
  out: dict[str, np.ndarray] = {}
  for tkey, ours, kind in table:
    if tkey not in sd:
      alias = next((a for a, o in ALIASES.items() if tkey.startswith(o)), None)
      src = alias + tkey[len(ALIASES[alias]):] if alias else None
      if src is None or src not in sd:
        raise ConversionError(f"{tkey}: missing from the state dict (needed for {ours})")
      value = sd[src]
    else:
      value = sd[tkey]
    arr = _convert(value, kind)
    if ours not in flat_expected:
      raise ConversionError(f"{tkey}: the configured network has no {ours} (another config?)")
    want = tuple(flat_expected[ours].shape)
    if kind == "conv" and len(want) == 2 and arr.shape[:2] == (1, 1):
      arr = arr[0, 0]     # a 1x1 convolution that is a Dense layer here
    if arr.shape != want:
      raise ConversionError(f"{tkey}: shape {tuple(np.shape(value))} converts to {arr.shape}, "
                            f"the config's {ours} is {want} (another config?)")
    out[ours] = arr
    report.mapped += 1
  missing = sorted(set(flat_expected) - set(out))
  if missing:
    raise ConversionError(f"state dict has nothing for {len(missing)} variables, e.g. {missing[0]}")
  return _unflatten(out), report


def _flatten(tree: dict[str, Any], prefix: str = "") -> dict[str, Any]:
  out = {}
  for k, v in tree.items():
    path = f"{prefix}/{k}" if prefix else k
    if isinstance(v, dict) or hasattr(v, "items"):
      out.update(_flatten(dict(v), path))
    else:
      out[path] = v
  return out


def _unflatten(flat: dict[str, np.ndarray]) -> dict[str, Any]:
  out: dict[str, Any] = {}
  for path, v in flat.items():
    node = out
    parts = path.split("/")
    for p in parts[:-1]:
      node = node.setdefault(p, {})
    node[parts[-1]] = v
  return out
