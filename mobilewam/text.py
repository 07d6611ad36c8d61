"""Frozen text encoder (UMT5 encoder, as Wan2.2 uses): instruction strings -> per-token embeddings.

``load_text_encoder(spec)``:
  * ``"debug"`` / ``"debug:D"`` - a tiny random ``transformers.UMT5EncoderModel`` (seeded, deterministic; ``d_model`` default 32
    = the debug model's ``world.text_dim``) with a byte-level tokenizer built locally with the ``tokenizers``
    package (256 byte symbols + <pad>/</s>/<unk>, no merges, no hub files).
  * a local diffusers / Wan folder holding ``text_encoder/`` (UMT5EncoderModel) and ``tokenizer/`` subfolders,
    loaded with ``local_files_only=True`` (HF_HUB_OFFLINE semantics: the hub is never reached).

Convention (the Wan pipeline's): prompts are whitespace-cleaned, tokenised with an EOS, truncated to
``max_len`` (512), encoded with an attention mask, and each embedding is CUT to the prompt's real token count;
training zero-pads to ``text_len`` later. ``encode`` returns one ``(L_i, dim)`` float32 array per prompt.
``batch_size`` defaults to 1 so a prompt's embedding never depends on which prompts share its batch (padding
changes results at ~1e-7): datasets stay byte-identical across resumed runs.

Identity (``text_identity(spec)``, ``TextEncoder.identity()``): kind (``debug`` | ``umt5``), embedding width and
a sha256 of the encoder config, read from the config alone; datasets record it, training checks the width (and,
for a pretrained world expert, that the encoder is a real one).
"""
from __future__ import annotations

import html
import os
import re
from dataclasses import asdict, dataclass

import numpy as np
import torch

PAD, EOS, UNK = 0, 1, 2


def clean_prompt(text: str) -> str:
    """Wan's prompt_clean without ftfy: unescape HTML entities, collapse whitespace, strip."""
    if not isinstance(text, str):
        raise TypeError(f"instruction must be a string, got {type(text).__name__}")
    return re.sub(r"\s+", " ", html.unescape(html.unescape(text))).strip()


@dataclass
class DebugTextConfig:
    d_model: int = 32
    num_layers: int = 2
    num_heads: int = 4
    d_ff: int = 64
    seed: int = 0

    def __post_init__(self):
        if self.d_model < 1 or self.d_model % self.num_heads:
            raise ValueError(f"debug text d_model ({self.d_model}) must be a positive multiple of num_heads "
                             f"({self.num_heads})")
        if self.num_layers < 1 or self.d_ff < 1:
            raise ValueError("debug text num_layers and d_ff must be >= 1")


def byte_tokenizer():
    """A byte-level ``tokenizers.Tokenizer``: every UTF-8 byte is one token; '</s>' appended."""
    from tokenizers import Tokenizer, decoders, models, pre_tokenizers, processors

    vocab = {"<pad>": PAD, "</s>": EOS, "<unk>": UNK}
    for i, ch in enumerate(sorted(pre_tokenizers.ByteLevel.alphabet())):
        vocab[ch] = 3 + i
    tok = Tokenizer(models.BPE(vocab=vocab, merges=[], unk_token="<unk>"))
    tok.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False, use_regex=True)
    tok.decoder = decoders.ByteLevel()
    tok.post_processor = processors.TemplateProcessing(single="$A </s>", special_tokens=[("</s>", EOS)])
    return tok


class TextEncoder:
    """Frozen eval-mode UMT5 encoder + tokenizer. ``tokenize(texts, max_len) -> (ids, mask)`` (B, L) int64."""

    def __init__(self, model, tokenize, spec: str, device="cpu", max_len: int = 512, batch_size: int = 1):
        if max_len < 1 or batch_size < 1:
            raise ValueError("max_len and batch_size must be >= 1")
        self.model = model.to(device).eval().requires_grad_(False)
        self._tokenize = tokenize
        self.spec, self.device, self.max_len, self.batch_size = spec, torch.device(device), max_len, batch_size
        self.dim = int(model.config.d_model)

    @torch.no_grad()
    def encode(self, texts: list[str]) -> list[np.ndarray]:
        """texts -> [(L_i, dim) float32], L_i = real token count (EOS included, at most max_len)."""
        if isinstance(texts, str):
            raise TypeError("encode takes a list of strings, not one string")
        out: list[np.ndarray] = []
        cleaned = [clean_prompt(t) for t in texts]
        for i in range(0, len(cleaned), self.batch_size):
            ids, mask = self._tokenize(cleaned[i:i + self.batch_size], self.max_len)  # (b, L)
            ids, mask = ids.to(self.device), mask.to(self.device)
            hidden = self.model(input_ids=ids, attention_mask=mask).last_hidden_state.float()  # (b, L, dim)
            for row, n in zip(hidden, mask.sum(dim=1).tolist()):
                out.append(row[:n].cpu().numpy().astype(np.float32))
        return out

    def identity(self) -> dict:
        """What a dataset records about this encoder (``text_identity``)."""
        return text_identity(self.spec, getattr(self, "debug_cfg", None))

    def __repr__(self) -> str:
        return f"TextEncoder(spec={self.spec!r}, dim={self.dim})"


def _debug_spec_config(spec: str) -> DebugTextConfig:
    if spec == "debug":
        return DebugTextConfig()
    try:
        return DebugTextConfig(d_model=int(spec.split(":", 1)[1]))
    except ValueError:
        raise ValueError(f"text encoder spec {spec!r}: expected 'debug' or 'debug:D_MODEL'") from None


def text_identity(spec: str, debug: DebugTextConfig | None = None) -> dict:
    """{spec, kind, dim, config_sha256} of the encoder ``load_text_encoder(spec)`` would load (config only)."""
    from mobilewam.vae import config_sha256

    if spec == "debug" or spec.startswith("debug:"):
        cfg = asdict(debug or _debug_spec_config(spec))
        return {"spec": spec, "kind": "debug", "dim": cfg["d_model"], "config_sha256": config_sha256(cfg)}
    path = os.path.join(spec, "text_encoder", "config.json")
    if not os.path.isfile(path):
        raise FileNotFoundError(f"text encoder spec {spec!r}: expected 'debug' or a local Wan/diffusers folder "
                                f"with text_encoder/; no {path}")
    from mobilewam.runtime.files import read_json_file

    cfg = read_json_file(path)
    return {"spec": os.path.abspath(spec), "kind": "umt5" if cfg.get("model_type") in ("umt5", "t5") else "other",
            "dim": int(cfg["d_model"]), "config_sha256": config_sha256(cfg)}


def _debug_encoder(cfg: DebugTextConfig, device, max_len: int) -> TextEncoder:
    from transformers import UMT5Config, UMT5EncoderModel

    tok = byte_tokenizer()

    def tokenize(texts: list[str], max_len: int):
        encs = [tok.encode(t).ids for t in texts]
        encs = [e[: max_len - 1] + [EOS] if len(e) > max_len else e for e in encs]  # keep EOS when cut
        width = max(len(e) for e in encs)
        ids = torch.full((len(encs), width), PAD, dtype=torch.long)
        mask = torch.zeros((len(encs), width), dtype=torch.long)
        for r, e in enumerate(encs):
            ids[r, : len(e)] = torch.tensor(e)
            mask[r, : len(e)] = 1
        return ids, mask

    mcfg = UMT5Config(vocab_size=tok.get_vocab_size(), d_model=cfg.d_model, d_kv=cfg.d_model // cfg.num_heads,
                      d_ff=cfg.d_ff, num_layers=cfg.num_layers, num_heads=cfg.num_heads,
                      relative_attention_num_buckets=8, feed_forward_proj="gated-gelu", dropout_rate=0.0,
                      pad_token_id=PAD, eos_token_id=EOS, decoder_start_token_id=PAD)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(cfg.seed)
        model = UMT5EncoderModel(mcfg)
    return TextEncoder(model, tokenize, "debug", device, max_len)


def _pretrained_encoder(path: str, device, dtype, max_len: int) -> TextEncoder:
    from transformers import AutoTokenizer, UMT5EncoderModel

    enc_dir, tok_dir = os.path.join(path, "text_encoder"), os.path.join(path, "tokenizer")
    for d in (enc_dir, tok_dir):
        if not os.path.isdir(d):
            raise FileNotFoundError(f"text encoder spec {path!r}: expected 'debug' or a local Wan/diffusers "
                                    f"folder with text_encoder/ and tokenizer/; missing {d}")
    tok = AutoTokenizer.from_pretrained(tok_dir, local_files_only=True)
    model = UMT5EncoderModel.from_pretrained(enc_dir, local_files_only=True, torch_dtype=dtype)

    def tokenize(texts: list[str], max_len: int):
        b = tok(texts, padding="longest", max_length=max_len, truncation=True, add_special_tokens=True,
                return_attention_mask=True, return_tensors="pt")
        return b.input_ids, b.attention_mask

    return TextEncoder(model, tokenize, os.path.abspath(path), device, max_len)


def load_text_encoder(spec: str, *, device="cpu", dtype: torch.dtype = torch.float32, max_len: int = 512,
                      debug: DebugTextConfig | None = None, d_model: int | None = None) -> TextEncoder:
    """``"debug"`` (tiny random, ``d_model`` default 32) or a local Wan/diffusers folder; see module docstring."""
    if not isinstance(spec, str) or not spec:
        raise ValueError(f"text encoder spec must be 'debug' or a local folder path, got {spec!r}")
    if spec == "debug" or spec.startswith("debug:"):
        if spec.startswith("debug:"):
            d_model = _debug_spec_config(spec).d_model
        cfg = debug or DebugTextConfig(**({"d_model": d_model} if d_model else {}))
        enc = _debug_encoder(cfg, device, max_len)
        enc.spec = "debug" if cfg.d_model == 32 else f"debug:{cfg.d_model}"
        enc.debug_cfg = cfg
        return enc
    if not os.path.isdir(spec):
        raise FileNotFoundError(f"text encoder spec {spec!r}: expected 'debug' or a local folder; no such folder")
    return _pretrained_encoder(spec, device, dtype, max_len)
