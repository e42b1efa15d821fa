"""hvc: hierarchical visuomotor control of simulated humanoids."""
__version__ = "0.1.0"
