"""Experiment runner: the paper's ablation tables and the memory-length probes.

    python -m streammos_jax.experiments --table fusion --config configs/small.py --workdir runs/experiments
    python -m streammos_jax.experiments --table memory_probe --checkpoint runs/experiments/fusion/deform

See docs/PROTOCOL.md for the fixed benchmark protocol and the command of every table.
"""
