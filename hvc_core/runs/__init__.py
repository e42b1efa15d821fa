"""Run folders: config, metrics (JSON lines + TensorBoard), checkpoints, evaluation logs."""
