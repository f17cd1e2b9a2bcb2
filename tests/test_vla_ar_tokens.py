"""The ar_tokens baseline's action tokenizer: K-Disk codebook -> new vocabulary tokens -> round trip."""

from __future__ import annotations

import numpy as np
import pytest


def _futures(n=64, f=6, seed=0):
    g = np.random.default_rng(seed)
    speed = g.uniform(2, 12, n)
    yaw_rate = g.uniform(-0.2, 0.2, n)
    poses = np.zeros((n, f, 3))
    x = y = h = np.zeros(n)
    for t in range(f):
        h = h + yaw_rate * 0.5
        x = x + speed * 0.5 * np.cos(h)
        y = y + speed * 0.5 * np.sin(h)
        poses[:, t] = np.stack([x, y, h], -1)
    return poses


def test_ar_tokens_round_trip():
    from lapla.vla.ar_tokens import add_action_tokens, decode_tokens, encode_trajectory, fit_codebook
    from lapla.vla.tokenizer import train_tokenizer

    futures = _futures()
    codebook = fit_codebook(futures, 32)
    assert codebook.shape == (32, 3)
    tok = train_tokenizer(["go straight", "turn left"], 300, 4)
    before = len(tok)
    ids = add_action_tokens(tok, len(codebook))
    assert len(tok) == before + 32 and ids == list(range(before, before + 32))
    enc = encode_trajectory(futures, codebook, ids)
    assert enc.shape == futures.shape[:2] and set(np.unique(enc)) <= set(ids)
    dec = decode_tokens(enc, codebook, ids)
    # the codebook's own motions round-trip exactly; real ones within the quantization error
    exact = decode_tokens(encode_trajectory(decode_tokens(enc, codebook, ids), codebook, ids), codebook, ids)
    np.testing.assert_allclose(exact, dec, atol=1e-6)
    err = np.linalg.norm(dec[..., :2] - futures[..., :2], axis=-1)
    assert err[:, 0].mean() < 1.0 and err.mean() < 5.0


def test_ar_tokens_variant_refused_clearly():
    from lapla.config import validate_section
    from lapla.vla.module import check_supported

    with pytest.raises(NotImplementedError, match="ar_tokens.*not yet implemented"):
        check_supported(validate_section("vla", {"variant": "ar_tokens"}))
