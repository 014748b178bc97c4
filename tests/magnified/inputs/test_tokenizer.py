"""Tokenizers: exact round trips, offsets, tokens per waypoint, save/load of both kinds, HF wrapper."""
import functools
import json

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from tokenizers import Tokenizer, decoders, models, pre_tokenizers, trainers

from magnified.config import TokenizerConfig
from magnified.inputs.tokenizer import (BuiltinTokenizer, HFTokenizer, TokenizerError, build_tokenizer, fraction_tokens,
                                        load_tokenizer)
from magnified.inputs.codec import encode_plan


def random_plans(n: int, seed: int = 0, num_waypoints: int = 16) -> list[str]:
    """Plans like the SFT targets: forward progress up to ~100 m, small lateral offsets."""
    rng = np.random.default_rng(seed)
    plans = []
    for _ in range(n):
        speed = rng.uniform(0.0, 14.0)  # [m/s]
        t = np.arange(1, num_waypoints + 1) * 0.5  # [s]
        xy = np.stack([speed * t + rng.normal(0, 0.3, num_waypoints), np.cumsum(rng.normal(0, 0.4, num_waypoints))], 1)
        plans.append(encode_plan(xy))
    return plans


@functools.lru_cache(maxsize=None)
def train_hf_tokenizer(pre_tokenizer: str) -> Tokenizer:
    """A small BPE trained here on generated plans (no download).

    "bytelevel": GPT-2 style (tokens like " and", " -"); "none": no pre-tokenizer, so merges cross
    number and separator boundaries (tokens like ", -0.44" and " and 5.").
    """
    texts = random_plans(300, seed=1)
    if pre_tokenizer == "bytelevel":
        tok = Tokenizer(models.BPE())
        tok.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False)
        tok.decoder = decoders.ByteLevel()
        trainer = trainers.BpeTrainer(vocab_size=400, special_tokens=["<pad>", "<s>", "</s>"], show_progress=False,
                                      initial_alphabet=pre_tokenizers.ByteLevel.alphabet())
    else:
        tok = Tokenizer(models.BPE(unk_token="<unk>"))
        tok.decoder = decoders.Fuse()
        trainer = trainers.BpeTrainer(vocab_size=400, special_tokens=["<pad>", "<s>", "</s>", "<unk>"],
                                      show_progress=False)
    tok.train_from_iterator(texts, trainer)
    return tok


@given(st.text())
@settings(max_examples=300, deadline=None)
def test_builtin_round_trip_any_text(text):
    tok = BuiltinTokenizer()
    enc = tok.encode(text)
    assert tok.decode(enc.ids) == text
    assert len(enc.ids) == len(enc.offsets)
    decoded, offsets = tok.decode_with_offsets(enc.ids)
    assert decoded == text and [tuple(o) for o in offsets.tolist()] == enc.offsets
    for (a, b), (c, _) in zip(enc.offsets, enc.offsets[1:]):
        assert 0 <= a < b <= len(text) and c >= a


def test_builtin_round_trip_edge_cases():
    tok = BuiltinTokenizer()
    for text in ["", "\ud800 lone surrogate", "<eos><pad>", "\x00\x7f\n\t", "é✓𝄞", "-0.00, 123.456 and 05.1"]:
        assert tok.decode(tok.encode(text).ids) == text
    enc = tok.encode("é")  # two UTF-8 bytes, both spanning the one character
    assert len(enc.ids) == 2 and enc.offsets == [(0, 1), (0, 1)]
    assert "<eos>" not in [tok.decode([i]) for i in tok.encode("<eos>").ids]  # text never yields specials
    assert tok.decode([tok.bos_id, *tok.encode("1.00, 2.00").ids, tok.eos_id, tok.pad_id]) == "1.00, 2.00"
    with pytest.raises(ValueError, match="outside the vocabulary"):
        tok.decode([tok.vocab_size])
    text, offsets = tok.decode_with_offsets([tok.byte_offset + 0xC3])  # half a character: replaced
    assert text == "\ufffd" and offsets.tolist() == [[0, 1]]


def test_builtin_vocabulary_and_tokens_per_waypoint():
    tok = BuiltinTokenizer()
    assert tok.vocab_size < 1000
    assert len({tok.pad_id, tok.bos_id, tok.eos_id}) == 3
    plans = random_plans(200)
    per_waypoint = np.mean([len(tok.encode(p).ids) / 16 for p in plans])
    assert per_waypoint <= 5.5  # measured ~5; the ceiling is 8
    enc = tok.encode("4.87, -0.44 and ")
    assert [tok.decode([i]) for i in enc.ids] == ["4", ".87", ", -0", ".44", " and "]
    assert len(tok.encode("-12.34").ids) == 2


def test_fraction_tokens_are_those_after_the_point():
    tok = BuiltinTokenizer()
    frac = fraction_tokens(tok)
    enc = tok.encode("4.87, -0.44 and ")
    assert [bool(frac[i]) for i in enc.ids] == [False, True, False, True, False]
    assert not frac[[tok.pad_id, tok.bos_id, tok.eos_id]].any()
    assert frac.shape == (tok.vocab_size,) and 90 <= frac.sum() < tok.vocab_size // 2


def test_builtin_save_load_and_detection(tmp_path):
    tok = BuiltinTokenizer()
    tok.save(tmp_path / "ckpt")
    loaded = load_tokenizer(tmp_path / "ckpt")
    assert isinstance(loaded, BuiltinTokenizer) and loaded.pieces == tok.pieces
    text = random_plans(1)[0]
    assert loaded.encode(text) == tok.encode(text)
    # A checkpoint keeps its own vocabulary, even one that differs from today's default.
    custom = BuiltinTokenizer(["ab", "abc", "1.5"])
    custom.save(tmp_path / "custom")
    again = load_tokenizer(tmp_path / "custom")
    assert again.vocab_size == custom.vocab_size and again.decode(again.encode("abcab1.5").ids) == "abcab1.5"


def test_load_errors_name_the_file(tmp_path):
    with pytest.raises(TokenizerError, match="not found"):
        load_tokenizer(tmp_path)
    (tmp_path / "tokenizer.json").write_text("{not json")
    with pytest.raises(TokenizerError, match="tokenizer.json: not a JSON"):
        load_tokenizer(tmp_path)
    (tmp_path / "tokenizer.json").write_text(json.dumps({"hello": 1}))
    with pytest.raises(TokenizerError, match="neither a built-in nor"):
        load_tokenizer(tmp_path)
    (tmp_path / "tokenizer.json").write_text(json.dumps({"format": "magnified-builtin-tokenizer", "version": 1,
                                                         "special_tokens": ["<pad>", "<bos>", "<eos>", "<unk>"],
                                                         "pieces": ["ab", "ab"]}))
    with pytest.raises(TokenizerError, match="unique"):
        load_tokenizer(tmp_path)


@pytest.mark.parametrize("pre_tokenizer", ["bytelevel", "none"])
def test_hf_tokenizer_wrapper_save_load(tmp_path, pre_tokenizer):
    tok = HFTokenizer(train_hf_tokenizer(pre_tokenizer))
    assert (tok.pad_id, tok.bos_id, tok.eos_id) == (0, 1, 2)
    text = "4.87, -0.44 and 5.23, -0.53"
    enc = tok.encode(text)
    assert tok.decode(enc.ids) == text
    assert [text[a:b] for a, b in enc.offsets] and "".join(text[a:b] for a, b in enc.offsets) == text
    decoded, offsets = tok.decode_with_offsets(enc.ids)
    assert decoded == text and [tuple(o) for o in offsets.tolist()] == enc.offsets
    tok.save(tmp_path)
    loaded = load_tokenizer(tmp_path)
    assert isinstance(loaded, HFTokenizer) and loaded.encode(text) == enc and loaded.vocab_size == tok.vocab_size
    hf = build_tokenizer(TokenizerConfig(kind="hf", hf_path=str(tmp_path)))
    assert isinstance(hf, HFTokenizer)


def test_build_tokenizer_kinds(tmp_path):
    assert isinstance(build_tokenizer(TokenizerConfig()), BuiltinTokenizer)
    with pytest.raises(TokenizerError, match="needs tokenizer.hf_path"):
        build_tokenizer(TokenizerConfig(kind="hf"))
    with pytest.raises(TokenizerError, match="unknown tokenizer kind"):
        build_tokenizer(TokenizerConfig(kind="sentencepiece"))
    BuiltinTokenizer().save(tmp_path)
    with pytest.raises(TokenizerError, match="holds a built-in"):
        build_tokenizer(TokenizerConfig(kind="hf", hf_path=str(tmp_path)))
