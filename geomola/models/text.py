"""Instruction encoders for the motion encoder: built-in word tokenizer + transformer, stored
sentence embeddings (CALVIN), or a frozen CLIP text model from a local folder.

Each encoder maps a batch of instructions to tokens (B, L, dim) and a padding mask (B, L),
True where a token is padding. Nothing here downloads: the built-in vocabulary is built from
the dataset's own instructions and saved in the run config.
"""

from __future__ import annotations

import re
import zlib
from collections.abc import Sequence
from pathlib import Path

import torch
import torch.nn as nn

from geomola.errors import ConfigError, InputError
from geomola.models.pretrain_presets import TextConfig

PAD, UNK = "<pad>", "<unk>"
_WORD = re.compile(r"[a-z0-9]+|[^\sa-z0-9]")
_WORD_ONLY = re.compile(r"[a-z0-9]+")


def split_words(text: str, punctuation: bool = True) -> list[str]:
    """Lower-cased word (and, unless `punctuation=False`, punctuation) tokens of a sentence."""
    return (_WORD if punctuation else _WORD_ONLY).findall(str(text).lower())


def hash_tokens(texts: list[str], max_len: int, buckets: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Word ids (B, max_len) by a stable hash into `buckets` (0 = padding) and their validity mask:
    the vocabulary-free ids of the policy's instruction tokens (words only, as its checkpoints were
    trained); the motion encoder's `WordTokenizer` maps the same words through a stored vocabulary."""
    ids = torch.zeros(len(texts), max_len, dtype=torch.long)
    for i, text in enumerate(texts):
        for j, word in enumerate(split_words(text, punctuation=False)[:max_len]):
            ids[i, j] = 1 + zlib.crc32(word.encode()) % (buckets - 1)
    return ids, ids > 0


class WordTokenizer:
    """Word-level vocabulary over a dataset's instructions; index 0 pads, 1 is unknown."""

    def __init__(self, words: Sequence[str]):
        self.words = [PAD, UNK] + [w for w in words if w not in (PAD, UNK)]
        self.index = {w: i for i, w in enumerate(self.words)}

    @classmethod
    def from_texts(cls, texts: Sequence[str]) -> WordTokenizer:
        """Vocabulary of every word in texts, sorted (deterministic across runs and ranks)."""
        return cls(sorted({w for t in texts for w in split_words(t)}))

    def vocab(self) -> list[str]:
        """The words to store in the config (without the two special tokens)."""
        return self.words[2:]

    def __len__(self) -> int:
        """Vocabulary size including the special tokens."""
        return len(self.words)

    def encode(self, texts: Sequence[str], max_len: int) -> tuple[torch.Tensor, torch.Tensor]:
        """Ids (B, L) and padding mask (B, L) (True = pad); L = longest text, at most max_len."""
        ids = [[self.index.get(w, 1) for w in split_words(t)][:max_len] or [1] for t in texts]
        length = max(len(i) for i in ids)
        out = torch.zeros(len(ids), length, dtype=torch.long)
        for r, row in enumerate(ids):
            out[r, : len(row)] = torch.tensor(row)
        return out, out == 0


class BuiltinTextEncoder(nn.Module):
    """Word embeddings + learned positions + a small transformer encoder, trained from scratch."""

    def __init__(self, tokenizer: WordTokenizer, dim: int, depth: int, heads: int, max_len: int):
        super().__init__()
        self.tokenizer, self.max_len = tokenizer, max_len
        self.embed = nn.Embedding(len(tokenizer), dim, padding_idx=0)
        self.pos = nn.Parameter(torch.zeros(max_len, dim))
        nn.init.normal_(self.pos, std=0.02)
        layer = nn.TransformerEncoderLayer(dim, heads, dim * 2, dropout=0.0, batch_first=True, norm_first=True)
        self.blocks = nn.TransformerEncoder(layer, depth, enable_nested_tensor=False)

    def forward(self, texts: Sequence[str]) -> tuple[torch.Tensor, torch.Tensor]:
        """Tokens (B, L, dim) and padding mask (B, L) of a batch of instructions."""
        ids, pad = self.tokenizer.encode(texts, self.max_len)
        ids, pad = ids.to(self.pos.device), pad.to(self.pos.device)
        h = self.embed(ids) + self.pos[: ids.shape[1]]
        return self.blocks(h, src_key_padding_mask=pad), pad


class StoredEmbeddingEncoder(nn.Module):
    """A dataset's per-episode sentence embedding (B, D) projected to one token (B, 1, dim)."""

    def __init__(self, in_dim: int, dim: int):
        super().__init__()
        self.in_dim = in_dim
        self.proj = nn.Sequential(nn.LayerNorm(in_dim), nn.Linear(in_dim, dim))

    def forward(self, emb: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """One projected token per sample and an all-False padding mask."""
        if emb.ndim != 2 or emb.shape[1] != self.in_dim:
            raise ValueError(f"stored language embedding must be (B, {self.in_dim}), got {tuple(emb.shape)}")
        tok = self.proj(emb.float()).unsqueeze(1)
        return tok, torch.zeros(tok.shape[:2], dtype=torch.bool, device=tok.device)


class CLIPTextEncoder(nn.Module):
    """A frozen CLIP text model (transformers) from a local folder, its tokens projected to dim."""

    def __init__(self, path: str, dim: int, max_len: int):
        super().__init__()
        try:
            from transformers import CLIPTextModel, CLIPTokenizer
        except ImportError as exc:
            raise ConfigError(
                "text encoder 'clip' needs the `transformers` package (pip install transformers), or use --text builtin"
            ) from exc
        folder = Path(path)
        if not folder.is_dir():
            raise InputError(folder, "CLIP text model folder does not exist")
        try:
            self.tokenizer = CLIPTokenizer.from_pretrained(folder, local_files_only=True)
            self.model = CLIPTextModel.from_pretrained(folder, local_files_only=True)
        except (OSError, ValueError) as exc:
            raise InputError(folder, f"cannot load a CLIP text model: {exc}") from exc
        self.model.requires_grad_(False).eval()
        self.max_len = max_len
        self.proj = nn.Linear(self.model.config.hidden_size, dim)

    def train(self, mode: bool = True) -> CLIPTextEncoder:
        """Keep the CLIP model in eval mode; only the projection trains."""
        super().train(mode)
        self.model.eval()
        return self

    def forward(self, texts: Sequence[str]) -> tuple[torch.Tensor, torch.Tensor]:
        """Projected CLIP token features (B, L, dim) and padding mask."""
        enc = self.tokenizer(list(texts), padding=True, truncation=True, max_length=self.max_len, return_tensors="pt")
        dev = self.proj.weight.device
        with torch.no_grad():
            h = self.model(input_ids=enc.input_ids.to(dev), attention_mask=enc.attention_mask.to(dev)).last_hidden_state
        return self.proj(h), enc.attention_mask.to(dev) == 0


def resolve_text_kind(cfg: TextConfig, has_stored: bool) -> str:
    """The concrete encoder kind: 'auto' becomes 'stored' when embeddings exist, else 'builtin'."""
    kinds = ("auto", "builtin", "stored", "clip", "none")
    if cfg.kind not in kinds:
        raise ConfigError(f"text encoder kind must be one of {kinds}, got {cfg.kind!r}")
    if cfg.kind == "auto":
        return "stored" if has_stored else "builtin"
    return cfg.kind


def build_text_encoder(cfg: TextConfig) -> nn.Module | None:
    """The encoder cfg describes (kind already resolved, vocab / stored_dim filled); None for 'none'."""
    if cfg.kind == "builtin":
        if not cfg.vocab:
            raise ConfigError("built-in text encoder needs a vocabulary (TextConfig.vocab is empty)")
        return BuiltinTextEncoder(WordTokenizer(cfg.vocab), cfg.dim, cfg.depth, cfg.heads, cfg.max_len)
    if cfg.kind == "stored":
        if cfg.stored_dim <= 0:
            raise ConfigError("stored language embeddings need TextConfig.stored_dim > 0")
        return StoredEmbeddingEncoder(cfg.stored_dim, cfg.dim)
    if cfg.kind == "clip":
        if not cfg.clip_path:
            raise ConfigError("text encoder 'clip' needs TextConfig.clip_path (a local folder)")
        return CLIPTextEncoder(cfg.clip_path, cfg.dim, cfg.max_len)
    if cfg.kind == "none":
        return None
    raise ConfigError(f"unresolved text encoder kind {cfg.kind!r}: call resolve_text_kind first")
