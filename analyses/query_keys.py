"""Where the query head's queries fall among the fragment keys (appendix Fig. A.3).

A fragment's key is its start and end pose features side by side (36 numbers),
standardised as the agent does, (key − key_mean) / key_std with the agent's own buffers.
A 2-component PCA is fitted on the library's standardised keys and applied to them, to the
recorded queries and to the selected keys (both recorded in standardised units already)."""
from __future__ import annotations

from pathlib import Path

import numpy as np


def library_keys(library: dict) -> np.ndarray:
    """(N, 36) raw keys, start_key then end_key, in library order."""
    return np.array([np.r_[f["start_key"], f["end_key"]] for f in library["fragments"]], np.float32)


def key_stats(agent_or_checkpoint) -> tuple[np.ndarray, np.ndarray]:
    """(key_mean, key_std) of a query-head agent, or read from its checkpoint file."""
    if isinstance(agent_or_checkpoint, (str, Path)):
        from hvc_core.runs.checkpoint import load_checkpoint
        sd = load_checkpoint(agent_or_checkpoint)["learner"]["agent"]
        if "key_mean" not in sd:
            raise ValueError(f"{agent_or_checkpoint}: not a query-head agent (no key_mean)")
        return sd["key_mean"].numpy(), sd["key_std"].numpy()
    return agent_or_checkpoint.key_mean.numpy(), agent_or_checkpoint.key_std.numpy()


def fragments_selected(records: list[dict], library: dict) -> str:
    """"k/N": distinct fragments selected over all records, of the library's N."""
    from analyses.transitions import decided_fragments
    chosen = set()
    for r in records:
        chosen.update(int(a) for a in decided_fragments(r))
    return f"{len(chosen)}/{len(library['fragments'])}"


def check_query_records(records: list[dict]) -> None:
    """Refuse records without queries (another head's)."""
    for r in records:
        if "query" not in r["decisions"]:
            raise ValueError(f"{r.get('path', 'record')}: no recorded queries "
                             f"(controller {r['attrs'].get('controller')!r}, not the query head)")


def query_keys(records: list[dict], library: dict, key_mean: np.ndarray, key_std: np.ndarray) -> dict:
    """2-D PCA of the standardised keys, with every record's queries and selected keys projected."""
    from sklearn.decomposition import PCA
    check_query_records(records)
    keys = (library_keys(library) - np.asarray(key_mean, np.float32)) / np.asarray(key_std, np.float32)
    pca = PCA(n_components=2).fit(keys)
    return {"keys_2d": pca.transform(keys),
            "queries_2d": [pca.transform(r["decisions"]["query"]) for r in records],
            "selected_2d": [pca.transform(r["decisions"]["selected_key"]) for r in records],
            "explained_variance_ratio": pca.explained_variance_ratio_, "components": pca.components_,
            "mean": pca.mean_, "fragments_selected": fragments_selected(records, library)}
