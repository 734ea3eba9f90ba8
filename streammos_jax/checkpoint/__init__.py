"""Checkpoints: orbax persistence of train states (`store`) and loading a trained model (`loading`).
Training writes them, the Segmenter and evaluation read them; both sit above this folder."""
