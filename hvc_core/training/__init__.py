"""The actor–learner training system (SPEC §8): actors, replay, learner and variable
source as separate roles, run in-process (serial) or on Ray with the same code."""
