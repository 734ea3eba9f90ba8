"""Experiment runner (two tiny variants, resume by skipping) and the memory gradient probe."""
from __future__ import annotations

import glob
import json
import math
import os

import jax
import numpy as np
import pytest

from helpers import tiny_train_config
from streammos_jax.data.dataset import SemanticKittiSequences
from streammos_jax.experiments import memory_probe, runner, variants
from streammos_jax.experiments.variants import Variant

# Same network, different seeds: the second training hits the compilation cache.
TWO = (Variant("seed0", ("seed=0",), report="V", paper_iou=78.3, default=True),
       Variant("seed1", ("seed=1",), report="raw"))


@pytest.fixture(scope="module")
def table_run(tiny_root, tmp_path_factory):
  workdir = str(tmp_path_factory.mktemp("experiments"))
  base = tiny_train_config(tiny_root, max_steps=1)
  summary = runner.run_table(base, workdir, "smoke", variants=TWO, progress=False)
  return base, workdir, summary


@pytest.mark.slow
def test_runner_writes_both_rows(table_run):
  _, workdir, summary = table_run
  out = os.path.join(workdir, "smoke")
  data = json.load(open(os.path.join(out, "results.json")))
  assert [r["variant"] for r in data["rows"]] == ["seed0", "seed1"]
  for r in data["rows"]:
    assert r["train_steps"] == {"1": 1}
    assert math.isfinite(r["iou_reported"]) and 0.0 <= r["iou_reported"] <= 1.0
    assert math.isfinite(r["train_wall_s"]) and r["train_wall_s"] > 0
    assert math.isfinite(r["ms_per_frame"])
    assert {"raw", "V"} <= set(r["iou"])
  assert data["rows"][0]["iou_reported"] == data["rows"][0]["iou"]["V"]
  assert data["rows"][1]["iou_reported"] == data["rows"][1]["iou"]["raw"]
  assert data["rows"][0]["model_dir"] != data["rows"][1]["model_dir"]   # two trainings
  md = open(os.path.join(out, "results.md")).read()
  assert "| seed0 | 78.3 |" in md and "| seed1 | — |" in md
  assert "paper SemanticKITTI val IoU" in md


@pytest.mark.slow
def test_runner_skips_finished_variant(table_run):
  base, workdir, first = table_run
  path = os.path.join(workdir, "smoke", "seed0", "result.json")
  mtime = os.path.getmtime(path)
  again = runner.run_table(base, workdir, "smoke", variants=TWO, progress=False)
  assert all(r["skipped"] for r in again["rows"])
  assert os.path.getmtime(path) == mtime
  assert [r["iou_reported"] for r in again["rows"]] == [r["iou_reported"] for r in first["rows"]]
  with pytest.raises(ValueError, match="other settings"):   # a stale row is never mixed in
    runner.run_table(base, workdir, "smoke", ["train.lr=0.01"], variants=TWO, progress=False)


def test_eval_only_variants_share_the_network(tiny_root):
  base = tiny_train_config(tiny_root)
  fps = {runner.train_fingerprint(runner.variant_config(base, v)) for v in variants.VOTING}
  assert len(fps) == 1
  fusion = {runner.train_fingerprint(runner.variant_config(base, v)) for v in variants.FUSION}
  assert len(fusion) == len(variants.FUSION)


def test_tables_are_config_overrides(tiny_root):
  from streammos_jax.errors import ConfigError
  base = tiny_train_config(tiny_root)
  for name, table in variants.TABLES.items():
    assert len({v.name for v in table}) == len(table), name
    assert sum(v.default for v in table) == 1, name
    for v in table:
      runner.variant_config(base, v)   # every override names a real key
  with pytest.raises(ConfigError):
    runner.variant_config(base, Variant("bad", ("model.nope=1",)))


def _random_variables(cfg, seed: int = 0) -> dict:
  """Random variables of the config's shapes, drawn in NumPy (no init compile): kernels N(0, 0.2),
  BN scale 1, biases and running means 0, running variances 1."""
  from streammos_jax.model import streammos as model
  shapes = model.abstract_variables(cfg)
  rng = np.random.default_rng(seed)

  def draw(path, s):
    name = jax.tree_util.keystr(path)
    if "'var'" in name or "'scale'" in name:
      return np.ones(s.shape, s.dtype)
    if "'mean'" in name or "'bias'" in name:
      return np.zeros(s.shape, s.dtype)
    return (0.2 * rng.standard_normal(s.shape)).astype(s.dtype)

  return {k: jax.tree_util.tree_map_with_path(draw, shapes[k]) for k in ("params", "batch_stats")}


@pytest.fixture(scope="module")
def probes(tiny_root):
  out = {}
  for fusion in ("deform", "none"):
    cfg = tiny_train_config(tiny_root, max_steps=1)   # the runner's network: its eval step is cached
    cfg.model.fusion = fusion
    ds = SemanticKittiSequences(tiny_root, ["00"], cfg)
    # remat (the default) for the real probe; without it for 'none', whose gradient is zero either way
    out[fusion] = memory_probe.gradient_probe(cfg, _random_variables(cfg), ds, "00", ks=range(1, 4),
                                              num_targets=2, remat=fusion != "none")
  return out


@pytest.mark.slow
def test_gradient_probe_shape_and_finite(probes):
  g = probes["deform"]
  assert g["ks"] == [1, 2, 3]
  assert set(g["grad_norm_mean"]) == {1, 2, 3} and set(g["grad_norm_std"]) == {1, 2, 3}
  assert len(g["targets"]) == 2 and all(t >= 3 for t in g["targets"])
  for k in (1, 2, 3):
    assert np.isfinite(g["grad_norm_mean"][k]) and g["grad_norm_mean"][k] > 0
    assert np.isfinite(g["grad_norm_std"][k])
  assert np.isfinite(g["loss_mean"])


@pytest.mark.slow
def test_no_fusion_means_zero_memory_gradient(probes):
  assert all(v == 0.0 for v in probes["none"]["grad_norm_mean"].values())
  assert all(v > 0.0 for v in probes["deform"]["grad_norm_mean"].values())


@pytest.mark.parametrize("path", sorted(glob.glob(os.path.join(os.path.dirname(__file__), "..", "configs", "[a-z]*.py"))))
def test_every_config_file_takes_every_variant(path):
  """Each configs/*.py loads, and every table's overrides apply to it (the tables of RESULTS.md
  are run on configs/ablation.py and configs/ablation_memory.py)."""
  from streammos_jax.config import load_config
  base = load_config(path)
  assert base.train.decay_every_epochs > 0 and base.stage2.decay_every_epochs > 0
  for table in variants.TABLES.values():
    for v in table:
      c = runner.variant_config(base, v)
      assert c.name == base.name
