"""The Emu3 backbone: the embedded tiny, seeded one, or a local checkpoint (never downloaded).

One code path serves both. The tiny profile is *built* (:func:`build_tiny`: a 2-layer Emu3 with a
tiny Emu3VQVAE image tokenizer, random init from ``backbone.seed``, a BPE tokenizer trained on the
dataset's text, and a few hundred reconstruction steps of the image tokenizer on the extracted
views) and *saved* with ``save_pretrained``; every consumer then loads a directory with
:func:`load_backbone` (``from_pretrained(..., local_files_only=True)``), exactly as a real Emu3
checkpoint given by ``vla.backbone.path`` is loaded. Because the tiny image tokenizer is
pretrained, the tiny backbone's weights are saved (in the checkpoint folder and inside the planner
artifact), not only its config + seed.

Images enter as Emu3's discrete visual tokens: the VQ tokenizer's codes mapped to the backbone's
vocabulary by ``Emu3ImageVocabularyMapping`` (``Emu3Model.get_image_tokens``, one end-of-line token
after each row), embedded by the same embedding table as text.
"""

from __future__ import annotations

import importlib
import json
import time
from pathlib import Path

import cv2
import numpy as np
import torch
import torch.nn.functional as F
from transformers import Emu3Config, Emu3ForConditionalGeneration

from lapla.data.images import decode_image
from lapla.vla import emu3
from lapla.vla.tokenizer import load_tokenizer, train_tokenizer

SPEC = "lapla_backbone.json"
ADAPTERS = {emu3.ARCHITECTURE: "lapla.vla.emu3"}  # a backbone's class name -> its adapter module


def adapter(backbone_or_architecture):
    """The adapter module (the attribute paths, see :mod:`lapla.vla.emu3`) of a backbone model or
    of an architecture name (a checkpoint's ``config.json`` ``architectures``)."""
    name = backbone_or_architecture
    if not isinstance(name, str):
        name = type(name).__name__
    if name not in ADAPTERS:
        raise ValueError(
            f"no backbone adapter for {name!r} (known: {sorted(ADAPTERS)}): write a module like "
            "lapla.vla.emu3 and list it in lapla.vla.backbone.ADAPTERS"
        )
    return importlib.import_module(ADAPTERS[name])


def tiny_config(params, tokenizer) -> Emu3Config:
    """The embedded tiny Emu3 (params: ``vla.backbone``)."""
    vocab = tokenizer.get_vocab()
    ch = params.vq_base_channels
    return Emu3Config(
        vq_config=dict(
            codebook_size=params.vq_codebook_size,
            embed_dim=4,
            latent_channels=4,
            base_channels=ch,
            channel_multiplier=[1] * params.vq_levels,
            num_res_blocks=1,
            attn_resolutions=[],
            temporal_downsample_factor=1,
            hidden_size=ch,
            num_attention_heads=1,
        ),
        text_config=dict(
            vocab_size=len(tokenizer),
            hidden_size=params.hidden_size,
            intermediate_size=params.intermediate_size,
            num_hidden_layers=params.num_layers,
            num_attention_heads=params.num_heads,
            num_key_value_heads=params.num_heads,
            max_position_embeddings=4096,
            pad_token_id=tokenizer.pad_token_id,
            bos_token_id=tokenizer.bos_token_id,
            eos_token_id=tokenizer.eos_token_id,
            attention_dropout=0.0,
        ),
        vocabulary_map=vocab,
    )


def to_pixels(images: list[np.ndarray], size: int) -> torch.Tensor:
    """(H, W, 3) uint8 RGB views -> (M, 3, size, size) float in [-1, 1] (Emu3's normalisation)."""
    arr = np.stack([cv2.resize(np.asarray(im), (size, size), interpolation=cv2.INTER_AREA) for im in images])
    return torch.from_numpy(arr).permute(0, 3, 1, 2).float().div(127.5).sub(1.0)


def build_tiny(params, texts: list[str], pixels: torch.Tensor | None, log=print):
    """The tiny backbone and its tokenizer; ``pixels`` (M, 3, S, S) pretrain its image tokenizer."""
    tokenizer = train_tokenizer(texts, params.text_vocab_size, params.vq_codebook_size)
    torch.manual_seed(params.seed)
    model = Emu3ForConditionalGeneration(tiny_config(params, tokenizer))
    if pixels is not None and params.vq_pretrain_steps:
        stats = pretrain_image_tokenizer(
            emu3.image_tokenizer(model),
            pixels,
            params.vq_pretrain_steps,
            params.vq_pretrain_batch,
            params.vq_pretrain_lr,
            params.seed,
            params.vq_rare_power,
        )
        log(
            f"finetune: image tokenizer pretrained {params.vq_pretrain_steps} steps in {stats['seconds']:.0f} s: "
            f"recon MSE {stats['recon_first']:.3f} -> {stats['recon_last']:.3f}, codes used {stats['codes_used']}"
        )
        model.lapla_vq_stats = stats
    model.eval()
    return model, tokenizer


def _vq_forward(vq, x: torch.Tensor):
    """Straight-through VQ reconstruction of images (B, 3, S, S) with Emu3VQVAE's own modules."""
    h = vq.encoder(x.unsqueeze(1))  # b t c h w
    h = vq.quant_conv(h.permute(0, 2, 1, 3, 4)).permute(0, 2, 1, 3, 4)
    b, t, c, hh, ww = h.shape
    flat = h.permute(0, 1, 3, 4, 2).reshape(-1, c)
    book = vq.quantize.embedding.weight
    dist = flat.pow(2).sum(1, keepdim=True) + book.pow(2).sum(1) - 2 * flat @ book.t()
    idx = dist.argmin(1)
    q = book[idx]
    vq_loss = F.mse_loss(q, flat.detach()) + 0.25 * F.mse_loss(flat, q.detach())
    q_st = flat + (q - flat).detach()
    quant = q_st.view(b, t, hh, ww, c).permute(0, 4, 1, 2, 3)
    post = vq.post_quant_conv(quant)
    rec = vq.decoder(post.permute(0, 2, 1, 3, 4), quant.permute(0, 2, 1, 3, 4))
    return rec.reshape(x.shape), vq_loss, idx, flat


def rarity_weights(x: torch.Tensor, power: float) -> torch.Tensor:
    """(B, 1, S, S) per-pixel weights, mean 1: the inverse frequency, to ``power``, of each pixel's
    colour (4 levels per channel) in the batch. Small, rare things (vehicles, lane lines) would
    otherwise cost a plain MSE almost nothing, and the tokens would drop them."""
    if power == 0:
        return torch.ones_like(x[:, :1])
    bins = ((x.detach() + 1.0) * 1.9999).clamp(0, 3.999).long()  # [-1, 1] -> 0..3
    code = bins[:, 0] * 16 + bins[:, 1] * 4 + bins[:, 2]
    freq = torch.bincount(code.flatten(), minlength=64).float() / code.numel()
    w = freq[code].clamp(min=1e-4).pow(-power)
    return (w / w.mean())[:, None]


def pretrain_image_tokenizer(
    vq, pixels: torch.Tensor, steps: int, batch: int, lr: float, seed: int, rare_power: float = 0.0
) -> dict:
    """A few hundred reconstruction steps (MSE weighted by :func:`rarity_weights` + VQ losses,
    straight-through codes, codebook initialised from encoder outputs and dead codes revived every
    25 steps)."""
    g = torch.Generator().manual_seed(seed)
    start = time.perf_counter()
    vq.train()
    opt = torch.optim.Adam(vq.parameters(), lr=lr)
    book = vq.quantize.embedding.weight
    usage = torch.zeros(book.shape[0])
    first = last = float("nan")
    for step in range(steps):
        x = pixels[torch.randint(len(pixels), (batch,), generator=g)]
        if step == 0:  # data-dependent codebook init
            with torch.no_grad():
                _, _, _, flat = _vq_forward(vq, x)
                book.copy_(flat[torch.randint(len(flat), (book.shape[0],), generator=g)])
        rec, vq_loss, idx, flat = _vq_forward(vq, x)
        recon = (rarity_weights(x, rare_power) * (rec - x).pow(2)).mean()
        opt.zero_grad(set_to_none=True)
        (recon + vq_loss).backward()
        opt.step()
        usage += torch.bincount(idx, minlength=book.shape[0]).float()
        if step % 25 == 24 and step < steps - 25:
            with torch.no_grad():
                dead = (usage == 0).nonzero().squeeze(1)
                if len(dead):
                    src = flat.detach()[torch.randint(len(flat), (len(dead),), generator=g)]
                    book[dead] = src + 0.01 * torch.randn(src.shape, generator=g)
            usage.zero_()
        last = float(recon.detach())
        first = last if step == 0 else first
    vq.eval()
    with torch.no_grad():
        _, _, idx, _ = _vq_forward(vq, pixels[: min(len(pixels), 256)])
    return {
        "recon_first": first,
        "recon_last": last,
        "codes_used": int(idx.unique().numel()),
        "seconds": time.perf_counter() - start,
        "steps": steps,
    }


def save_backbone(model, tokenizer, directory: str | Path, spec: dict) -> None:
    directory = Path(directory)
    model.save_pretrained(directory, safe_serialization=True)
    tokenizer.save_pretrained(directory)
    (directory / SPEC).write_text(json.dumps(spec, indent=2, sort_keys=True))


def load_backbone(path: str | Path):
    """(Emu3ForConditionalGeneration, tokenizer) from a local directory: the saved tiny backbone
    or a real Emu3 checkpoint. Never downloads; every parameter frozen, eval mode."""
    path = str(path)
    config = Path(path) / "config.json"
    architectures = json.loads(config.read_text()).get("architectures") if config.is_file() else None
    kind = adapter(architectures[0] if architectures else emu3.ARCHITECTURE)
    model = kind.model_class().from_pretrained(path, local_files_only=True, dtype=torch.float32)
    tokenizer = load_tokenizer(path)
    model.eval()
    for p in model.parameters():
        p.requires_grad_(False)
    return model, tokenizer


@torch.no_grad()
def visual_token_ids(model, pixels: torch.Tensor, chunk: int = 64) -> torch.Tensor:
    """(M, 3, S, S) pixels -> (M, rows * (cols + 1)) backbone-vocabulary ids (codes + EOL per row)."""
    kind = adapter(model)
    weight = next(kind.image_tokenizer(model).parameters())  # on the model's device (a GPU/NPU after a device run)
    out = []
    for s in range(0, len(pixels), chunk):
        x = pixels[s : s + chunk].to(weight.device, weight.dtype)
        out.append(kind.image_token_ids(model, x).cpu())
    return torch.cat(out).long()


class VisualTokenCache:
    """The backbone-vocabulary ids of views already tokenised, by content (an LRU of ``size``
    views). Every frame is seen twice, as the current frame and ``dt`` later as the history
    frame: by a closed-loop or served planner (whose input checks also re-plan the same frames)
    and in the extracted rows (:func:`lapla.vla.data.encode_rows`). So the image tokenizer, most
    of a plan's time and of a fine-tune's set-up, runs once per view. A view's ids do not depend
    on the other views it is tokenised with (the tokenizer encodes each image on its own)."""

    def __init__(self, size: int = 64):
        import collections
        import threading

        self.size, self.hits, self.misses = size, 0, 0
        self._ids: collections.OrderedDict = collections.OrderedDict()
        self._lock = threading.Lock()  # the server plans for concurrent sessions

    @staticmethod
    def key(image) -> bytes:
        import hashlib

        if isinstance(image, (bytes, bytearray, memoryview)):
            return b"b" + hashlib.blake2b(bytes(image), digest_size=16).digest()
        arr = np.ascontiguousarray(image)
        return (
            b"a" + hashlib.blake2b(repr((arr.shape, arr.dtype.str)).encode() + arr.tobytes(), digest_size=16).digest()
        )

    def ids(self, images: list, encode) -> torch.Tensor:
        """(M, n) ids of ``images``; ``encode(list of images) -> (M', n)`` runs on the new ones."""
        keys = [self.key(im) for im in images]
        with self._lock:
            found = {k: self._ids[k] for k in keys if k in self._ids}
        new = [i for i, k in enumerate(keys) if k not in found]
        if new:
            unique = list(dict.fromkeys(keys[i] for i in new))
            first = {k: next(i for i in new if keys[i] == k) for k in unique}
            encoded = encode([images[first[k]] for k in unique])
            found.update(zip(unique, encoded))
        with self._lock:
            self.hits += len(keys) - len(new)
            self.misses += len(new)
            for k in keys:
                self._ids[k] = found[k]
                self._ids.move_to_end(k)
            while len(self._ids) > self.size:
                self._ids.popitem(last=False)
        return torch.stack([found[k] for k in keys])


def parameter_count(model) -> int:
    return sum(p.numel() for p in model.parameters())


def view_array(image) -> np.ndarray:
    """A view as stored (encoded bytes) or as an (H, W, 3) uint8 array -> the array."""
    return decode_image(image) if isinstance(image, (bytes, bytearray, memoryview)) else np.asarray(image)


def black_views(images: list) -> list[np.ndarray]:
    """Every view black, each of its own shape (the camera-use check)."""
    return [np.zeros_like(view_array(im)) for im in images]


def frame_images(images: list, image_size: int, blank: bool = False) -> torch.Tensor:
    """A frame's (H+1)*C views (encoded bytes or (H, W, 3) uint8 arrays) -> pixels (M, 3, S, S)."""
    arrays = black_views(images) if blank else [view_array(im) for im in images]
    return to_pixels(arrays, image_size)
