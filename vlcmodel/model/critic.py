"""The critic S(v_1:t, c): CLIP frame features + caption feature -> causal temporal transformer -> score per step.

The temporal transformer sees `[caption, frame_1 .. frame_T]` with learned temporal position and type
embeddings (CLIP4Clip's "tight" aggregation) and a causal mask, so frame t attends to the caption and
frames <= t only: one forward pass gives the score of every prefix, and the score at t is exactly the
score of the video cut at t. That is what lets the RL reward run the temporal part alone on cached
per-frame features. This module knows tensors, not files (see `vlcmodel.model.checkpoint`).
"""

from __future__ import annotations

import math
from contextlib import AbstractContextManager, nullcontext
from dataclasses import asdict, dataclass, field
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from vlcmodel.model.backbones import frame_features, pretrained_part

_MAX_SIZE = 1 << 20  # any width, depth, vocabulary or length in a backbone config (CLIP-L: 1024 wide, 49408 tokens)
_CONFIG_RANGES = (("embed_dim", 1, 1 << 16), ("temporal_layers", 0, 1024), ("temporal_heads", 1, 1024),
                  ("max_frames", 1, 4096), ("image_size", 1, 8192), ("max_text_len", 1, 1 << 16))


@dataclass
class CriticConfig:
    """Everything needed to rebuild the architecture (JSON-serialisable; weights live elsewhere)."""

    clip: str = "tiny"  # a named architecture (vlcmodel.model.backbones) or the hub id / local dir of the backbones
    embed_dim: int = 512  # CLIP projection width = temporal transformer width
    temporal_layers: int = 4
    temporal_heads: int = 8
    max_frames: int = 12
    image_size: int = 224
    text_tower: str | None = None  # HF text-encoder dir used instead of CLIP's text model (provenance)
    text_kind: str = "clip"  # "clip": CLIPTextModelWithProjection; "hf": AutoModel + mean pooling + linear
    max_text_len: int = 32
    vision_kind: str = "clip"  # "clip": CLIPVisionModelWithProjection; "conv": backbones.ConvFrameEncoder;
    # "effnet" / "hf": a pretrained tower (vlcmodel.model.towers) in backbones.ProjectedTower
    vision_config: dict[str, Any] = field(default_factory=dict)  # CLIPVisionConfig.to_dict() or the conv sizes
    text_config: dict[str, Any] = field(default_factory=dict)  # CLIPTextConfig or the HF text config
    pretrained_vision: bool = False  # weights came from a checkpoint (-> the small learning rate)
    pretrained_text: bool = False
    init_logit_scale: float = math.log(1 / 0.07)
    head_init_std: float = 0.02  # std of the score head's initial weights (0: zeros, which collapses: see __init__)
    frame_conditioning: str = "all"  # "all": the score at t sees frames 1..t; "first_last": frames 1 and t (LOReL)
    # "early": the caption is the first token of the temporal transformer (CLIP4Clip's tight design); "late": the
    # transformer sees the frames alone and the caption meets each frame state at the score (a gated bilinear head)
    fusion: str = "early"
    # True: a trainable vector per token of the tokenizer's vocabulary (zero at the start), their mean over the
    # caption's words added to the text feature. A sentence embedding weighs the objects over the verb ("open the
    # door" sits at 0.93 from "close the door"); a word's own vector lets "open" learned on drawers and windows
    # differ from "close" on a new object (docs/critic-learning.md, levers)
    text_words: bool = False

    def __post_init__(self) -> None:
        """A config is data (a checkpoint's, or --model overrides): sizes that make no sense, or that would
        allocate without bound (`hidden_size: 2**31-1`), are one UserError line, not a traceback."""
        from vlcdata.core.errors import UserError

        for name, low, high in _CONFIG_RANGES:
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or not low <= value <= high:
                raise UserError(f"critic config: {name} {value!r} is not an integer in {low}..{high}")
        if self.embed_dim % self.temporal_heads:
            raise UserError(f"critic config: embed_dim {self.embed_dim} is not a multiple of temporal_heads "
                            f"{self.temporal_heads}")
        for part in ("vision_config", "text_config"):
            sizes = getattr(self, part)
            if not isinstance(sizes, dict):
                raise UserError(f"critic config: {part} is not an object")
            for key, value in sizes.items():
                if isinstance(value, int) and not isinstance(value, bool) and \
                        (key.endswith(("_size", "_dim", "_layers", "_heads", "_embeddings", "_channels")) or
                         key.startswith("num_")) and not 0 <= value <= _MAX_SIZE:
                    raise UserError(f"critic config: {part}.{key} {value} is not a size in 0..{_MAX_SIZE}")

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> CriticConfig:
        known = {k: v for k, v in data.items() if k in cls.__dataclass_fields__}
        return cls(**known)


class TemporalBlock(nn.Module):
    """A pre-LN transformer block with CLIP's parameter names (so CLIP text blocks load into it)."""

    def __init__(self, width: int, heads: int) -> None:
        super().__init__()
        if width % heads:
            raise ValueError(f"temporal width {width} is not divisible by {heads} heads")
        self.heads = heads
        self.self_attn = nn.Module()
        self.self_attn.q_proj = nn.Linear(width, width)
        self.self_attn.k_proj = nn.Linear(width, width)
        self.self_attn.v_proj = nn.Linear(width, width)
        self.self_attn.out_proj = nn.Linear(width, width)
        self.layer_norm1 = nn.LayerNorm(width)
        self.mlp = nn.Module()
        self.mlp.fc1 = nn.Linear(width, 4 * width)
        self.mlp.fc2 = nn.Linear(4 * width, width)
        self.layer_norm2 = nn.LayerNorm(width)

    def forward(self, x: Tensor, attn_bias: Tensor) -> Tensor:
        b, n, d = x.shape
        h = self.layer_norm1(x)
        a = self.self_attn

        def split(t: Tensor) -> Tensor:
            return t.view(b, n, self.heads, d // self.heads).transpose(1, 2)

        out = F.scaled_dot_product_attention(split(a.q_proj(h)), split(a.k_proj(h)), split(a.v_proj(h)),
                                             attn_mask=attn_bias)
        x = x + a.out_proj(out.transpose(1, 2).reshape(b, n, d))
        h = self.mlp.fc1(self.layer_norm2(x))
        h = h * torch.sigmoid(1.702 * h)  # quick_gelu, as in CLIP
        return x + self.mlp.fc2(h)


FUSIONS = ("early", "late")  # where the caption enters the temporal side (CriticConfig.fusion)
TEXT_CACHE_ENTRIES = 200_000  # distinct captions a frozen text encoder keeps (~0.3 GB at width 384)


class HFTextTower(nn.Module):
    """Any Hugging Face text encoder (e.g. MiniLM): mean-pooled last hidden state -> linear to embed_dim."""

    def __init__(self, encoder: nn.Module, embed_dim: int) -> None:
        super().__init__()
        self.encoder = encoder
        self.projection = nn.Linear(encoder.config.hidden_size, embed_dim, bias=False)

    def pooled(self, input_ids: Tensor, attention_mask: Tensor) -> Tensor:
        """The encoder's output, mean-pooled over the caption's tokens (what a frozen encoder caches)."""
        hidden = self.encoder(input_ids=input_ids, attention_mask=attention_mask).last_hidden_state
        m = attention_mask.unsqueeze(-1).to(hidden.dtype)
        return (hidden * m).sum(1) / m.sum(1).clamp(min=1.0)

    def forward(self, input_ids: Tensor, attention_mask: Tensor) -> Tensor:
        return self.projection(self.pooled(input_ids, attention_mask))


class VideoLanguageCritic(nn.Module):
    """S(v_1:t, c) for every t in one pass. Build it with `vlcmodel.model.checkpoint.build_critic`."""

    def __init__(self, config: CriticConfig, vision: nn.Module, text: nn.Module, tokenizer: Any) -> None:
        super().__init__()
        self.config = config
        self.image_size = int(config.image_size)
        self.vision = vision  # CLIPVisionModelWithProjection or ConvFrameEncoder (vlcmodel.model.backbones)
        self.text = text  # CLIPTextModelWithProjection or HFTextTower
        self.tokenizer = tokenizer
        d = config.embed_dim
        self.position_embedding = nn.Parameter(torch.zeros(config.max_frames + 1, d))
        self.type_embedding = nn.Parameter(torch.zeros(2, d))  # 0: caption token, 1: frame token
        nn.init.normal_(self.position_embedding, std=0.01)
        nn.init.normal_(self.type_embedding, std=0.01)
        self.blocks = nn.ModuleList(TemporalBlock(d, config.temporal_heads) for _ in range(config.temporal_layers))
        self.final_norm = nn.LayerNorm(d)
        self.head = nn.Linear(d, 1)
        # CLIP4Clip's initialisation (normal, std 0.02). A zero head passes no gradient to the encoders until it
        # has grown, and weight decay keeps it small: the critic collapses (docs/critic-learning.md)
        nn.init.normal_(self.head.weight, std=float(config.head_init_std))
        nn.init.zeros_(self.head.bias)
        self.logit_scale = nn.Parameter(torch.tensor(float(config.init_logit_scale)))
        self.compute_dtype: torch.dtype | None = None  # set_precision; None: fp32, or whatever autocast is active
        self._text_cache: dict[str, Tensor] | None = None  # freeze_text_encoder: caption -> frozen encoder output
        self.words: nn.Embedding | None = None
        if config.text_words:
            self.words = nn.Embedding(len(tokenizer), d)
            nn.init.zeros_(self.words.weight)  # starts as the plain sentence feature; unseen words stay at zero
            self.register_buffer("_special_ids", torch.tensor(sorted(set(tokenizer.all_special_ids)), dtype=torch.long),
                                 persistent=False)

    def set_precision(self, precision: str) -> VideoLanguageCritic:
        """"bf16": every forward runs under bf16 autocast (the head stays fp32); "fp32": no autocast of its own.

        What `vlcmodel score`, the evaluations and the RL reward use (`vlcmodel.model.device`); the trainer
        autocasts around the whole step instead."""
        if precision not in ("fp32", "bf16"):
            raise ValueError(f"precision {precision!r}: fp32 or bf16")
        self.compute_dtype = torch.bfloat16 if precision == "bf16" else None
        return self

    def _autocast(self) -> AbstractContextManager:
        if self.compute_dtype is None:
            return nullcontext()
        return torch.autocast(self.device.type, dtype=self.compute_dtype)

    # -- encoders ---------------------------------------------------------------------------------
    @property
    def device(self) -> torch.device:
        return self.head.weight.device

    def tokenize(self, captions: list[str]) -> dict[str, Tensor]:
        tok = self.tokenizer(list(captions), padding=True, truncation=True, max_length=self.config.max_text_len,
                             return_tensors="pt")
        device = self.device
        if device.type != "cuda":
            return {"input_ids": tok["input_ids"].to(device), "attention_mask": tok["attention_mask"].to(device)}
        both = torch.stack([tok["input_ids"], tok["attention_mask"].to(tok["input_ids"].dtype)]).pin_memory()
        ids, att = both.to(device, non_blocking=True)  # one pinned copy; the step does not wait for it
        return {"input_ids": ids, "attention_mask": att}

    def frozen_text_part(self) -> nn.Module:
        """The text side's pretrained encoder: MiniLM's transformer (its new projection stays trainable), or the
        whole CLIP text model, whose projection is pretrained too."""
        return self.text.encoder if isinstance(self.text, HFTextTower) else self.text

    def freeze_text_encoder(self) -> None:
        """No gradient for `frozen_text_part`, and each caption's output from it is computed once (in eval mode,
        without dropout) and kept: a training step then runs no text encoder at all once its captions are known,
        which is most of a step when the frames come as stored features."""
        for p in self.frozen_text_part().parameters():
            p.requires_grad_(False)
        self._text_cache = {}

    def _frozen_text(self, captions: list[str]) -> Tensor:
        cache = self._text_cache
        assert cache is not None
        missing = [c for c in dict.fromkeys(captions) if c not in cache]
        if missing:
            if len(cache) + len(missing) > TEXT_CACHE_ENTRIES:
                cache.clear()  # a bound on memory for data with very many distinct captions
                missing = list(dict.fromkeys(captions))
            part = self.frozen_text_part()
            was_training = part.training
            part.eval()
            try:
                with torch.no_grad(), self._autocast():
                    tok = self.tokenize(missing)
                    out = (self.text(**tok).text_embeds if self.config.text_kind == "clip"
                           else self.text.pooled(**tok))
            finally:
                part.train(was_training)
            cache.update(zip(missing, out.float(), strict=True))
        rows = torch.stack([cache[c] for c in captions])
        if isinstance(self.text, HFTextTower):
            with self._autocast():
                return self.text.projection(rows)
        return rows

    def encode_text(self, captions: list[str]) -> Tensor:
        """[C] captions -> [C, D] caption features."""
        if self._text_cache is not None:
            return self._with_words(self._frozen_text(captions), captions)
        tok = self.tokenize(captions)
        with self._autocast():
            out = self.text(**tok).text_embeds if self.config.text_kind == "clip" else self.text(**tok)
        return self._with_words(out, captions, tok)

    def _with_words(self, sentence: Tensor, captions: list[str], tok: dict[str, Tensor] | None = None) -> Tensor:
        """The sentence feature plus the mean of the caption's word vectors (`CriticConfig.text_words`)."""
        if self.words is None:
            return sentence
        tok = tok if tok is not None else self.tokenize(captions)
        ids = tok["input_ids"]
        keep = tok["attention_mask"].bool() & ~torch.isin(ids, self._special_ids)
        vectors = self.words(ids) * keep.unsqueeze(-1)
        bag = vectors.sum(1) / keep.sum(1, keepdim=True).clamp(min=1)
        return sentence + bag.to(sentence.dtype)

    def encode_frames(self, pixels: Tensor) -> Tensor:
        """[B, T, 3, S, S] normalised pixels -> [B, T, D] frame features (frames are independent)."""
        b, t = pixels.shape[:2]
        with self._autocast():
            feats = frame_features(self.vision, pixels.reshape(b * t, *pixels.shape[2:]))
        return feats.reshape(b, t, -1)

    # -- temporal part ----------------------------------------------------------------------------
    def score_features(self, text: Tensor, frames: Tensor, mask: Tensor | None = None) -> Tensor:
        """Paired rows: text [B, D], frames [B, T, D], mask [B, T] -> [B, T], score of v_1:t with c_b.

        Causal: the score at t depends on the caption and frames <= t only. Masked (padded) frames are
        never attended to, so their own scores are meaningless and must be ignored by the caller.
        With `frame_conditioning` "first_last" (the LOReL baseline) the score at t sees frames 1 and t only.
        """
        b, t, d = frames.shape
        if t > self.config.max_frames:
            raise ValueError(f"{t} frames > max_frames {self.config.max_frames}")
        with self._autocast():
            return self._score_conditioned(text, frames, mask)

    def _score_conditioned(self, text: Tensor, frames: Tensor, mask: Tensor | None) -> Tensor:
        b, t, d = frames.shape
        if self.config.frame_conditioning == "first_last":
            pairs = torch.stack([frames[:, :1].expand(b, t, d), frames], dim=2).reshape(b * t, 2, d)
            rows_text = text[:, None, :].expand(b, t, text.shape[-1]).reshape(b * t, -1)
            return self._score_sequence(rows_text, pairs, None)[:, -1].view(b, t)
        return self._score_sequence(text, frames, mask)

    def _score_sequence(self, text: Tensor, frames: Tensor, mask: Tensor | None) -> Tensor:
        b, t, d = frames.shape
        text = F.normalize(text.float(), dim=-1).to(frames.dtype)
        frames = F.normalize(frames, dim=-1)
        if self.config.fusion == "late":
            return self._score_late(text, frames, mask)
        x = torch.cat([text[:, None, :], frames], dim=1)  # [B, 1 + T, D]
        types = torch.ones(t + 1, dtype=torch.long, device=x.device)
        types[0] = 0
        x = x + self.position_embedding[: t + 1].to(x.dtype) + self.type_embedding[types].to(x.dtype)
        allowed = torch.ones(t + 1, t + 1, dtype=torch.bool, device=x.device).tril()[None].expand(b, -1, -1)
        if mask is not None:
            keys = torch.cat([torch.ones(b, 1, dtype=torch.bool, device=x.device), mask.to(x.device).bool()], 1)
            eye = torch.eye(t + 1, dtype=torch.bool, device=x.device)[None]
            allowed = (allowed & keys[:, None, :]) | eye  # a padded query still attends to itself (no NaN)
        bias = torch.zeros(allowed.shape, dtype=x.dtype, device=x.device).masked_fill(~allowed, float("-inf"))
        bias = bias[:, None]  # [B, 1, L, L], broadcast over heads
        for block in self.blocks:
            x = block(x, bias)
        return self._head(x[:, 1:])

    def _score_late(self, text: Tensor, frames: Tensor, mask: Tensor | None) -> Tensor:
        """Late fusion: a causal transformer over the frames alone (positions 1..T, as in early fusion), then
        head(norm(h_t) * c * sqrt(D)): the caption, unit-norm, gates each feature of the frame state."""
        b, t, d = frames.shape
        x = frames + self.position_embedding[1 : t + 1].to(frames.dtype) + self.type_embedding[1].to(frames.dtype)
        allowed = torch.ones(t, t, dtype=torch.bool, device=x.device).tril()[None].expand(b, -1, -1)
        if mask is not None:
            eye = torch.eye(t, dtype=torch.bool, device=x.device)[None]
            allowed = (allowed & mask.to(x.device).bool()[:, None, :]) | eye
        bias = torch.zeros(allowed.shape, dtype=x.dtype, device=x.device).masked_fill(~allowed, float("-inf"))[:, None]
        for block in self.blocks:
            x = block(x, bias)
        with torch.autocast(x.device.type, enabled=False):
            gated = self.final_norm(x.float()) * (text.float()[:, None, :] * math.sqrt(d))
            return self.head(gated).squeeze(-1)

    def _head(self, x: Tensor) -> Tensor:
        """final_norm and the score head in fp32, also under bf16 autocast: bf16 scores are spaced ~0.008 near 1,
        coarser than the neighbouring-step differences the ranking loss compares and than validation's ties."""
        with torch.autocast(x.device.type, enabled=False):
            return self.head(self.final_norm(x.float())).squeeze(-1)

    def score_matrix(self, text: Tensor, frames: Tensor, mask: Tensor | None = None) -> Tensor:
        """Every caption against every video: text [C, D], frames [V, T, D] -> [C, V, T]."""
        c, (v, t, d) = text.shape[0], frames.shape
        rows_text = text[:, None, :].expand(c, v, text.shape[-1]).reshape(c * v, -1)
        rows_frames = frames[None].expand(c, v, t, d).reshape(c * v, t, d)
        rows_mask = None if mask is None else mask[None].expand(c, v, t).reshape(c * v, t)
        return self.score_features(rows_text, rows_frames, rows_mask).view(c, v, t)

    def forward(self, pixels: Tensor, captions: list[str], mask: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """Unique captions x videos: returns (scores [C, V, T], logit scale). What DDP wraps."""
        scores = self.score_matrix(self.encode_text(captions), self.encode_frames(pixels), mask)
        return scores, self.logit_scale

    # -- bookkeeping ------------------------------------------------------------------------------
    def pretrained_parameters(self) -> set[int]:
        """ids of parameters loaded from pretrained backbones (they get the small learning rate)."""
        ids: set[int] = set()
        if self.config.pretrained_vision:
            ids |= {id(p) for p in pretrained_part(self.vision).parameters()}
        if self.config.pretrained_text:
            tower = self.text.encoder if isinstance(self.text, HFTextTower) else self.text
            ids |= {id(p) for p in tower.parameters()}  # with CLIP this includes its (pretrained) text projection
        return ids


def last_valid_index(mask: Tensor) -> Tensor:
    """[B, T] bool mask (valid frames first) -> [B] index of the last valid frame."""
    return (mask.long().sum(-1) - 1).clamp(min=0)
