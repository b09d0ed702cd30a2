"""Instruction encoders: word vocabulary, built-in transformer, stored embeddings, CLIP option."""

from __future__ import annotations

import importlib.util

import pytest
import torch

from geomola.errors import ConfigError
from geomola.models.pretrain_presets import TextConfig, config_from_dict, config_to_dict
from geomola.models.text import (
    BuiltinTextEncoder,
    StoredEmbeddingEncoder,
    WordTokenizer,
    build_text_encoder,
    resolve_text_kind,
    split_words,
)

torch.set_num_threads(1)


def test_split_words():
    assert split_words("Open the Drawer, slowly!") == ["open", "the", "drawer", ",", "slowly", "!"]


def test_vocabulary_and_ids_known():
    tok = WordTokenizer.from_texts(["Open the drawer.", "close the drawer"])
    assert tok.vocab() == [".", "close", "drawer", "open", "the"]
    ids, pad = tok.encode(["open the box", "close the drawer ."], max_len=8)
    # <pad>=0 <unk>=1 .=2 close=3 drawer=4 open=5 the=6
    assert ids.tolist() == [[5, 6, 1, 0], [3, 6, 4, 2]]
    assert pad.tolist() == [[False, False, False, True], [False] * 4]
    ids, _ = tok.encode(["close the drawer ."], max_len=2)
    assert ids.tolist() == [[3, 6]]
    assert tok.encode([""], max_len=4)[0].tolist() == [[1]]  # empty text -> one unknown token


def test_builtin_encoder_ignores_padding():
    torch.manual_seed(0)
    tok = WordTokenizer.from_texts(["open the drawer", "push the red button"])
    enc = BuiltinTextEncoder(tok, dim=16, depth=2, heads=4, max_len=10).eval()
    alone, pad_a = enc(["open the drawer"])
    batched, pad_b = enc(["open the drawer", "push the red button"])
    assert alone.shape == (1, 3, 16) and batched.shape == (2, 4, 16)
    assert pad_b[0].tolist() == [False, False, False, True]
    torch.testing.assert_close(batched[0, :3], alone[0], atol=1e-5, rtol=1e-5)


def test_stored_embedding_projection():
    enc = StoredEmbeddingEncoder(384, 32)
    tok, pad = enc(torch.randn(5, 384))
    assert tok.shape == (5, 1, 32) and not pad.any()
    with pytest.raises(ValueError, match="384"):
        enc(torch.randn(5, 100))


def test_resolve_and_build():
    assert resolve_text_kind(TextConfig(kind="auto"), has_stored=True) == "stored"
    assert resolve_text_kind(TextConfig(kind="auto"), has_stored=False) == "builtin"
    with pytest.raises(ConfigError):
        resolve_text_kind(TextConfig(kind="bert"), has_stored=False)
    with pytest.raises(ConfigError, match="vocabulary"):
        build_text_encoder(TextConfig(kind="builtin"))
    with pytest.raises(ConfigError, match="stored_dim"):
        build_text_encoder(TextConfig(kind="stored"))
    assert build_text_encoder(TextConfig(kind="none")) is None
    assert isinstance(build_text_encoder(TextConfig(kind="stored", stored_dim=8, dim=4)), StoredEmbeddingEncoder)


def test_vocabulary_travels_in_the_config():
    tok = WordTokenizer.from_texts(["put the block in the drawer"])
    cfg = TextConfig(kind="builtin", vocab=tok.vocab(), dim=8, heads=2, depth=1)
    again = config_from_dict(TextConfig, config_to_dict(cfg))
    enc = build_text_encoder(again)
    assert torch.equal(enc.tokenizer.encode(["the drawer"], 4)[0], tok.encode(["the drawer"], 4)[0])


@pytest.mark.skipif(importlib.util.find_spec("transformers") is not None, reason="transformers is installed")
def test_clip_without_transformers_is_a_clear_error(tmp_path):
    with pytest.raises(ConfigError, match="transformers"):
        build_text_encoder(TextConfig(kind="clip", clip_path=str(tmp_path)))
