"""Memory research (docs/RESULTS.md, "Does the memory work?"): the swap and attention probes
(known answers), the two training switches (hidden past frames, the memory-prediction head) and
the controlled-training table."""
from __future__ import annotations

import json
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from helpers import tiny_train_config
from streammos_jax.data.dataset import SemanticKittiSequences
from streammos_jax.data.frames import kitti_frames
from streammos_jax.experiments import memory_study, memory_swap
from streammos_jax.experiments.variants import Variant
from streammos_jax.model import streammos as model
from streammos_jax.training import losses, train_step


def _counter_step(variables, memory, batch):
  """A fake network whose memory counts frames and whose label is the count's parity: every point
  moving when the memory entering the frame is odd, static when even."""
  p = batch["valid_BxFxP"].shape[2]
  odd = (memory[0, 0, 0] % 2) == 1
  probs = jnp.where(odd, jnp.array([0.0, 0.0, 1.0]), jnp.array([0.0, 1.0, 0.0]))
  return jnp.broadcast_to(probs, (p, 3)), None, memory + 1.0


def test_swap_probe_known_answer(tiny_root, tiny_config):
  """Memory entering frame t of the carried stream = t, so a frame's label flips exactly where the
  replacement memory's parity differs from t's: reset (0) at odd t; stale_1 (t-1) at every t >= 1;
  stale_2 (t-2, 0 before) at t = 1 only; other_seq (the donor's position t, cycled) where the donor
  is shorter (00 has 6 frames, its donor 01 has 5: frame 5 gets the donor's 0)."""
  c = tiny_config
  emb = jnp.zeros(((c.grid.bev_size // 8) ** 2, c.model.widths[2]))
  variables = {"params": {"memory_embedding": emb}, "batch_stats": {}}
  res = memory_swap.swap_probe(c, variables, tiny_root, ["00", "01"], stale_ks=(1, 2), step_fn=_counter_step)
  sizes = {s: [f.points_Nx4.shape[0] for f in kitti_frames(tiny_root, [s])] for s in ("00", "01")}
  total = sum(map(sum, sizes.values()))
  moving = sum(n for s in sizes for t, n in enumerate(sizes[s]) if t % 2)

  def share(frames_of):
    return sum(n for s in sizes for t, n in enumerate(sizes[s]) if t in frames_of(s)) / total

  m = res["modes"]
  assert set(m) == {"carried", "reset", "stale_1", "stale_2", "other_seq"}
  assert m["carried"]["flip"] == 0.0
  assert m["reset"]["flip"] == pytest.approx(share(lambda s: {1, 3, 5}))
  assert m["reset"]["flip_moving"] == 1.0
  assert m["stale_1"]["flip"] == pytest.approx(share(lambda s: set(range(1, 6))))
  assert m["stale_2"]["flip"] == pytest.approx(share(lambda s: {1}))
  assert m["stale_2"]["flip_moving"] == pytest.approx(sum(sizes[s][1] for s in sizes) / moving)
  assert m["other_seq"]["flip"] == pytest.approx(share(lambda s: {5} if s == "00" else set()))
  assert res["donors"] == {"00": "01", "01": "00"}
  # IoU: the reset stream predicts everything static, so it finds no moving point at all.
  assert m["reset"]["raw"] == 0.0


def _init(c):
  return jax.jit(lambda r: model.init_variables(c, r, model.example_window(c)))(jax.random.PRNGKey(0))


@pytest.fixture()
def tiny_variables(tiny_config):
  return tiny_config, _init(tiny_config)


def _windows(tiny_root, c, n=2):
  ds = SemanticKittiSequences(tiny_root, ["00"], c)
  return [ds.window("00", i, mode="eval") for i in ds.sequence_frames("00")[:n]]


@pytest.mark.slow
def test_attention_probe_known_answer(tiny_root, tiny_variables):
  """Layer 0's sampling locations are ref + query @ W_off + b: replacing the query moves them by
  exactly (delta query) @ W_off, whatever the value map."""
  c, v = tiny_variables
  params = jax.tree_util.tree_map(lambda x: x, v["params"])
  lay = params["fusion"]["layer0"]["DeformAttn_0"]
  w_off = np.asarray(jax.random.normal(jax.random.PRNGKey(1), lay["sampling_offsets"]["kernel"].shape)) * 0.3
  lay["sampling_offsets"]["kernel"] = jnp.asarray(w_off)
  variables = {"params": params, "batch_stats": v["batch_stats"]}
  ws = _windows(tiny_root, c)
  m1 = model.initial_memory(params, c, 1)
  m2 = m1 + jax.random.normal(jax.random.PRNGKey(2), m1.shape)
  res = memory_swap.attention_probe(c, variables, ws, {"carried": [m1, m1], "other": [m2, m2], "same": [m1, m1]})
  heads, points = c.model.heads, c.model.sample_points
  d = (np.asarray(m2 - m1)[0] @ w_off).reshape(-1, heads, points, 2)
  assert res["replaced"]["other"]["loc_px"][0] == pytest.approx(float(np.linalg.norm(d, axis=-1).mean()), rel=1e-4)
  assert res["replaced"]["other"]["mem_in_rel"] > 0.1
  same = res["replaced"]["same"]
  assert same["loc_px"] == {0: 0.0, 1: 0.0} and same["attn_tv"] == {0: 0.0, 1: 0.0}
  assert same["h_rel"] == 0.0 and same["label_flip"] == 0.0
  assert res["update_over_query"][0] > 0
  md = memory_swap.format_markdown(None, res)
  assert "| other |" in md and "layer 1 attn TV" in md


def test_attention_probe_needs_deformable_fusion(tiny_root, tiny_config):
  c = tiny_config.copy_and_resolve_references()
  c.model.fusion = "none"
  with pytest.raises(ValueError, match="no deformable layers"):
    memory_swap.attention_probe(c, {"params": {}}, [], {"carried": []})


def test_hide_past_frames():
  valid = np.ones((8, 3, 3, 5), bool)
  batch = {"valid_BxTxFxP": jnp.asarray(valid), "mos_BxTxP": jnp.zeros((8, 3, 5))}
  none = train_step.hide_past_frames(batch, 0.0, jax.random.PRNGKey(0))
  assert np.array_equal(np.asarray(none["valid_BxTxFxP"]), valid)
  out = np.asarray(train_step.hide_past_frames(batch, 1.0, jax.random.PRNGKey(0))["valid_BxTxFxP"])
  assert out[:, :, 0].all() and not out[:, :, 1:].any()      # the current frames are always kept
  half = np.asarray(train_step.hide_past_frames(batch, 0.5, jax.random.PRNGKey(3))["valid_BxTxFxP"])
  hidden = ~half[:, :, 1:].any(axis=(1, 2, 3))
  assert half[:, :, 1:].all(axis=(1, 2, 3))[~hidden].all()  # a run is hidden whole or not at all
  assert 0 < hidden.sum() < 8


@pytest.mark.slow
def test_memory_prediction_head(tiny_root, tiny_config):
  """model.aux_mem_next adds a 4th aux head on the memory entering the frame; its loss reaches
  that memory (and without the switch the parameters are the authors' set)."""
  c = tiny_config.copy_and_resolve_references()
  c.model.aux_mem_next = True
  v = _init(c)
  assert "aux_mem_next" in v["params"]
  assert "aux_mem_next" not in model.abstract_variables(tiny_config)["params"]
  ds = SemanticKittiSequences(tiny_root, ["00"], c)
  w = ds.window("00", ds.sequence_frames("00")[2], mode="eval")
  batch = {"feats_BxFxPx7": w["feats_FxPx7"][None], "valid_BxFxP": w["valid_FxP"][None],
           "mos_BxP": w["mos_P"][None]}
  mem0 = model.initial_memory(v["params"], c, 1) + 0.1

  def part(mem):
    out, _, _ = model.stream_step(c, v["params"], v["batch_stats"], mem, batch, train=False)
    assert out["aux_Bx3xHxWx3"].shape[1] == 4
    _, parts = losses.stage1_loss(out, batch, c.train)
    return parts["aux_mem_next"]

  loss, g = jax.jit(jax.value_and_grad(part))(mem0)
  assert np.isfinite(float(loss)) and float(jnp.abs(g).sum()) > 0


def test_memory_study_row(tiny_root, stage1_workdir, tmp_path):
  """One row end to end on the session's trained tiny network (its train summary in place, so the
  row is not retrained): scored carried and reset on val and test, result.json and the table
  written; a second call reads the row back."""
  import shutil
  base = tiny_train_config(tiny_root, max_steps=2)
  model_dir = tmp_path / "base"
  shutil.copytree(stage1_workdir, model_dir)
  shutil.copy(model_dir / "summary.json", model_dir / "train_stage1.json")
  rows = (Variant("base", (), report="raw", paper_note="the tiny recipe"),)
  summary = memory_study.run_study(base, str(tmp_path), progress=False, memory_root=None, variants=rows)
  (r,) = summary["rows"]
  assert r["name"] == "base" and r["train_steps"] == 2
  assert set(r["scores"]) == {"val_carried", "val_reset", "test_carried", "test_reset"}
  for key, score in r["scores"].items():
    assert 0.0 <= score["raw"] <= 1.0 and 0.0 <= score["V"] <= 1.0, key
  md = open(os.path.join(tmp_path, "memory.md")).read()
  assert "| base |" in md and "reset cost" in md and "the tiny recipe" in md
  again = memory_study.run_row(base, str(tmp_path), rows[0], progress=False, memory_root=None)
  assert again == json.load(open(model_dir / "result.json"))


def test_memory_study_evaluations(tmp_path):
  from configs import small
  c = small.get_config()
  assert [e[0] for e in memory_study.evaluations(c, None)] == ["val", "test"]
  mem = tmp_path / "synthetic_memory"
  assert [e[0] for e in memory_study.evaluations(c, str(mem))] == ["val", "test"]   # not generated
  (mem / "sequences").mkdir(parents=True)
  assert memory_study.evaluations(c, str(mem))[-1] == ("memsim_test", str(mem), "test")
  c.data.root = str(mem)
  std = tmp_path / "synthetic"
  (std / "sequences").mkdir(parents=True)
  assert memory_study.evaluations(c, str(mem), str(std))[-1] == ("std_test", str(std), "test")
