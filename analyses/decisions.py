"""The agent's decisions over an episode: what the head put out at each decision step (the
categorical probabilities; the Gaussian mean and σ; the query head's candidates and their
Q values), the value and entropy there, and the reward at every control step."""
from __future__ import annotations

import numpy as np

HEAD_FIELDS = {"categorical": ("probs",), "gaussian": ("mean", "sigma", "q"),
               "query": ("candidates", "candidate_q", "q")}


def head_of(record: dict) -> str:
    d = record["decisions"]
    return "categorical" if "probs" in d else "query" if "candidate_q" in d else "gaussian"


def decisions_over_time(record: dict) -> dict:
    """Per decision: step, action, value, entropy, log_prob and the head's outputs; per
    control step: the reward (and which steps were decisions)."""
    d, s = record["decisions"], record["steps"]
    head = head_of(record)
    steps = np.asarray(d["step"], int)
    out = {"head": head, "step": steps, "action": np.asarray(s["action"])[steps],
           "value": np.asarray(d["value"], float), "entropy": np.asarray(d["entropy"], float),
           "log_prob": np.asarray(d["log_prob"], float),
           "reward": np.asarray(s["reward"], float), "decision": np.asarray(s["decision"], bool)}
    for k in HEAD_FIELDS[head]:
        if k in d:
            out[k] = np.asarray(d[k])
    return out
