"""Benchmarks (`hvc bench …`): throughput ratios measured in one run (SPEC §10)."""
