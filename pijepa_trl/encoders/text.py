"""Frozen text encoders for instructions: strings -> (tokens (B, L, d), mask (B, L)).

Two implementations share one contract (:class:`TextEncoder`):

- :class:`HashedTextEncoder` (``"navworld"``, the embedded default, no
  download): lower-cased words are hashed (CRC32, stable across runs and
  machines) into ``vocab_size`` buckets, each bucket has a fixed random
  embedding (``torch.Generator().manual_seed(seed)``), and a sinusoidal
  position code is added so that word order is visible. Deterministic, and
  distinct words get (almost surely) distinct, nearly orthogonal tokens, which
  is all a policy trained from scratch on NavWorld's instruction vocabulary needs.
- :class:`T5TextEncoder` (``"t5"``, the paper's): ``T5EncoderModel`` and its
  tokenizer from a local folder, padded/truncated to ``length`` tokens.

Both are frozen (no parameters, eval mode forced) and run on the module's device.
"""

from __future__ import annotations

import json
import math
import os
import re
import zlib
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import torch
from torch import nn

from pijepa_trl.encoders.checkpoints import quiet_transformers

_WORD = re.compile(r"[a-z0-9]+")


def _as_list(texts: str | Sequence[str]) -> list[str]:
    if isinstance(texts, str):
        return [texts]
    texts = list(texts)
    bad = [t for t in texts if not isinstance(t, str)]
    if bad:
        raise ValueError(
            f"instructions: expected a list of str, found items of type {type(bad[0]).__name__}"
        )
    return texts


class TextEncoder(nn.Module):
    """Base class: ``forward(texts) -> (tokens (B, L, dim) float32, mask (B, L) bool)``.

    ``mask`` is True where a token is real; padded tokens are zero. A single
    string is treated as a batch of one.
    """

    #: Tokens per instruction (L).
    length: int
    #: Channels per token (d_text).
    dim: int

    def train(self, mode: bool = True) -> TextEncoder:
        """No-op: frozen encoders stay in eval mode."""
        return super().train(False)

    @property
    def device(self) -> torch.device:
        """Device the encoder runs on."""
        for buf in self.buffers():
            return buf.device
        return torch.device("cpu")

    def spec(self) -> dict:
        """How it was built (name, weights, options), JSON-serialisable."""
        raise NotImplementedError


@dataclass
class HashedTextConfig:
    """Options of the embedded hashed-word text encoder."""

    length: int = 16
    """Tokens per instruction (L); longer instructions are truncated."""
    dim: int = 64
    """Channels per token."""
    vocab_size: int = 4096
    """Hash buckets; distinct words collide with probability about 1 / vocab_size."""
    seed: int = 0
    """Seed of the embedding table."""

    def __post_init__(self) -> None:
        for name in ("length", "dim", "vocab_size"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, found {getattr(self, name)}")


class HashedTextEncoder(TextEncoder):
    """Deterministic hashed word embeddings plus sinusoidal positions.

    An empty instruction becomes one ``<empty>`` token, so the mask always has
    at least one True per row (attention over an all-masked row would be NaN).

    Example:
        >>> enc = HashedTextEncoder()
        >>> tokens, mask = enc(["turn left", "go forward to the red pillar"])
        >>> tokens.shape, mask.sum(1).tolist()
        (torch.Size([2, 16, 64]), [2, 6])
        >>> bool(torch.equal(enc(["Turn LEFT!"])[0], enc(["turn left"])[0]))
        True
    """

    def __init__(self, *, config: HashedTextConfig | None = None):
        super().__init__()
        self.config = config = config or HashedTextConfig()
        self.length, self.dim = config.length, config.dim
        gen = torch.Generator().manual_seed(config.seed)
        table = torch.randn(config.vocab_size, config.dim, generator=gen)  # (V, d)
        self.register_buffer("table", table, persistent=False)
        pos = torch.arange(config.length, dtype=torch.float32)[:, None]  # (L, 1)
        freq = torch.exp(-math.log(1e4) * torch.arange(0, config.dim, 2).float() / config.dim)
        pe = torch.zeros(config.length, config.dim)
        pe[:, 0::2] = torch.sin(pos * freq)
        pe[:, 1::2] = torch.cos(pos * freq)[:, : config.dim // 2]
        self.register_buffer("positions", pe, persistent=False)  # (L, d)

    def token_ids(self, text: str) -> list[int]:
        """Bucket ids of the words of ``text`` (lower-cased, punctuation dropped), truncated to L."""
        words = _WORD.findall(text.lower()) or ["<empty>"]
        return [zlib.crc32(w.encode()) % self.config.vocab_size for w in words[: self.length]]

    @torch.no_grad()
    def forward(self, texts: str | Sequence[str]) -> tuple[torch.Tensor, torch.Tensor]:
        texts = _as_list(texts)
        ids = torch.zeros(len(texts), self.length, dtype=torch.long)
        mask = torch.zeros(len(texts), self.length, dtype=torch.bool)
        for row, text in enumerate(texts):
            tok = self.token_ids(text)
            ids[row, : len(tok)] = torch.tensor(tok)
            mask[row, : len(tok)] = True
        ids, mask = ids.to(self.device), mask.to(self.device)
        tokens = self.table[ids] + self.positions  # (B, L, d)
        tokens = tokens * mask[..., None]
        return tokens, mask

    def spec(self) -> dict:
        c = self.config
        return {
            "name": "navworld",
            "weights": None,
            "options": {
                "length": c.length,
                "dim": c.dim,
                "vocab_size": c.vocab_size,
                "seed": c.seed,
            },
        }


class T5TextEncoder(TextEncoder):
    """``T5EncoderModel`` + tokenizer from a local folder (no download), frozen.

    Args:
        folder: a folder written by ``save_pretrained`` holding the T5 (encoder or
            full) model and its tokenizer (``tokenizer.json`` / ``spiece.model``).
        length: tokens per instruction (L = 16, the paper's); padded or truncated.
        dtype: dtype the model runs in (outputs are float32).
    """

    def __init__(
        self, *, folder: str | os.PathLike, length: int = 16, dtype: torch.dtype = torch.float32
    ):
        super().__init__()
        try:
            from transformers import AutoTokenizer, T5EncoderModel
        except ImportError as e:  # pragma: no cover - depends on the install
            raise ImportError(
                "the T5 text encoder needs transformers: pip install 'pijepa-trl[hf]'"
            ) from e
        folder = Path(folder)
        if not (folder / "config.json").exists():
            raise FileNotFoundError(
                f"{folder}: expected a T5 folder written by save_pretrained (no config.json)"
            )
        if length < 1:
            raise ValueError(f"length must be >= 1, found {length}")
        self.folder, self.length = folder, int(length)
        self.tokenizer = AutoTokenizer.from_pretrained(folder, local_files_only=True)
        with quiet_transformers():
            model = T5EncoderModel.from_pretrained(folder, local_files_only=True, dtype=dtype)
        self.dim = int(model.config.d_model)
        for p in model.parameters():
            p.requires_grad_(False)
        # HF modules look their dtype up through parameters(), so the model keeps its
        # (frozen) parameters but is not registered as a submodule: it stays out of
        # .parameters() and .state_dict() of this encoder and of every parent.
        # _apply below still moves it with .to(device).
        object.__setattr__(self, "_model", model.eval())

    @property
    def model(self):
        """The wrapped (hidden, frozen) ``T5EncoderModel``."""
        return self._model

    def _apply(self, fn, recurse: bool = True):
        super()._apply(fn, recurse)
        self._model._apply(fn, recurse)
        return self

    @property
    def device(self) -> torch.device:
        return self._model.device

    @torch.no_grad()
    def forward(self, texts: str | Sequence[str]) -> tuple[torch.Tensor, torch.Tensor]:
        texts = _as_list(texts)
        batch = self.tokenizer(
            texts,
            padding="max_length",
            truncation=True,
            max_length=self.length,
            return_tensors="pt",
        )
        ids = batch["input_ids"].to(self.device)
        mask = batch["attention_mask"].to(self.device).bool()
        tokens = self.model(
            input_ids=ids, attention_mask=mask.long()
        ).last_hidden_state  # (B, L, d)
        tokens = tokens.float() * mask[..., None]
        return tokens, mask

    def spec(self) -> dict:
        return {"name": "t5", "weights": str(self.folder), "options": {"length": self.length}}


def load_text_encoder(
    name: str = "navworld", weights: str | os.PathLike | None = None, **options
) -> TextEncoder:
    """Build a frozen text encoder by name.

    Args:
        name: ``"navworld"`` (embedded, no download; options of
            :class:`HashedTextConfig`) or ``"t5"`` (``weights`` = a local folder;
            options ``length``, ``dtype``).
        weights: the T5 folder; must be None for ``"navworld"``.
        **options: per-encoder options (``length=16`` for both).

    Example:
        >>> enc = load_text_encoder("navworld", length=8, dim=32)
        >>> [t.shape for t in enc(["stop"])]
        [torch.Size([1, 8, 32]), torch.Size([1, 8])]
    """
    device = options.pop("device", None)
    check_text_encoder(name, weights)
    if name == "navworld":
        enc = HashedTextEncoder(config=HashedTextConfig(**options))
    else:
        enc = T5TextEncoder(folder=weights, **options)
    return enc.to(device) if device is not None else enc


def _check_t5_folder(folder: Path) -> None:
    """What ``save_pretrained`` leaves in a T5 folder, read before the model is: its
    ``config.json`` of a T5 model and a tokenizer file."""
    config = folder / "config.json"
    try:
        model_type = json.loads(config.read_text()).get("model_type")
    except (OSError, ValueError, AttributeError) as e:
        raise ValueError(
            f"text encoder 't5': expected a folder written by save_pretrained, found {folder} "
            f"without a readable config.json ({type(e).__name__})"
        ) from None
    if not isinstance(model_type, str) or "t5" not in model_type:
        raise ValueError(
            f"text encoder 't5': expected a T5 model in {folder}, found model_type {model_type!r}"
        )
    if not any((folder / name).is_file() for name in _T5_TOKENIZER_FILES):
        raise ValueError(
            f"text encoder 't5': expected a tokenizer in {folder} (one of "
            f"{list(_T5_TOKENIZER_FILES)}), found none"
        )


#: Files of a saved T5 tokenizer (the fast one's, or the SentencePiece model).
_T5_TOKENIZER_FILES = ("tokenizer.json", "spiece.model")


def check_text_encoder(name: str, weights: str | os.PathLike | None) -> None:
    """Raise ``ValueError`` unless ``name`` and ``weights`` can build a text encoder: the
    embedded one takes no weights, T5 needs an existing local folder (nothing is downloaded)."""
    if name == "navworld":
        if weights is not None:
            raise ValueError(
                f"text encoder 'navworld' is embedded and takes no weights, found {weights!r}"
            )
    elif name == "t5":
        if weights is None:
            raise ValueError(
                "text encoder 't5' needs weights=<local folder with the T5 model and tokenizer>"
            )
        if not os.path.isdir(weights):
            raise ValueError(
                f"text encoder 't5': expected its weights in an existing folder, found {str(weights)!r}"
            )
        _check_t5_folder(Path(weights))
    else:
        raise ValueError(f"unknown text encoder {name!r}; expected 'navworld' or 't5'")


__all__ = [
    "HashedTextConfig",
    "HashedTextEncoder",
    "T5TextEncoder",
    "TextEncoder",
    "check_text_encoder",
    "load_text_encoder",
]
