"""Tokenizers: a compact byte-level BPE trained offline with `tokenizers` on the training text (scratch LMs: a
small vocabulary keeps the embedding and softmax cheap on a CPU), or a pretrained LM's own; both get the AdaCoT
and layout special tokens as single tokens."""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path

from tokenizers import Tokenizer, decoders, models, pre_tokenizers, trainers
from transformers import PreTrainedTokenizerFast

THINK_ON, THINK_OFF = "<think_on>", "<think_off>"
ADACOT_TOKENS = (THINK_ON, THINK_OFF, "<think>", "</think>", "<summary>", "</summary>")
# layout: the instruction and memory parts, the goal photo, the temporal indicator before each frame, the action
# query whose hidden state the trajectory head reads
INSTRUCTION, MEMORY, GOAL, FRAME, ACTION = "<instruction>", "<memory>", "<goal>", "<frame>", "<action>"
LAYOUT_TOKENS = (INSTRUCTION, MEMORY, GOAL, FRAME, ACTION)
BOS, EOS, PAD = "<bos>", "<eos>", "<pad>"


def train_bpe(texts: Iterable[str], vocab_size: int) -> PreTrainedTokenizerFast:
    """A byte-level BPE of `vocab_size` tokens learnt from `texts`, with every special token added."""
    specials = [PAD, BOS, EOS, *ADACOT_TOKENS, *LAYOUT_TOKENS]
    tok = Tokenizer(models.BPE())
    tok.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False)
    tok.decoder = decoders.ByteLevel()
    trainer = trainers.BpeTrainer(vocab_size=vocab_size, special_tokens=specials, show_progress=False,
                                  initial_alphabet=pre_tokenizers.ByteLevel.alphabet())
    tok.train_from_iterator(texts, trainer)
    return PreTrainedTokenizerFast(tokenizer_object=tok, bos_token=BOS, eos_token=EOS, pad_token=PAD,
                                   additional_special_tokens=[*ADACOT_TOKENS, *LAYOUT_TOKENS])


def with_special_tokens(tokenizer: PreTrainedTokenizerFast) -> PreTrainedTokenizerFast:
    """A pretrained LM's tokenizer with the AdaCoT and layout tokens added (the LM's embeddings must be resized)."""
    tokenizer.add_special_tokens({"additional_special_tokens": [*ADACOT_TOKENS, *LAYOUT_TOKENS]})
    if tokenizer.pad_token is None:
        tokenizer.pad_token = tokenizer.eos_token
    if tokenizer.bos_token is None:
        tokenizer.bos_token = tokenizer.eos_token
    return tokenizer


def load_tokenizer(path: str | Path) -> PreTrainedTokenizerFast:
    return PreTrainedTokenizerFast.from_pretrained(str(path))


def special_ids(tokenizer: PreTrainedTokenizerFast) -> dict[str, int]:
    """Ids of every special token the model uses, keyed by the token text."""
    names = [BOS, EOS, PAD, *ADACOT_TOKENS, *LAYOUT_TOKENS]
    ids = {name: tokenizer.convert_tokens_to_ids(name) for name in names[3:]}
    ids.update({BOS: tokenizer.bos_token_id, EOS: tokenizer.eos_token_id, PAD: tokenizer.pad_token_id})
    missing = [name for name, i in ids.items() if i is None or i == tokenizer.unk_token_id]
    if missing:
        raise ValueError(f"tokenizer lacks special tokens: {', '.join(missing)}")
    return ids


def encode(tokenizer: PreTrainedTokenizerFast, text: str) -> list[int]:
    return tokenizer(text, add_special_tokens=False)["input_ids"]
