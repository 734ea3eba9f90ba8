"""Memory-length experiment (a) of docs/RESULTS.md: run length T in {1, 2, 3, 5, 8} on BEV + TF.

    python -m streammos_jax.experiments --table runlength --config configs/ablation_memory.py \
        --workdir runs/ablation_memory

The network with the short-term memory that trains fastest here: configs/small.py's BEV-only
encoder (no RV, no ACB) with deformable temporal fusion, 1 epoch of batch 4 (98 steps, whatever
T is; lr x0.1 after 70 % of it). A step at T = 8 costs about 8 / 3 of one at T = 3, so the table
(5 trainings) took 31 min on the 2-core development CPU. Measured rows: docs/RESULTS.md.

It is also the budget of "Does the memory work?" (docs/RESULTS.md), one change of the recipe per row:

    python -m streammos_jax.experiments --table memory --config configs/ablation_memory.py --workdir runs/memory
"""
from streammos_jax.configs import small


def get_config():
  c = small.get_config()
  c.name = "ablation_memory"
  c.model.views = "bev"
  c.model.acb = False
  c.train.epochs = 1
  c.train.decay_every_epochs = 0.7
  return c
