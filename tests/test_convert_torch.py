"""The authors' checkpoints as workdirs: .pth reading without torch, prefixes, aliases, stage 2, CLI.

Uses the paper config's shapes (eval_shape only, nothing compiled) and the authors' reference
state dict (their names come from their file), so the tests that need it skip without ../shared.
"""
from __future__ import annotations

import os
import pickle
import zipfile

import numpy as np
import pytest

from streammos_jax.convert_torch import (ConversionError, PthError, convert, load_state_dict,
                                         write_workdir)
from streammos_jax.convert_torch.pth_reader import read_pth, write_pth

from conftest import SHARED

REF = os.environ.get("STREAMMOS_AUTHORS_PARITY") or os.path.join(
    SHARED, "reference", "authors-parity")   # $STREAMMOS_SHARED, ../shared if unset
needs_ref = pytest.mark.skipif(not os.path.isfile(os.path.join(REF, "state_dict_stage1.npz")),
                               reason=f"authors' state dict not found at {REF} (../shared absent)")


@pytest.fixture(scope="module")
def paper_config():
  from configs import streammos_v
  return streammos_v.get_config()


@pytest.fixture(scope="module")
def authors_sd():
  return load_state_dict(os.path.join(REF, "state_dict_stage1.npz"))


def test_pth_round_trip_keeps_dtypes_shapes_and_scalars(tmp_path):
  sd = {"a.weight": np.arange(24, dtype=np.float32).reshape(2, 3, 4),
        "a.num_batches_tracked": np.array(7, np.int64), "b": np.ones((1, 1, 1, 5), np.float64)}
  path = str(tmp_path / "x.pth")
  write_pth(path, sd)
  assert zipfile.is_zipfile(path)
  out = read_pth(path)
  assert list(out) == list(sd)
  for k, v in sd.items():
    assert out[k].dtype == v.dtype and out[k].shape == v.shape
    np.testing.assert_array_equal(out[k], v)


def test_pth_reader_refuses_code_and_bad_files(tmp_path):
  evil = tmp_path / "evil.pth"
  with zipfile.ZipFile(evil, "w") as z:   # a pickle that would call os.system
    z.writestr("archive/data.pkl", pickle.dumps(os.system, protocol=2))
  with pytest.raises(PthError, match="refuses to unpickle"):
    read_pth(str(evil))
  (tmp_path / "old.pth").write_bytes(b"\x80\x02legacy")
  with pytest.raises(PthError, match="not a zip-format"):
    read_pth(str(tmp_path / "old.pth"))
  with pytest.raises(ConversionError, match="not found"):
    load_state_dict(str(tmp_path / "missing.pth"))


@needs_ref
def test_ddp_pth_with_wrapper_converts_like_the_npz(tmp_path, paper_config, authors_sd):
  path = str(tmp_path / "ddp.pth")
  write_pth(path, {"module." + k: v for k, v in authors_sd.items()})
  sd = load_state_dict(path)
  a, rep_a = convert(sd, paper_config, stage=1)
  b, rep_b = convert(authors_sd, paper_config, stage=1)
  assert rep_a.stripped_prefix == "module." and rep_b.stripped_prefix == ""
  assert rep_a.mapped == rep_b.mapped == 325 and len(rep_a.aliases) == 36
  assert any(".self_attn." in k for k in rep_a.skipped_unused) and not rep_a.unknown
  import jax
  for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)):
    np.testing.assert_array_equal(x, y)
  # Offsets: torch (x, y) pairs become (row, col).
  w = authors_sd["bev_net.deformattn_module.deformattn_layers.0.cross_attn.sampling_offsets.weight"]
  ours = a["params"]["fusion"]["layer0"]["DeformAttn_0"]["sampling_offsets"]["kernel"]
  np.testing.assert_array_equal(ours[:, 0], w[1])
  np.testing.assert_array_equal(ours[:, 1], w[0])


@needs_ref
def test_stage2_maps_refine_to_the_movable_head(paper_config, authors_sd):
  rng = np.random.default_rng(0)
  sd = dict(authors_sd)
  for k, v in list(authors_sd.items()):
    if k.startswith(("point_post.", "pred_layer.")):
      sd["refine.bf_" + k] = rng.normal(size=v.shape).astype(v.dtype)
  variables, report = convert(sd, paper_config, stage=2)
  head = variables["params"]["movable_head"]
  w = sd["refine.bf_pred_layer.pred_layer.0.weight"][:, :, 0, 0].T
  np.testing.assert_array_equal(head["Dense_2"]["kernel"], w)
  assert report.mapped == 325 + 12   # 2 convs, 2 BN (4 entries each), the classifier weight and bias
  with pytest.raises(ConversionError, match="refine.bf_point_post.merge_layer.0.weight: missing"):
    convert(authors_sd, paper_config, stage=2)


@needs_ref
def test_wrong_shapes_and_other_configs_are_one_line_errors(paper_config, authors_sd):
  from configs import small
  with pytest.raises(ConversionError, match=r"^point_pre\.layer\.0\.layer\.1\.weight: shape \(64, 7, 1, 1\)"):
    convert(authors_sd, small.get_config(), stage=1)
  sd = dict(authors_sd)
  del sd["bev_net.query_embed.weight"]
  with pytest.raises(ConversionError, match="query_embed.weight: missing"):
    convert(sd, paper_config, stage=1)


@needs_ref
def test_cli_writes_a_workdir_that_evaluation_loads(tmp_path, paper_config):
  from streammos_jax.convert_torch.__main__ import main
  from streammos_jax.checkpoint.loading import load_model
  out = str(tmp_path / "authors")
  assert main(["--state-dict", os.path.join(REF, "state_dict_stage1.npz"), "--stage", "1",
               "--out", out]) == 0
  config, variables, stage, step_dir = load_model(out)
  assert stage == 1 and config.model.grid_align_corners and config.eval.tta
  emb = variables["params"]["memory_embedding"]
  np.testing.assert_array_equal(emb, load_state_dict(os.path.join(REF, "state_dict_stage1.npz"))[
      "bev_net.query_embed.weight"])
  # A second conversion into the same workdir is refused and leaves the first intact.
  assert main(["--state-dict", os.path.join(REF, "state_dict_stage1.npz"), "--stage", "1",
               "--out", out]) == 2
  assert os.path.isdir(step_dir)
