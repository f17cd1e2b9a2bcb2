"""The `finetune` stage's params: the LaPla VLA (backbone, LoRA, heads, variant, training)."""

from __future__ import annotations

from typing import Literal

from pydantic import Field, model_validator

from lapla.config import KeyValueError, NonNegInt, PosInt, Section
from lapla.data.route import ROUTE_POINTS
from lapla.vla.emu3 import LORA_TARGETS  # the backbone adapter's attribute paths
from lapla.vla.policies import VARIANTS, policy


class BackboneParams(Section):
    """Emu3. ``path: null`` builds the embedded tiny, seeded, random Emu3 (plus a BPE tokenizer
    trained on the dataset's text, and a briefly pretrained image tokenizer); a path loads a local
    Emu3 checkpoint with ``local_files_only=True`` (and its own tokenizer)."""

    path: str | None = None
    seed: NonNegInt = 0
    hidden_size: int = Field(64, ge=8, le=8192)
    intermediate_size: int = Field(128, ge=8, le=65536)
    num_layers: int = Field(2, ge=1, le=128)
    num_heads: int = Field(4, ge=1, le=128)
    text_vocab_size: int = Field(512, ge=300, le=200_000)  # BPE merges + bytes of the tiny tokenizer
    image_size: int = Field(48, ge=16, le=1024)  # each view is resized to this square before the VQ
    vq_codebook_size: int = Field(256, ge=2, le=65536)
    vq_base_channels: int = Field(32, ge=32, le=512)  # a multiple of 32 (GroupNorm(32))
    vq_levels: int = Field(4, ge=1, le=8)  # spatial downsampling 2^(levels-1): 48 px -> 6x6 tokens
    vq_pretrain_steps: NonNegInt = 60  # reconstruction steps of the tiny image tokenizer (0: random)
    vq_pretrain_batch: int = Field(8, ge=1, le=1024)
    vq_pretrain_lr: float = Field(2e-3, gt=0, le=1)
    vq_rare_power: float = Field(0.0, ge=0, le=2)  # pretraining MSE weighted by colour rarity^-power (0: plain)

    @model_validator(mode="after")
    def _check(self):
        if self.vq_base_channels % 32:
            raise KeyValueError("vq_base_channels", self.vq_base_channels, "must be a multiple of 32")
        if self.hidden_size % self.num_heads:
            raise KeyValueError("num_heads", self.num_heads, f"must divide hidden_size {self.hidden_size}")
        if self.image_size % (2 ** (self.vq_levels - 1)):
            raise KeyValueError("image_size", self.image_size, "must be a multiple of 2^(vq_levels-1)")
        return self


class LoraParams(Section):
    r: int = Field(8, ge=1, le=1024)
    alpha: float = Field(16.0, gt=0)
    dropout: float = Field(0.0, ge=0, lt=1)
    target_modules: str = LORA_TARGETS  # a regex over module names (peft full-match)


class TrainParams(Section):
    steps: PosInt = 240
    batch_size: int = Field(8, ge=1, le=4096)
    lr: float = Field(5e-3, gt=0, le=1)  # heads, queries, perturbations
    lora_lr: float = Field(2e-3, gt=0, le=1)  # vla.tune = lora: the adapters
    backbone_lr: float = Field(1e-3, gt=0, le=1)  # vla.tune = full: the language model's weights
    weight_decay: float = Field(0.0, ge=0, le=1)
    visual_token_dropout: float = Field(0.0, ge=0, lt=1)  # share of visual tokens masked out per training sample
    # beyond the paper (0 = the paper's data as recorded): a training sample is moved sideways by up to
    # lateral_shift_m (route points shifted, future bent back to the lane over lateral_shift_recovery_s);
    # needs a dataset extracted with route_anchor: lane (lapla.vla.data.lateral_shift)
    lateral_shift_m: float = Field(0.0, ge=0, le=5)
    lateral_shift_share: float = Field(0.5, ge=0, le=1)  # share of the training samples shifted
    lateral_shift_recovery_s: float = Field(2.5, gt=0, le=10)
    warmup_steps: NonNegInt = 20
    num_workers: NonNegInt = 0
    threads: NonNegInt = 0  # torch threads; 0 keeps torch's default
    precision: Literal["32-true", "bf16-mixed", "bf16-true"] = "32-true"  # Lightning's; bf16 on GPUs/NPUs
    deterministic: bool = True
    val_every_epochs: PosInt = 1
    max_train_frames: NonNegInt = 0  # 0 = all (tests shrink it)
    max_val_frames: NonNegInt = 0


class Params(Section):
    """The LaPla VLA and its fine-tuning (paper Sec. "Unified VLA Framework")."""

    variant: Literal[VARIANTS] = "M3"  # a registered policy (lapla.vla.policies)
    seed: NonNegInt | None = None  # the training seed (heads, order of batches); null = base.seed
    data: str = "data/extract"
    checkpoints: str = "models/finetune"  # a DVC persist out: `last.ckpt` resumes a killed run
    output: str = "models/planner"
    candidates: int = Field(20, ge=1, le=1024)  # N
    deterministic: bool = True  # N = 1, zero perturbation: the paper's closed-loop deployment
    tune: Literal["full", "lora"] = "full"  # the backbone: LoRA (the paper's recipe, for a real checkpoint) or all
    # of the language model (the embedded random backbone: frozen random weights cannot route the conditioning)
    route_tokens: int = Field(8, ge=0, le=ROUTE_POINTS)  # beyond the paper: route points 5, 10, .. m ahead as
    # tokens (lapla.data.route); 0 = the paper's navigation command only
    plan_frame: Literal["ego", "route"] = "ego"  # beyond the paper: route = the decoded plan is (arc length,
    # left offset) along the route and warped into the ego frame (lapla.vla.route_frame); ego = the paper
    select: Literal["score", "medoid", "mean", "first"] = "score"  # which candidate `plan` returns
    smooth_l1_beta: float = Field(0.5, gt=0, le=10)
    vqa_weight: float = Field(0.1, ge=0, le=100)  # lambda
    vqa_pairs: int = Field(1, ge=1, le=16)  # QA pairs in the suffix of one sample
    vqa_max_tokens: int = Field(48, ge=4, le=4096)
    instruction: str = (
        "Command: {command}. Plan the next {seconds:g} seconds: avoid collisions, "
        "obey the traffic rules, and keep the trajectory kinematically feasible."
    )
    hidden_mult: int = Field(2, ge=1, le=16)  # width of phi_hist / phi_fut / the M1 head, x hidden
    kdisk_size: int = Field(128, ge=2, le=65536)  # ar_tokens: action vocabulary
    kdisk_corpus: Literal["prior", "frames"] = "prior"  # ar_tokens: K-Disk fitted on the prior's training
    # corpus (the trajectory corpus: the same data as LaPla's prior) or on the train frames' futures
    strategy: Literal["auto", "ddp", "deepspeed"] = "auto"  # auto: CPU, DDP over gloo when devices > 1
    zero_stage: Literal[2, 3] = 2  # deepspeed: ZeRO stage (on CPU: lapla.distributed.DeepSpeedCPUStrategy)
    devices: PosInt = 1
    backbone: BackboneParams = BackboneParams()
    lora: LoraParams = LoraParams()
    train: TrainParams = TrainParams()

    @model_validator(mode="after")
    def _check_precision(self):
        if self.strategy == "deepspeed" and self.train.precision == "bf16-mixed":
            raise KeyValueError(
                "train.precision",
                self.train.precision,
                "DeepSpeed's bf16 mode casts the whole model to bf16 (fp32 master weights are its "
                "own): use bf16-true with vla.strategy = deepspeed",
            )
        return self

    @property
    def num_candidates(self) -> int:
        return 1 if (self.deterministic or policy(self.variant).single_candidate) else self.candidates

    @property
    def uses_vqa(self) -> bool:
        return policy(self.variant).vqa and self.vqa_weight > 0
