"""The ablation budget of docs/RESULTS.md's component, multi-view and fusion tables.

    python -m streammos_jax.experiments --table component --config configs/ablation.py --workdir runs/ablation
    (likewise --table multiview | fusion | voting; the measured rows are in docs/RESULTS.md)

About 20 trainings make the tables; at configs/small.py's 3 epochs of batch 4 (~16 min each on
the 2-core development CPU) they take over 5 hours. This budget keeps every other setting of
small.py and trains stage 1 for 1.5 epochs at batch 2 (294 steps, 6-10 min here), lr x0.1
after 1.2 epochs (step 235), validating only at the end; stage 2 for 1 epoch. Shorter budgets
were tried and rejected: 1 epoch at batch 4 left the full StreamMOS-V at 27.7 raw val IoU (its
loss had not started to fall; BEV-only models were at 79), 1 epoch at batch 2 at 72.6.
Rows are comparable within one budget only; configs/small.py runs the same tables at full budget.
"""
from streammos_jax.configs import small


def get_config():
  c = small.get_config()
  c.name = "ablation"
  c.train.batch_size = 2
  c.train.epochs = 2
  c.train.max_steps = 294             # 1.5 epochs of 196 steps
  c.train.decay_every_epochs = 1.2
  c.train.eval_every_epochs = 2       # validate once, at the last step
  c.stage2.epochs = 1
  c.stage2.decay_every_epochs = 0.7
  return c
