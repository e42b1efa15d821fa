"""The high level (SPEC §7): the low-level controllers as decision-level environments, and later the agent."""
