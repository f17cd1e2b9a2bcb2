"""The LaPla VLA: one causal forward pass over X = [V, A, R, N, P, (Q)] on an Emu3 backbone.

Trainable, and nothing else: the tuned backbone (``vla.tune``: the LoRA adapters, peft, on the
language model's attention projections, selected by a regex so the image tokenizer's attention is
left alone; or every weight of the language model), the action queries P, phi_hist, phi_route
(``vla.route_tokens`` > 0, beyond the paper), phi_fut, the perturbation bases/scales and (N > 1) the selector phi_score,
which learns from detached query states which candidate Best-of-N training picks, so the
deterministic plan is the candidate the scene calls for. This class is the ``M3`` (frozen prior
decoder) and ``M3_no_vqa`` (same, no VQA suffix) policies; ``M2`` (m2_trainable_decoder.py) and
``M1`` (m1_mlp.py) subclass it and change only the heads (lapla.vla.policies lists them). The
frozen backbone and prior stay in eval mode even while the module trains (no dropout, the prior's
EMA codebooks never update). Hidden states come from the base model's ``last_hidden_state``.
"""

from __future__ import annotations

import torch
from peft import LoraConfig, inject_adapter_in_model
from torch import nn

from lapla.vla.backbone import adapter
from lapla.vla.heads import MLP, Perturbation, waypoints, with_heading
from lapla.vla.route_frame import route_to_ego
from lapla.vla.sequence import SequenceLayout, instruction_table

M1_FEATURE_SCALE = (5.0, 5.0, 1.0)  # M1 (no prior): the history features' scale into phi_hist


ROUTE_SCALE_M = 20.0  # route points are fed to phi_route in units of this


def adapt_backbone(backbone, params):
    """Freeze every backbone weight, then make the tuned part trainable: ``vla.tune = lora`` injects
    the LoRA adapters of ``vla.lora`` (the paper's recipe); ``full`` trains every weight of the
    language model (embeddings, layers, LM head); the image tokenizer stays frozen either way."""
    for p in backbone.parameters():
        p.requires_grad_(False)
    if params.tune == "full":
        for p in adapter(backbone).language_parameters(backbone):
            p.requires_grad_(True)
        return backbone
    lora = LoraConfig(
        r=params.lora.r,
        lora_alpha=params.lora.alpha,
        lora_dropout=params.lora.dropout,
        target_modules=params.lora.target_modules,
        bias="none",
    )
    return inject_adapter_in_model(lora, backbone)


class LaPlaModel(nn.Module):
    """The ``M3`` / ``M3_no_vqa`` policies; subclasses change the heads only (:meth:`build_heads`,
    :meth:`decode_features` or :meth:`decode`), so every variant builds the shared parts the same
    way and in the same order (the same seeds give the same initial tensors)."""

    uses_prior = True  # the frozen prior encodes the history and (M3) decodes the plan
    action_queries = True  # the T learnable queries P in the sequence

    def __init__(
        self,
        backbone,
        tokenizer,
        prior,
        params,
        future_steps: int,
        history_steps: int,
        n_visual: int,
        dt: float,
        **head_args,
    ):
        super().__init__()
        self.params, self.variant = params, params.variant
        self.T, self.P = future_steps, history_steps
        self.emu = adapt_backbone(backbone, params)
        self.tokenizer = tokenizer
        d = adapter(backbone).hidden_size(backbone)
        wide = d * params.hidden_mult
        self.prior = prior if self.uses_prior else None
        if self.prior is not None:
            for p in self.prior.parameters():
                p.requires_grad_(False)
        if self.action_queries:
            g = torch.Generator().manual_seed(params.backbone.seed + 1)
            self.queries = nn.Parameter(torch.randn(self.T, d, generator=g) * 0.02)
        d_hist = prior.config.latent_dim if self.prior is not None else 3
        self.phi_hist = MLP(d_hist, wide, d)
        self.build_heads(prior, params, d, wide, **head_args)
        self.build_conditioning(tokenizer, params, d, n_visual, history_steps, future_steps, dt)

    def build_heads(self, prior, params, d: int, wide: int) -> None:
        """phi_fut into the prior's latent space, the N perturbations and (N > 1) the selector."""
        d_z = prior.config.latent_dim
        self.phi_fut = MLP(d, wide, d_z)
        self.perturb = Perturbation(
            params.num_candidates, d_z, deterministic=params.num_candidates == 1, seed=params.backbone.seed + 2
        )
        if params.num_candidates > 1:  # the selector: which candidate will be closest to GT
            self.phi_score = MLP(d, wide, params.num_candidates)

    def build_conditioning(
        self, tokenizer, params, d: int, n_visual: int, history_steps: int, future_steps: int, dt: float
    ) -> None:
        """The instruction table and (``vla.route_tokens`` > 0) phi_route; the sequence layout."""
        table, mask = instruction_table(tokenizer, params.instruction, future_steps * dt)
        self.register_buffer("instr_table", table, persistent=False)
        self.register_buffer("instr_mask", mask, persistent=False)
        self.R = params.route_tokens
        if self.R:
            self.phi_route = MLP(2, d * params.hidden_mult, d)
        self.seq = SequenceLayout(n_visual, history_steps, table.shape[1], future_steps, params.vqa_max_tokens, self.R)

    # ------------------------------------------------------------------ pieces
    @property
    def text_model(self):
        return adapter(self.emu).text_model(self.emu)

    @property
    def lm_head(self):
        return adapter(self.emu).lm_head(self.emu)

    def embed(self, ids: torch.Tensor) -> torch.Tensor:
        return adapter(self.emu).input_embeddings(self.emu)(ids)

    def history_latents(self, hist_feat: torch.Tensor) -> torch.Tensor:
        """(B, P, 3) ego-history features -> (B, P, d_z) z_q from the frozen encoder + quantizer."""
        if self.prior is None:
            return hist_feat / hist_feat.new_tensor(M1_FEATURE_SCALE)
        with torch.no_grad():
            z_q, _, _ = self.prior.quantize(self.prior.encode(hist_feat))
        return z_q

    def decode(self, h: torch.Tensor) -> torch.Tensor:
        """Query states (B, T, d) -> candidates (B, N, T, 3) (x, y, heading; the heading is each
        step's direction of travel, :func:`lapla.vla.heads.heading_from_positions`)."""
        return waypoints(self.decode_features(self.perturb(self.phi_fut(h))))

    def decode_features(self, z: torch.Tensor) -> torch.Tensor:
        """Latents (B, N, T, d_z) -> per-step features through the frozen prior decoder."""
        return self.prior.decode(z)

    def plan_in_ego_frame(self, candidates: torch.Tensor, batch: dict) -> torch.Tensor:
        """``vla.plan_frame: route``: (B, N, T, 3) candidates whose positions are (arc length, left
        offset) along the batch's route -> ego-frame poses (:mod:`lapla.vla.route_frame`)."""
        xy = route_to_ego(
            candidates[..., :2], batch["route"].to(candidates.device), batch["route_valid"].to(candidates.device)
        )
        return with_heading(xy)

    def context(self, batch: dict) -> tuple[torch.Tensor, torch.Tensor]:
        """Embeddings and mask of the conditioning [V, A, R, N]: visual tokens, phi_hist of the
        history latents, phi_route of the route points (masked out where the route is invalid),
        the navigation instruction."""
        vis = self.embed(batch["visual_ids"])
        b = vis.shape[0]
        hist = self.phi_hist(self.history_latents(batch["hist_feat"])).to(vis.dtype)
        cmd = batch["command"].long()
        ones = lambda n: torch.ones(b, n, dtype=torch.long, device=vis.device)  # noqa: E731
        parts, masks = [vis, hist], [self.visual_mask(vis), ones(hist.shape[1])]
        if self.R:
            route = batch["route"][:, : self.R].to(self.phi_route.net[0].weight.dtype) / ROUTE_SCALE_M
            parts.append(self.phi_route(route).to(vis.dtype))
            masks.append(batch["route_valid"].long()[:, None].expand(-1, self.R))
        parts.append(self.embed(self.instr_table[cmd]))
        masks.append(self.instr_mask[cmd])
        return torch.cat(parts, dim=1), torch.cat(masks, dim=1)

    def visual_mask(self, vis: torch.Tensor) -> torch.Tensor:
        """The visual tokens' attention mask: all ones, except while training with
        ``vla.train.visual_token_dropout`` = p, when each token is masked out with probability p."""
        p = self.params.train.visual_token_dropout
        if self.training and p > 0:
            return (torch.rand(vis.shape[:2], device=vis.device) >= p).long()
        return torch.ones(vis.shape[:2], dtype=torch.long, device=vis.device)

    def prefix_embeddings(self, batch: dict) -> tuple[torch.Tensor, torch.Tensor]:
        """[V, A, R, N, P]: the conditioning, then the T action queries."""
        emb, mask = self.context(batch)
        b = emb.shape[0]
        q = self.queries[None].expand(b, -1, -1).to(emb.dtype)
        return torch.cat([emb, q], dim=1), torch.cat(
            [mask, torch.ones(b, self.T, dtype=mask.dtype, device=mask.device)], dim=1
        )

    # ------------------------------------------------------------------ forward
    def forward(self, batch: dict, with_vqa: bool = False) -> dict:
        emb, mask = self.prefix_embeddings(batch)
        use_vqa = with_vqa and "vqa_ids" in batch and batch["vqa_ids"].shape[1] > 0
        if use_vqa:
            emb = torch.cat([emb, self.embed(batch["vqa_ids"])], dim=1)
            mask = torch.cat([mask, batch["vqa_mask"]], dim=1)
        h = self.text_model(inputs_embeds=emb, attention_mask=mask).last_hidden_state
        qs = self.seq.query_start
        hq = h[:, qs : qs + self.T]
        hq_heads = hq.to(self.queries.dtype)  # the heads' dtype: float32, or bf16 under DeepSpeed's bf16 mode
        candidates = self.decode(hq_heads)
        if self.params.plan_frame == "route":  # beyond the paper: the decoded plan is in route coordinates
            candidates = self.plan_in_ego_frame(candidates, batch)
        out = {"candidates": candidates, "query_states": hq}
        if hasattr(self, "phi_score"):  # on detached states: the selector never steers the plan itself
            out["scores"] = self.phi_score(hq_heads.mean(1).detach())
        if use_vqa:
            start = self.seq.prefix_length - 1  # the last query predicts the first VQA token
            out["vqa_logits"] = self.lm_head(h[:, start : start + batch["vqa_ids"].shape[1]])
        return out

    # ------------------------------------------------------------------ state
    def train(self, mode: bool = True):
        super().train(mode)
        self.emu.eval()
        if self.prior is not None:
            self.prior.eval()
        return self

    def trainable_names(self) -> list[str]:
        return [n for n, p in self.named_parameters() if p.requires_grad]

    def trainable_state_dict(self) -> dict[str, torch.Tensor]:
        names = set(self.trainable_names())
        return {k: v.detach().contiguous() for k, v in self.state_dict().items() if k in names}

    def load_trainable(self, state: dict[str, torch.Tensor]) -> None:
        names = set(self.trainable_names())
        if set(state) != names:
            raise ValueError(
                f"trained state does not fit the model: missing {sorted(names - set(state))[:5]}, "
                f"unexpected {sorted(set(state) - names)[:5]}"
            )
        self.load_state_dict(state, strict=False)

    def parameter_counts(self) -> dict[str, int]:
        return {
            "backbone": sum(p.numel() for n, p in self.emu.named_parameters() if "lora_" not in n),
            "trainable": sum(p.numel() for p in self.parameters() if p.requires_grad),
            "lora": sum(p.numel() for n, p in self.emu.named_parameters() if "lora_" in n),
        }
