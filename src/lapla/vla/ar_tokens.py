"""The AutoVLA-style baseline (``vla.variant = ar_tokens``): the trajectory as discrete action tokens,
decoded autoregressively, on the same backbone and inputs as LaPla.

Action vocabulary. A K-Disk codebook of local motions (:func:`fit_codebook`, i.e.
:func:`lapla.prior.kdisk.fit_kdisk` on the train split's valid per-step motions; fitted by
:func:`fit_vocabulary` in ``fit_vla``, stored in the planner's ``config.json`` under
``extra.kdisk_codebook`` and passed to the model's constructor by ``fit_vla`` and ``Planner.load``). Its K
entries become K new tokens ``<|action_k|>`` of the tokenizer, with ids ``V .. V+K-1`` right after
the backbone's V embedding rows, and the backbone's token embedding and LM head are resized by K
rows (:func:`install_action_vocabulary`): :class:`ExtendedEmbedding` and :class:`ExtendedLMHead`
replace ``text_model.embed_tokens`` and ``lm_head``; the original table / head stay the frozen
original modules (``.base``), the K new rows are separate trainable tensors (``.new_rows``), so
the original rows can get no gradient and only K x d per table is trained and saved.

Sequence. Exactly LaPla's X = [V, A, N, P, (Q)] with the T action tokens a_0..a_{T-1} of the
ground-truth trajectory in place of the T queries P (teacher forcing). Token a_0 is predicted from
the last real instruction token, a_t (t >= 1) from a_{t-1}; the loss is the cross-entropy over the
whole resized vocabulary (V + K), ignoring steps whose motion is not valid. The VQA suffix is
kept as in M3 (after the action tokens, loss on the answers, weight ``vqa_weight``, training only):
it is the same LM head and fits as is.

Decoding (:meth:`ARTokensModel.generate`): greedy over the K action tokens (the decoded token must
be a codebook entry for :func:`lapla.prior.kdisk.decode`), T steps: one prefill over the context
[V, A, N] with ``use_cache=True``, then T-1 single-token steps that feed the previous token's id
through the backbone's (resized) embedding and reuse the backbone's own KV cache (``cache=`` in
transformers 5, ``past_key_values=`` before). The tokens are chained from the current pose
(0, 0, 0) by :func:`lapla.prior.kdisk.decode`: one candidate, (B, 1, T, 3). As for every variant,
its headings are the direction of travel of its positions
(:func:`lapla.vla.heads.heading_from_positions`); the chain's own heading only places the next token.

Trainable, and nothing else: the LoRA adapters, phi_hist, the K new embedding rows and the K new
LM-head rows.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from lapla.prior import kdisk
from lapla.vla.backbone import adapter
from lapla.vla.heads import with_heading
from lapla.vla.model import LaPlaModel
from lapla.vla.route_frame import ego_to_route
from lapla.vla.sequence import IGNORE

RESERVED = "<|lapla_reserved_{:06d}|>"


def action_token(k: int) -> str:
    return f"<|action_{k:04d}|>"


# ---------------------------------------------------------------------- the codebook
def step_valid(future_valid: np.ndarray) -> np.ndarray:
    """(..., F) pose validity -> (..., F) validity of each step's motion (both its poses valid; the
    current pose, the chain's start, always is)."""
    v = np.asarray(future_valid, bool)
    prev = np.concatenate([np.ones((*v.shape[:-1], 1), bool), v[..., :-1]], axis=-1)
    return v & prev


def fit_codebook(future_poses: np.ndarray, size: int, seed: int = 0, valid: np.ndarray | None = None) -> np.ndarray:
    """(M, F, 3) future poses in the current ego frame -> a (<= size, 3) K-Disk codebook of the local
    motions of the chains (0, 0, 0) -> p_1 -> ... -> p_F (only the valid steps, when ``valid``
    (M, F) is given). Fewer than ``size`` entries when there are fewer distinct motions."""
    chains = np.concatenate([np.zeros((len(future_poses), 1, 3)), future_poses], axis=1).astype(np.float64)
    motions = kdisk.local_motions(chains)
    if valid is not None and step_valid(valid).any():
        motions = motions[step_valid(valid)]
    return kdisk.fit_kdisk(motions.reshape(-1, 3), size, seed=seed)


def fit_vocabulary(
    train_enc, size: int, seed: int, corpus: str = "frames", corpus_dir: str | None = None, layout=None
) -> np.ndarray:
    """The action vocabulary: K-Disk on the local motions of the train split's frame futures
    (``corpus = "frames"``), or of the prior's training windows (``"prior"``: the train split of
    the trajectory corpus under ``corpus_dir``, cut as the prior cuts them, ``layout``'s P, F, dt)."""
    if corpus == "prior":
        from lapla.prior.data import load_windows

        windows = load_windows(corpus_dir, layout.history_steps, layout.future_steps, layout.dt, "train").numpy()
        motions = kdisk.local_motions(windows[:, layout.history_steps :].astype(np.float64))
        return kdisk.fit_kdisk(motions.reshape(-1, 3), size, seed=seed)
    return fit_codebook(train_enc.future.numpy(), size, seed=seed, valid=train_enc.future_valid.numpy())


def vocabulary_ade(codebook: np.ndarray, enc) -> float:
    """Mean displacement (m) between the frames' futures and their tokenised-then-decoded
    versions (``lapla.vla.data.Encoded``; valid steps): what the vocabulary alone costs."""
    fut = enc.future.numpy().astype(np.float64)
    rec = decode_codes(encode_codes(fut, codebook), codebook)
    err = np.linalg.norm(rec[..., :2] - fut[..., :2], axis=-1)
    valid = enc.future_valid.numpy()
    return float(err[valid].mean()) if valid.any() else float("nan")


def add_action_tokens(tokenizer, size: int) -> list[int]:
    """Adds ``size`` action tokens to the tokenizer; returns their ids (in codebook order)."""
    tokenizer.add_tokens([action_token(k) for k in range(size)], special_tokens=True)
    return tokenizer.convert_tokens_to_ids([action_token(k) for k in range(size)])


def encode_trajectory(future_poses: np.ndarray, codebook: np.ndarray, token_ids: list[int]) -> np.ndarray:
    """(..., F, 3) future poses -> (..., F) backbone token ids of their nearest local motions."""
    return np.asarray(token_ids)[encode_codes(future_poses, codebook)]


def encode_codes(future_poses: np.ndarray, codebook: np.ndarray) -> np.ndarray:
    """(..., F, 3) future poses -> (..., F) codebook indices of their nearest local motions."""
    lead = np.zeros((*future_poses.shape[:-2], 1, 3))
    chains = np.concatenate([lead, future_poses], axis=-2).astype(np.float64)
    return kdisk.tokenize(kdisk.local_motions(chains), np.asarray(codebook, np.float64))


def decode_tokens(ids: np.ndarray, codebook: np.ndarray, token_ids: list[int]) -> np.ndarray:
    """(..., F) backbone token ids -> (..., F, 3) poses chained from the current pose (0, 0, 0)."""
    lookup = {t: k for k, t in enumerate(token_ids)}
    codes = np.vectorize(lookup.__getitem__)(np.asarray(ids))
    return decode_codes(codes, codebook)


def decode_codes(codes: np.ndarray, codebook: np.ndarray) -> np.ndarray:
    """(..., F) codebook indices -> (..., F, 3) poses chained from the current pose (0, 0, 0)."""
    codes = np.asarray(codes)
    return kdisk.decode(codes, np.asarray(codebook, np.float64), np.zeros((*codes.shape[:-1], 3)))


# ---------------------------------------------------------------------- the resized vocabulary
class ExtendedEmbedding(nn.Module):
    """The token embedding resized by K rows: ids < V read the frozen original table (``base``),
    ids V..V+K-1 the trainable ``new_rows`` (K, d)."""

    def __init__(self, base: nn.Embedding, new_rows: torch.Tensor):
        super().__init__()
        self.base = base
        self.base_rows = base.num_embeddings
        self.new_rows = nn.Parameter(new_rows)

    @property
    def num_embeddings(self) -> int:
        return self.base_rows + len(self.new_rows)

    @property
    def embedding_dim(self) -> int:
        return self.base.embedding_dim

    def forward(self, ids: torch.Tensor) -> torch.Tensor:
        new = ids >= self.base_rows
        old = self.base(ids.masked_fill(new, 0))
        extra = F.embedding((ids - self.base_rows).clamp(min=0), self.new_rows).to(old.dtype)
        return torch.where(new[..., None], extra, old)


class ExtendedLMHead(nn.Module):
    """The LM head resized by K rows: logits over V + K, the first V from the frozen ``base``."""

    def __init__(self, base: nn.Linear, new_rows: torch.Tensor):
        super().__init__()
        self.base = base
        self.new_rows = nn.Parameter(new_rows)

    def new(self, h: torch.Tensor) -> torch.Tensor:
        """The K action-token logits only."""
        return F.linear(h, self.new_rows.to(h.dtype))

    def forward(self, h: torch.Tensor) -> torch.Tensor:
        return torch.cat([self.base(h), self.new(h)], dim=-1)


def _new_rows(weight: torch.Tensor, k: int, g: torch.Generator) -> torch.Tensor:
    """K rows drawn from a diagonal Gaussian fitted to the existing rows (same scale as them)."""
    w = weight.detach().float()
    rows = w.mean(0) + w.std(0) * torch.randn(k, w.shape[1], generator=g)
    return rows.to(weight.dtype)


def install_action_vocabulary(backbone, tokenizer, k: int, seed: int) -> list[int]:
    """Adds K action tokens to ``tokenizer`` (ids V..V+K-1, V the embedding's rows; reserved filler
    tokens first when the tokenizer is shorter than the embedding) and resizes the backbone's
    embedding and LM head by K trainable rows. Returns the action token ids."""
    kind = adapter(backbone)
    emb = kind.input_embeddings(backbone)
    if isinstance(emb, ExtendedEmbedding):
        raise ValueError("the backbone already has action tokens: build ar_tokens on a freshly loaded backbone")
    v = emb.num_embeddings
    if action_token(0) not in tokenizer.get_vocab() and len(tokenizer) < v:
        tokenizer.add_tokens([RESERVED.format(i) for i in range(v - len(tokenizer))], special_tokens=True)
    ids = add_action_tokens(tokenizer, k)
    if ids != list(range(v, v + k)):
        raise ValueError(
            f"action token ids {ids[0]}..{ids[-1]} do not follow the backbone's {v} embedding rows "
            f"(tokenizer of {len(tokenizer)} tokens)"
        )
    g = torch.Generator().manual_seed(seed)
    head = kind.lm_head(backbone)
    embedding = ExtendedEmbedding(emb, _new_rows(emb.weight, k, g))
    kind.extend_vocabulary(backbone, embedding, ExtendedLMHead(head, _new_rows(head.weight, k, g)), v + k)
    return ids


def _cache_of(output):
    return getattr(output, "cache", None) or getattr(output, "past_key_values", None)


# ---------------------------------------------------------------------- the model
class ARTokensModel(LaPlaModel):
    """LaPla's backbone, LoRA, phi_hist and sequence, with action tokens in place of the queries.

    Built by :class:`LaPlaModel`'s ``__init__`` (same seeds, same initial phi_hist; the ``codebook``
    keyword reaches :meth:`build_heads`) and shares its helpers (embed, history_latents, context,
    train, trainable_*); its heads are the action vocabulary, and it has no action queries."""

    action_queries = False

    def build_heads(self, prior, params, d: int, wide: int, codebook: np.ndarray) -> None:
        """The action vocabulary: the codebook, and its K new token rows in the backbone."""
        self.register_buffer("codebook", torch.as_tensor(np.asarray(codebook, np.float32)), persistent=False)
        self.action_ids = install_action_vocabulary(self.emu, self.tokenizer, len(codebook), params.backbone.seed + 3)
        self.base_vocab = self.action_ids[0]

    @property
    def K(self) -> int:
        return len(self.action_ids)

    # ------------------------------------------------------------------ pieces
    def context(self, batch: dict) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """LaPla's conditioning [V, A, R, N] (B, query_start, d) and mask, and per sample the
        position of the last real instruction token (the one that predicts a_0)."""
        emb, mask = LaPlaModel.context(self, batch)
        n_instr = self.instr_mask.shape[1]
        last = emb.shape[1] - n_instr + self.instr_mask[batch["command"].long()].sum(1) - 1
        return emb, mask, last

    def action_targets(self, batch: dict) -> tuple[torch.Tensor, torch.Tensor]:
        """Codebook indices (B, T) of the ground-truth future and the validity of each step."""
        fut = batch["future"].detach()
        if self.params.plan_frame == "route":  # the same output frame as LaPla's: tokens of the route-frame future
            route, valid = batch["route"].to(fut.device), batch["route_valid"].to(fut.device)
            fut = with_heading(ego_to_route(fut[..., :2].double(), route.double(), valid))
        fut = fut.cpu().double().numpy()
        codes = torch.from_numpy(encode_codes(fut, self.codebook.cpu().numpy())).to(batch["future"].device)
        ok = torch.from_numpy(step_valid(batch["future_valid"].cpu().numpy())).to(codes.device)
        return codes, ok

    def action_logits(self, h: torch.Tensor) -> torch.Tensor:
        """(..., d) states -> (..., K) logits of the action tokens (the constrained vocabulary)."""
        return self.lm_head.new(h)

    def decode_codes(self, codes: torch.Tensor) -> torch.Tensor:
        """(B, T) codebook indices -> (B, 1, T, 3) waypoints chained from the current pose, headed
        along their direction of travel (the chain's own heading, which places the next token,
        is replaced as every variant's is: :func:`lapla.vla.heads.heading_from_positions`)."""
        poses = decode_codes(codes.cpu().numpy(), self.codebook.cpu().numpy())
        return with_heading(torch.from_numpy(poses)).float().to(codes.device)[:, None]

    # ------------------------------------------------------------------ training
    def teacher_forced(self, batch: dict, with_vqa: bool = False) -> dict:
        """Logits (B, T, V+K) at the positions that predict a_0..a_{T-1}, their labels (IGNORE at
        invalid steps) and, with the VQA suffix, its logits."""
        emb, mask, last = self.context(batch)
        b = emb.shape[0]
        codes, ok = self.action_targets(batch)
        ids = codes + self.base_vocab
        emb = torch.cat([emb, self.embed(ids)], dim=1)
        mask = torch.cat([mask, torch.ones_like(ids)], dim=1)
        use_vqa = with_vqa and "vqa_ids" in batch and batch["vqa_ids"].shape[1] > 0
        if use_vqa:
            emb = torch.cat([emb, self.embed(batch["vqa_ids"])], dim=1)
            mask = torch.cat([mask, batch["vqa_mask"]], dim=1)
        h = self.text_model(inputs_embeds=emb, attention_mask=mask, use_cache=False).last_hidden_state
        qs = self.seq.query_start
        steps = qs + torch.arange(self.T - 1, device=h.device)
        pos = torch.cat([last[:, None], steps[None].expand(b, -1)], dim=1)  # B T
        hp = h.gather(1, pos[..., None].expand(-1, -1, h.shape[-1]))
        out = {
            "action_logits": self.lm_head(hp),
            "action_labels": ids.masked_fill(~ok, IGNORE),
            "action_codes": codes,
        }
        if use_vqa:
            start = self.seq.prefix_length - 1  # the last action token predicts the first VQA token
            out["vqa_logits"] = self.lm_head(h[:, start : start + batch["vqa_ids"].shape[1]])
        return out

    # ------------------------------------------------------------------ inference
    @torch.no_grad()
    def generate(self, batch: dict, use_cache: bool = True) -> dict:
        """Greedy decoding of T action tokens -> {"codes": (B, T), "logits": (B, T, K)}.

        ``use_cache``: one prefill over the context, then T-1 single-token steps on the KV cache;
        without it every step re-runs the whole sequence (the reference)."""
        emb, mask, last = self.context(batch)
        b = emb.shape[0]
        rows = torch.arange(b, device=emb.device)
        tm = self.text_model
        if use_cache:
            out = tm(inputs_embeds=emb, attention_mask=mask, use_cache=True)
            cache = _cache_of(out)
        else:
            out = tm(inputs_embeds=emb, attention_mask=mask, use_cache=False)
        h = out.last_hidden_state[rows, last]
        codes, logits = [], []
        for t in range(self.T):
            if t:
                ids = (codes[-1] + self.base_vocab)[:, None]
                mask = torch.cat([mask, torch.ones_like(ids)], dim=1)
                if use_cache:
                    out = tm(
                        input_ids=ids, attention_mask=mask, use_cache=True, **{adapter(self.emu).cache_keyword(): cache}
                    )
                    cache = _cache_of(out)
                else:
                    emb = torch.cat([emb, self.embed(ids)], dim=1)
                    out = tm(inputs_embeds=emb, attention_mask=mask, use_cache=False)
                h = out.last_hidden_state[:, -1]
            step = self.action_logits(h).float()
            logits.append(step)
            codes.append(step.argmax(-1))
        return {"codes": torch.stack(codes, 1), "logits": torch.stack(logits, 1)}

    def forward(self, batch: dict, with_vqa: bool = False) -> dict:
        """Greedy KV-cached decoding -> {"candidates": (B, 1, T, 3), "tokens": (B, T) token ids}."""
        codes = self.generate(batch)["codes"]
        candidates = self.decode_codes(codes)
        if self.params.plan_frame == "route":  # the tokens are route-frame motions (action_targets)
            candidates = self.plan_in_ego_frame(candidates, batch)
        return {"candidates": candidates, "tokens": codes + self.base_vocab}

    # ------------------------------------------------------------------ state
    def parameter_counts(self) -> dict[str, int]:
        named = list(self.emu.named_parameters())
        return {
            "backbone": sum(p.numel() for n, p in named if "lora_" not in n and "new_rows" not in n),
            "trainable": sum(p.numel() for p in self.parameters() if p.requires_grad),
            "lora": sum(p.numel() for n, p in named if "lora_" in n),
            "action_rows": sum(p.numel() for n, p in named if "new_rows" in n),
        }

    def export_extra(self) -> dict:
        return {
            "kdisk_codebook": self.codebook.cpu().tolist(),
            "action_token_ids": list(self.action_ids),
            "base_vocab": self.base_vocab,
        }
