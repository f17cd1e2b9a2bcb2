"""The AutoVLA-style baseline's action tokenizer: a K-Disk codebook of local motions
(:func:`lapla.prior.kdisk.fit_kdisk` on the train split's local motions) whose entries become new
tokens ``<|action_k|>`` of the backbone's vocabulary.

Done here: fitting the codebook, extending a tokenizer, and the trajectory <-> token-id round trip
(:func:`encode_trajectory`, :func:`decode_tokens`). NOT done yet: the ``ar_tokens`` training variant
(resized embeddings with trained new rows, cross-entropy, greedy KV-cache decoding); selecting it
raises a clear error before any compute (:func:`lapla.vla.module.check_supported`).
"""

from __future__ import annotations

import numpy as np

from lapla.prior import kdisk

_CODEBOOK: np.ndarray | None = None


def action_token(k: int) -> str:
    return f"<|action_{k:04d}|>"


def fit_codebook(future_poses: np.ndarray, size: int, seed: int = 0) -> np.ndarray:
    """(M, F, 3) future poses in the current ego frame -> a (size, 3) K-Disk codebook of the local
    motions of the chains (0, 0, 0) -> p_1 -> ... -> p_F."""
    chains = np.concatenate([np.zeros((len(future_poses), 1, 3)), future_poses], axis=1).astype(np.float64)
    return kdisk.fit_kdisk(kdisk.local_motions(chains).reshape(-1, 3), size, seed=seed)


def add_action_tokens(tokenizer, size: int) -> list[int]:
    """Adds ``size`` action tokens to the tokenizer; returns their ids (in codebook order)."""
    tokenizer.add_tokens([action_token(k) for k in range(size)], special_tokens=True)
    return tokenizer.convert_tokens_to_ids([action_token(k) for k in range(size)])


def encode_trajectory(future_poses: np.ndarray, codebook: np.ndarray, token_ids: list[int]) -> np.ndarray:
    """(..., F, 3) future poses -> (..., F) backbone token ids of their nearest local motions."""
    lead = np.zeros((*future_poses.shape[:-2], 1, 3))
    chains = np.concatenate([lead, future_poses], axis=-2).astype(np.float64)
    return np.asarray(token_ids)[kdisk.tokenize(kdisk.local_motions(chains), codebook)]


def decode_tokens(ids: np.ndarray, codebook: np.ndarray, token_ids: list[int]) -> np.ndarray:
    """(..., F) backbone token ids -> (..., F, 3) poses chained from the current pose (0, 0, 0)."""
    lookup = {t: k for k, t in enumerate(token_ids)}
    codes = np.vectorize(lookup.__getitem__)(np.asarray(ids))
    return kdisk.decode(codes, codebook, np.zeros((*codes.shape[:-1], 3)))


def set_codebook(codebook: np.ndarray) -> None:
    global _CODEBOOK
    _CODEBOOK = codebook
