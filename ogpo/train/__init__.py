"""Pretraining (clip-BC), the online loop, the one evaluation path, checkpoints and run directories."""
