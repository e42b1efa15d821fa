"""Tracking: the reward of eqs. 1–2 and the single-clip tracking environment (SPEC §3–4)."""
