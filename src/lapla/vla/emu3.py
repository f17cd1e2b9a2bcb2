"""The Emu3 backbone adapter: every attribute path of transformers' ``Emu3ForConditionalGeneration``
that lapla reads or changes, and nothing else.

The VLA (:mod:`lapla.vla.model`), the ``ar_tokens`` baseline, the image tokenising and the loading
of a checkpoint reach the backbone only through the functions here, found by
:func:`lapla.vla.backbone.adapter` from the model's class (or a checkpoint's ``architectures``).
Another backbone (a VLM with a causal text decoder over one embedding table for text and discrete
image tokens) is one more module with these names and one line in ``backbone.ADAPTERS``.

This module imports nothing heavy at import time (the params import :data:`LORA_TARGETS`).
"""

from __future__ import annotations

import functools
import inspect

ARCHITECTURE = "Emu3ForConditionalGeneration"

# LoRA on the language model's attention projections only (a plain q/k/v/o list would also hit
# the image tokenizer's attention block, whose projections share those names). A regex over
# module names (peft full-match): the default of vla.lora.target_modules.
LORA_TARGETS = r".*text_model\.layers\.\d+\.self_attn\.(q_proj|k_proj|v_proj|o_proj)"


def model_class():
    from transformers import Emu3ForConditionalGeneration

    return Emu3ForConditionalGeneration


def text_model(backbone):
    """The causal language model: ``(inputs_embeds | input_ids, attention_mask) -> last_hidden_state``."""
    return backbone.model.text_model


def hidden_size(backbone) -> int:
    return backbone.config.text_config.hidden_size


def lm_head(backbone):
    return backbone.lm_head


def language_parameters(backbone) -> list:
    """What ``vla.tune = full`` trains: the language model (embeddings, layers) and its LM head."""
    return [*text_model(backbone).parameters(), *lm_head(backbone).parameters()]


def image_tokenizer(backbone):
    """The VQ image tokenizer (Emu3VQVAE): encoder, quant_conv, quantize, post_quant_conv, decoder."""
    return backbone.model.vqmodel


def image_token_ids(backbone, pixels):
    """(M, 3, S, S) pixels on the backbone's device -> (M, rows * (cols + 1)) vocabulary ids (the
    VQ codes mapped into the text vocabulary, an end-of-line token after each row)."""
    import torch

    sizes = torch.tensor([list(pixels.shape[-2:])] * len(pixels))
    return backbone.model.get_image_tokens(pixels, sizes).view(len(pixels), -1)


def input_embeddings(backbone):
    return backbone.get_input_embeddings()


def extend_vocabulary(backbone, embedding, head, vocab_size: int) -> None:
    """Install a grown embedding table and LM head (``ar_tokens``' action tokens)."""
    backbone.set_input_embeddings(embedding)
    backbone.lm_head = head
    backbone.config.text_config.vocab_size = vocab_size
    backbone.model.text_model.vocab_size = vocab_size


@functools.cache
def cache_keyword() -> str:
    """The text model's KV-cache argument: transformers 5 renamed ``past_key_values`` to ``cache``
    (the old name warns until 5.40)."""
    from transformers.models.emu3.modeling_emu3 import Emu3TextModel

    return "cache" if "cache" in inspect.signature(Emu3TextModel.forward).parameters else "past_key_values"
