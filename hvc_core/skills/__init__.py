"""Low-level motor skills: single-clip tracking policies, their learner, steerable and
switching controllers, control fragments and the shipped skill zoo (SPEC §4–5)."""
