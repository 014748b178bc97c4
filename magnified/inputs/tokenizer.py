"""Tokenizers with character offsets: a small number-aware built-in vocabulary, and an HF wrapper."""
from __future__ import annotations

import json
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from magnified.config import TokenizerConfig
from magnified.inputs.prompt import PHRASES
from magnified.errors import MagnifiedError

TOKENIZER_FILE = "tokenizer.json"
BUILTIN_FORMAT = "magnified-builtin-tokenizer"
BUILTIN_VERSION = 1
SPECIAL_TOKENS = ("<pad>", "<bos>", "<eos>", "<unk>")
MAX_INT_PIECE = 99  # [-99, 99] integer parts are single tokens
MAX_COMMA_INT_PIECE = 29  # ", -29" .. ", 29": the y of a waypoint, with its comma, is one token


class TokenizerError(MagnifiedError, ValueError):
    """A tokenizer file is missing, unreadable or inconsistent."""


@dataclass(frozen=True)
class Encoding:
    """ids (L,) token ids; offsets (L,) char [start, end) of each token in the encoded text."""

    ids: list[int]
    offsets: list[tuple[int, int]]


def default_pieces() -> list[str]:
    """The built-in multi-character vocabulary: prompt phrases, separators and number chunks."""

    ints = [f"{sign}{i}" for sign in ("", "-") for i in range(MAX_INT_PIECE + 1)]
    comma_ints = [f", {sign}{i}" for sign in ("", "-") for i in range(MAX_COMMA_INT_PIECE + 1)]
    fracs = [f".{i}" for i in range(10)] + [f".{i:02d}" for i in range(100)]
    words = [" and ", ", ", "and", " ", "-"]
    pieces = list(PHRASES) + words + comma_ints + ints + fracs
    return [p for p in dict.fromkeys(pieces) if len(p) > 1]  # single characters are byte tokens


def _split_pattern(phrases: list[str]) -> re.Pattern:
    """Pre-tokenizer: comma-number, phrase (longest first), integer part, fraction, any one char."""
    alternatives = "|".join(re.escape(p) for p in sorted(phrases, key=len, reverse=True))
    phrase = f"(?:{alternatives})|" if alternatives else ""
    return re.compile(rf", -?[0-9]{{1,2}}|{phrase}-?[0-9]{{1,2}}|\.[0-9]{{1,2}}|.", re.DOTALL)


def _utf8(text: str) -> bytes:
    return text.encode("utf-8", errors="surrogatepass")  # lone surrogates round-trip too


def _text(data: bytes) -> str:
    try:
        return data.decode("utf-8", errors="surrogatepass")
    except UnicodeDecodeError:  # model output may hold byte tokens that are not valid UTF-8
        return data.decode("utf-8", errors="replace")


class BuiltinTokenizer:
    """Greedy longest-match over a fixed vocabulary with a byte fallback.

    ids: 0-3 special (<pad>, <bos>, <eos>, <unk>); 4-259 the 256 bytes (ASCII characters are their
    own bytes); then the multi-character pieces. Every string round-trips exactly; special tokens
    never come from text and decode to nothing.
    """

    kind = "builtin"

    def __init__(self, pieces: list[str] | None = None) -> None:
        pieces = default_pieces() if pieces is None else list(pieces)
        if len(set(pieces)) != len(pieces) or any(len(p) < 2 for p in pieces):
            raise TokenizerError("builtin tokenizer pieces must be unique and at least 2 characters long")
        self.pieces = pieces
        self.num_special = len(SPECIAL_TOKENS)
        self.byte_offset = self.num_special
        self.piece_offset = self.byte_offset + 256
        self.pad_id, self.bos_id, self.eos_id, self.unk_id = range(self.num_special)
        self._piece_ids = {p: self.piece_offset + i for i, p in enumerate(pieces)}
        for b in range(128):
            self._piece_ids[chr(b)] = self.byte_offset + b
        self._id_bytes = [b""] * self.num_special + [bytes([b]) for b in range(256)] + [_utf8(p) for p in pieces]
        self._id_chars = [0] * self.num_special + [1] * 256 + [len(p) for p in pieces]
        self._special_ids = set(range(self.num_special))
        numeric = re.compile(r"(?:, )?-?[0-9]{1,2}|\.[0-9]{1,2}")
        self._pattern = _split_pattern([p for p in pieces if not numeric.fullmatch(p)])
        self._max_piece = max((len(p) for p in pieces), default=1)

    @property
    def vocab_size(self) -> int:
        return self.piece_offset + len(self.pieces)

    def _encode_piece(self, piece: str, start: int, ids: list[int], offsets: list[tuple[int, int]]) -> None:
        """A pre-token not in the vocabulary: greedy longest prefixes, then UTF-8 bytes.

        ", 45" (comma numbers beyond the vocabulary) becomes ", " + "45", not ", 4" + "5".
        """
        i = 2 if piece.startswith(", ") and len(piece) > 2 else 0
        if i:
            ids.append(self._piece_ids[", "])
            offsets.append((start, start + 2))
        while i < len(piece):
            for j in range(min(len(piece), i + self._max_piece), i, -1):
                tid = self._piece_ids.get(piece[i:j])
                if tid is not None:
                    ids.append(tid)
                    offsets.append((start + i, start + j))
                    i = j
                    break
            else:
                for b in _utf8(piece[i]):
                    ids.append(self.byte_offset + b)
                    offsets.append((start + i, start + i + 1))
                i += 1

    def encode(self, text: str) -> Encoding:
        ids: list[int] = []
        offsets: list[tuple[int, int]] = []
        get = self._piece_ids.get
        for m in self._pattern.finditer(text):
            tid = get(m.group())
            if tid is not None:
                ids.append(tid)
                offsets.append(m.span())
            else:
                self._encode_piece(m.group(), m.start(), ids, offsets)
        return Encoding(ids, offsets)

    def _check_ids(self, ids: list[int]) -> None:
        bad = [i for i in ids if not 0 <= i < self.vocab_size]
        if bad:
            raise ValueError(f"token ids outside the vocabulary [0, {self.vocab_size}): {bad[:5]}")

    def decode(self, ids: list[int] | np.ndarray) -> str:
        """Text of `ids`; special tokens decode to nothing."""
        ids = [int(i) for i in ids]
        self._check_ids(ids)
        table = self._id_bytes
        return _text(b"".join([table[i] for i in ids]))

    def decode_with_offsets(self, ids: list[int] | np.ndarray) -> tuple[str, np.ndarray]:
        """decode(ids) and (L, 2) char [start, end) of each token in it (empty for special tokens)."""
        ids = [int(i) for i in ids]
        text = self.decode(ids)
        if all(i < self.byte_offset + 128 or i >= self.piece_offset for i in ids):  # no multi-byte chars
            ends = np.cumsum([self._id_chars[i] for i in ids], dtype=np.int64)
            return text, np.stack([ends - [self._id_chars[i] for i in ids], ends], axis=-1).reshape(-1, 2)
        return text, _offsets_from_bytes([self._id_bytes[i] for i in ids], text)

    def save(self, directory: str | Path) -> Path:
        path = Path(directory) / TOKENIZER_FILE
        path.parent.mkdir(parents=True, exist_ok=True)
        doc = {"format": BUILTIN_FORMAT, "version": BUILTIN_VERSION, "special_tokens": list(SPECIAL_TOKENS),
               "byte_fallback": True, "pieces": self.pieces}
        path.write_text(json.dumps(doc, ensure_ascii=False, indent=0))
        return path

    @classmethod
    def from_json(cls, doc: dict, path: Path) -> "BuiltinTokenizer":
        if doc.get("version") != BUILTIN_VERSION or list(doc.get("special_tokens", [])) != list(SPECIAL_TOKENS):
            raise TokenizerError(f"{path}: unsupported built-in tokenizer version or special tokens")
        pieces = doc.get("pieces")
        if not isinstance(pieces, list) or not all(isinstance(p, str) for p in pieces):
            raise TokenizerError(f"{path}: 'pieces' must be a list of strings")
        try:
            return cls(pieces)
        except TokenizerError as e:
            raise TokenizerError(f"{path}: {e}") from None


def _offsets_from_bytes(token_bytes: list[bytes], text: str) -> np.ndarray:
    """Char spans of tokens given each one's bytes, for `text` = their concatenation decoded."""
    byte_ends = np.cumsum([len(b) for b in token_bytes], dtype=np.int64)
    byte_starts = byte_ends - [len(b) for b in token_bytes]
    if _utf8(text) != b"".join(token_bytes):  # invalid UTF-8 was replaced: spans by prefix decoding
        ends = np.array([len(_text(b"".join(token_bytes[: i + 1]))) for i in range(len(token_bytes))], np.int64)
        starts = np.concatenate([[0], ends[:-1]]).astype(np.int64)
        return np.stack([np.minimum(starts, ends), ends], axis=-1).reshape(-1, 2)
    char_byte_ends = np.cumsum([len(_utf8(c)) for c in text], dtype=np.int64)  # (C,)
    starts = np.searchsorted(char_byte_ends, byte_starts, side="right")  # char holding the first byte
    ends = np.searchsorted(char_byte_ends, byte_ends, side="left") + 1  # char holding the last byte
    ends = np.where(byte_ends > byte_starts, ends, starts)
    return np.stack([starts, ends], axis=-1).astype(np.int64).reshape(-1, 2)


class HFTokenizer:
    """Any Hugging Face `tokenizers.Tokenizer` (or transformers fast tokenizer) behind this interface.

    BOS / EOS / PAD are found among the tokenizer's tokens by their usual spellings unless given;
    a missing PAD falls back to EOS. Offsets come from the HF encoding.
    """

    kind = "hf"
    BOS_NAMES = ("<bos>", "<s>", "[BOS]", "<|begin_of_text|>", "<|startoftext|>", "[CLS]")
    EOS_NAMES = ("<eos>", "</s>", "[EOS]", "<|end_of_text|>", "<|endoftext|>", "[SEP]")
    PAD_NAMES = ("<pad>", "[PAD]", "<|pad|>")

    def __init__(self, tokenizer, bos: str | None = None, eos: str | None = None, pad: str | None = None) -> None:
        self.tokenizer = getattr(tokenizer, "backend_tokenizer", tokenizer)  # unwrap transformers' fast tokenizer
        self.eos_id = self._find(eos, self.EOS_NAMES, "EOS")
        self.bos_id = self._find(bos, self.BOS_NAMES, "BOS", fallback=self.eos_id)
        self.pad_id = self._find(pad, self.PAD_NAMES, "PAD", fallback=self.eos_id)

    def _find(self, given: str | None, names: tuple[str, ...], what: str, fallback: int | None = None) -> int:
        for name in (given,) if given else names:
            tid = self.tokenizer.token_to_id(name)
            if tid is not None:
                return int(tid)
        if fallback is not None and not given:
            return fallback
        raise TokenizerError(f"the Hugging Face tokenizer has no {what} token (looked for {given or names})")

    @property
    def vocab_size(self) -> int:
        return int(self.tokenizer.get_vocab_size(with_added_tokens=True))

    def encode(self, text: str) -> Encoding:
        enc = self.tokenizer.encode(text, add_special_tokens=False)
        return Encoding(list(enc.ids), [tuple(o) for o in enc.offsets])

    def decode(self, ids: list[int] | np.ndarray) -> str:
        return self.tokenizer.decode([int(i) for i in ids], skip_special_tokens=True)

    def decode_with_offsets(self, ids: list[int] | np.ndarray) -> tuple[str, np.ndarray]:
        """decode(ids) and each token's char span in it, from the lengths of decoded prefixes."""
        ids = [int(i) for i in ids]
        ends = np.array([len(self.decode(ids[: i + 1])) for i in range(len(ids))], np.int64)
        starts = np.concatenate([[0], ends[:-1]]).astype(np.int64) if len(ids) else ends
        return self.decode(ids), np.stack([np.minimum(starts, ends), ends], axis=-1).reshape(-1, 2)

    def save(self, directory: str | Path) -> Path:
        path = Path(directory) / TOKENIZER_FILE
        path.parent.mkdir(parents=True, exist_ok=True)
        self.tokenizer.save(str(path))
        return path


Tokenizer = BuiltinTokenizer | HFTokenizer


def special_ids(tokenizer) -> set[int]:
    """The ids of padding, BOS, EOS and (where there is one) the unknown token: they write no text."""
    return {tokenizer.pad_id, tokenizer.bos_id, tokenizer.eos_id, getattr(tokenizer, "unk_id", -1)}


def fraction_tokens(tokenizer) -> np.ndarray:
    """(V,) bool: the tokens whose text starts with the decimal point, which write a number's fraction (".13");
    special tokens are not."""
    special = special_ids(tokenizer)
    return np.array([i not in special and tokenizer.decode([i]).startswith(".") for i in range(tokenizer.vocab_size)])


def load_tokenizer(directory: str | Path) -> Tokenizer:
    """Read DIR/tokenizer.json (or a tokenizer.json path): built-in or Hugging Face, by its content."""
    path = Path(directory)
    if path.is_dir():
        path = path / TOKENIZER_FILE
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise TokenizerError(f"tokenizer file not found: {path}") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise TokenizerError(f"{path}: not a JSON tokenizer file ({e})") from None
    if not isinstance(doc, dict):
        raise TokenizerError(f"{path}: a tokenizer file holds a JSON object")
    if doc.get("format") == BUILTIN_FORMAT:
        return BuiltinTokenizer.from_json(doc, path)
    if "model" in doc:
        from tokenizers import Tokenizer as _HFTokenizer

        try:
            return HFTokenizer(_HFTokenizer.from_file(str(path)))
        except Exception as e:  # the tokenizers library raises its own exception type
            raise TokenizerError(f"{path}: not a readable Hugging Face tokenizer ({e})") from None
    raise TokenizerError(f"{path}: neither a built-in nor a Hugging Face tokenizer.json")


def _build_builtin(cfg: TokenizerConfig) -> Tokenizer:
    return BuiltinTokenizer()


def _build_hf(cfg: TokenizerConfig) -> Tokenizer:
    if not cfg.hf_path:
        raise TokenizerError("tokenizer.kind = hf needs tokenizer.hf_path: a directory holding tokenizer.json")
    tok = load_tokenizer(cfg.hf_path)
    if not isinstance(tok, HFTokenizer):
        raise TokenizerError(f"{cfg.hf_path}: tokenizer.kind = hf but the file holds a built-in tokenizer")
    return tok


TOKENIZER_KINDS = {"builtin": _build_builtin, "hf": _build_hf}


def build_tokenizer(cfg: TokenizerConfig) -> Tokenizer:
    """The tokenizer cfg.kind names (a TOKENIZER_KINDS key)."""
    if cfg.kind not in TOKENIZER_KINDS:
        raise TokenizerError(f"unknown tokenizer kind {cfg.kind!r} (known: {', '.join(sorted(TOKENIZER_KINDS))})")
    return TOKENIZER_KINDS[cfg.kind](cfg)
