"""The backbone's text tokenizer.

No tokenizer can be downloaded. With a real Emu3 checkpoint the checkpoint's own tokenizer is
used (``AutoTokenizer.from_pretrained(path, local_files_only=True)``). The embedded tiny profile
trains a small byte-level BPE (``tokenizers``) on the dataset's instruction and VQA text, with
Emu3's special tokens (``<image>``, the end-of-line token ``<|extra_200|>`` and one
``<|visual tokenNNNNNN|>`` per image-codebook entry) so that ``Emu3ImageVocabularyMapping`` works
on its vocabulary exactly as on the real one; it is wrapped as a ``PreTrainedTokenizerFast`` and
saved beside the model.
"""

from __future__ import annotations

from collections.abc import Iterable

from transformers import AutoTokenizer, PreTrainedTokenizerFast

PAD, BOS, EOS, IMAGE, EOL = "<pad>", "<bos>", "<eos>", "<image>", "<|extra_200|>"


def visual_token(i: int) -> str:
    return f"<|visual token{i:06d}|>"


def train_tokenizer(texts: Iterable[str], vocab_size: int, codebook_size: int) -> PreTrainedTokenizerFast:
    """A byte-level BPE trained on ``texts`` plus Emu3's special tokens (deterministic)."""
    from tokenizers import Tokenizer, decoders, models, pre_tokenizers, trainers

    special = [PAD, BOS, EOS, IMAGE, EOL] + [visual_token(i) for i in range(codebook_size)]
    tok = Tokenizer(models.BPE())
    tok.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False)
    tok.decoder = decoders.ByteLevel()
    trainer = trainers.BpeTrainer(
        vocab_size=vocab_size + len(special),
        special_tokens=special,
        initial_alphabet=pre_tokenizers.ByteLevel.alphabet(),
        show_progress=False,
    )
    tok.train_from_iterator(sorted(set(texts)), trainer=trainer)
    return PreTrainedTokenizerFast(tokenizer_object=tok, pad_token=PAD, bos_token=BOS, eos_token=EOS)


def load_tokenizer(path: str):
    """The tokenizer saved in a checkpoint directory; never downloads."""
    tok = AutoTokenizer.from_pretrained(path, local_files_only=True)
    if tok.pad_token is None:
        tok.pad_token = tok.eos_token
    return tok
