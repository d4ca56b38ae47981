"""Build, save and load critics. A checkpoint is a directory: model.safetensors + config.json + tokenizer files.

Loading never executes pickle: weights are safetensors, the architecture is rebuilt from the JSON
config (no hub access), and the tokenizer is read from its JSON/vocab files in the same directory.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import torch
from safetensors.torch import load_file, save_model

from vlcdata.core import safejson
from vlcdata.core.errors import DataError, UserError
from vlcdata.core.fsutil import staged_dir
from vlcmodel.model.backbones import ARCHITECTURES, architecture, build_vision, vision_config
from vlcmodel.model.critic import CriticConfig, VideoLanguageCritic
from vlcmodel.model.device import resolve_device
from vlcmodel.model.text import (
    auto_tokenizer,
    choose_text,
    random_clip_text,
    refuse_remote_code,
    resolve_text_tower,
    text_from_config,
)
from vlcmodel.model.towers import is_tower_spec, load_tower

FORMAT = "vlc-critic"
OLD_POOLER = "text.encoder.pooler."  # BERT pooler weights of checkpoints written before the tower dropped it
CONFIG_FILE = "config.json"
WEIGHTS_FILE = "model.safetensors"
TINY = "tiny"


def _quiet_hf() -> None:
    """transformers' per-load progress bars and load reports would drown the trainer's own progress bar."""
    from transformers.utils import logging as hf_logging

    hf_logging.set_verbosity_error()
    hf_logging.disable_progress_bar()


def _init_temporal_from_clip_text(critic: VideoLanguageCritic, clip_text: torch.nn.Module) -> None:
    """CLIP4Clip initialisation: temporal blocks <- the first text-transformer blocks, positions <- text positions."""
    layers = clip_text.text_model.encoder.layers
    for block, layer in zip(critic.blocks, layers, strict=False):
        try:
            block.load_state_dict(layer.state_dict(), strict=True)
        except RuntimeError:
            return  # widths differ (e.g. a custom temporal width): keep the random initialisation
    pos = clip_text.text_model.embeddings.position_embedding.weight
    n = min(pos.shape[0], critic.position_embedding.shape[0])
    if pos.shape[1] == critic.position_embedding.shape[1]:
        with torch.no_grad():
            critic.position_embedding[:n].copy_(pos[:n])


def build_critic(clip: str = TINY, **overrides: Any) -> VideoLanguageCritic:
    """A new critic. clip: a named architecture of `vlcmodel.model.backbones` (tiny, conv, vit-b32-random: random
    weights, offline), a pretrained image tower of `vlcmodel.model.towers` (efficientnet-lite0, an HF vision directory,
    a timm-style state dict: offline), or a CLIP hub id / local dir (pretrained).

    overrides: CriticConfig fields (embed_dim, temporal_layers, image_size, text_tower, ...); text_tower
    "minilm" or any HF text-encoder directory replaces CLIP's text model with that (pretrained) encoder.
    A named architecture without a text tower gets a random CLIP text model with MiniLM's tokenizer.
    """
    _quiet_hf()
    torch.manual_seed(int(overrides.pop("seed", 0)))
    text_tower = overrides.pop("text_tower", None)
    tower_dir = resolve_text_tower(text_tower)
    arch = architecture(clip)
    if arch is None and is_tower_spec(clip):
        return _build_with_tower(clip, tower_dir, text_tower, overrides)
    if arch is None:
        return _build_pretrained(clip, tower_dir, text_tower, overrides)
    embed_dim = int(overrides.pop("embed_dim", arch["embed_dim"]))
    image_size = int(overrides.pop("image_size", arch["image_size"]))
    max_len = int(overrides.pop("max_text_len", 32))
    config = CriticConfig(clip=clip, embed_dim=embed_dim, image_size=image_size, max_text_len=max_len,
                          vision_kind=arch["vision_kind"],
                          vision_config=vision_config(arch, embed_dim, image_size), **overrides)
    vision = build_vision(config.vision_kind, config.vision_config)
    tokenizer, text = choose_text(config, tower_dir, text_tower, random_clip_text(embed_dim, max_len, arch["text"]))
    return VideoLanguageCritic(config, vision, text, tokenizer)


# The random CLIP text model of a pretrained image tower used without --text-tower: the small one of conv / tiny
TOWER_TEXT_SIZES = ARCHITECTURES["conv"]["text"]
TOWER_EMBED_DIM = 64  # the conv critic's temporal width: a tower row then differs from the conv row in the tower


def _build_with_tower(clip: str, tower_dir: Path | None, text_tower: str | None,
                      overrides: dict[str, Any]) -> VideoLanguageCritic:
    """A critic whose frame encoder is a pretrained tower of `vlcmodel.model.towers` (package, directory or file) with
    a new projection; the temporal and text sides are built as for a named architecture."""
    source = load_tower(clip, overrides.pop("image_size", None))
    embed_dim = int(overrides.pop("embed_dim", TOWER_EMBED_DIM))
    max_len = int(overrides.pop("max_text_len", 32))
    vcfg = {**source.config, "embed_dim": embed_dim}
    config = CriticConfig(clip=clip, embed_dim=embed_dim, image_size=int(vcfg["image_size"]), max_text_len=max_len,
                          vision_kind=source.kind, vision_config=vcfg, pretrained_vision=True, **overrides)
    vision = build_vision(config.vision_kind, config.vision_config)
    missing, unexpected = vision.tower.load_state_dict(source.state_dict, strict=False)
    if missing or unexpected:
        raise UserError(f"--clip {clip}: its weights do not fit the tower (missing {missing[:3]}, unexpected "
                        f"{unexpected[:3]})")
    tokenizer, text = choose_text(config, tower_dir, text_tower, random_clip_text(embed_dim, max_len, TOWER_TEXT_SIZES))
    return VideoLanguageCritic(config, vision, text, tokenizer)


def _build_pretrained(clip: str, tower_dir: Path | None, text_tower: str | None,
                      overrides: dict[str, Any]) -> VideoLanguageCritic:
    from transformers import AutoConfig, CLIPConfig, CLIPTextModelWithProjection, CLIPVisionModelWithProjection

    refuse_remote_code(clip)
    try:
        full = AutoConfig.from_pretrained(clip, trust_remote_code=False)
        kw: dict[str, Any] = {}
        if isinstance(full, CLIPConfig):  # sub-configs may not carry the shared projection width
            vcfg, tcfg = full.vision_config, full.text_config
            vcfg.projection_dim = tcfg.projection_dim = full.projection_dim
            kw = {"vision": {"config": vcfg}, "text": {"config": tcfg}}
        vision = CLIPVisionModelWithProjection.from_pretrained(clip, **kw.get("vision", {}))
        clip_text = CLIPTextModelWithProjection.from_pretrained(clip, **kw.get("text", {}))
    except (OSError, ValueError) as exc:
        raise UserError(f"--clip {clip}: cannot load CLIP weights ({str(exc).splitlines()[0]})") from None
    embed_dim = int(vision.config.projection_dim)
    config = CriticConfig(clip=clip, embed_dim=embed_dim, image_size=int(vision.config.image_size),
                          vision_config=vision.config.to_dict(), pretrained_vision=True, **overrides)

    def own_text() -> tuple[Any, torch.nn.Module, dict[str, Any]]:  # the CLIP's own text model and tokenizer
        config.max_text_len = min(config.max_text_len, int(clip_text.config.max_position_embeddings))
        return auto_tokenizer(clip), clip_text, clip_text.config.to_dict()

    tokenizer, text = choose_text(config, tower_dir, text_tower, own_text)
    config.pretrained_text = True
    critic = VideoLanguageCritic(config, vision, text, tokenizer)
    _init_temporal_from_clip_text(critic, clip_text)
    return critic


def save_critic(critic: VideoLanguageCritic, directory: str | Path, extra: dict[str, Any] | None = None) -> None:
    """Write model.safetensors + config.json + tokenizer into `directory`, durably, replacing it whole in one
    atomic step (`vlcdata.core.fsutil.staged_dir`)."""
    with staged_dir(Path(directory)) as tmp:
        write_critic_files(critic, tmp, extra)


def write_critic_files(critic: VideoLanguageCritic, directory: Path, extra: dict[str, Any] | None = None) -> None:
    """The files of a critic checkpoint, into an existing (temporary) directory."""
    save_model(critic, str(directory / WEIGHTS_FILE))  # copies tensor by tensor to the host; the model stays put
    critic.tokenizer.save_pretrained(str(directory))
    doc = {"format": FORMAT, "version": 1, "critic": critic.config.to_dict(), **(extra or {})}
    (directory / CONFIG_FILE).write_text(json.dumps(doc, indent=2, sort_keys=True))


# A stored config may not ask for more than this before anything is built (a real critic is far below it): counts
# of layers/heads/blocks, the length of a list of sizes, and any one integer. The weights file bounds the rest.
MAX_REPEATS = 1024
MAX_INT = 1 << 31


def _check_sizes(node: Any, where: str) -> None:
    """UserError for a config entry past the bounds above (iterative; safejson already bounded the depth)."""
    stack = [(node, where)]
    while stack:
        value, at = stack.pop()
        if isinstance(value, dict):
            stack.extend((v, f"{at}.{k}") for k, v in value.items())
        elif isinstance(value, list):
            if len(value) > MAX_REPEATS:
                raise UserError(f"{at}: a list of {len(value)} sizes (at most {MAX_REPEATS})")
            stack.extend((v, f"{at}[{i}]") for i, v in enumerate(value))
        elif isinstance(value, int) and not isinstance(value, bool):
            repeats = at.rsplit(".", 1)[-1].endswith(("layers", "heads", "blocks"))
            bound = MAX_REPEATS if repeats else MAX_INT
            if abs(value) > bound:
                raise UserError(f"{at} = {value} is over the bound {bound}")


def read_config(directory: str | Path) -> dict[str, Any]:
    """config.json, read within `vlcdata.core.limits` (size, depth, number length); one-line errors."""
    path = Path(directory) / CONFIG_FILE
    if not path.is_file():
        raise UserError(f"{directory}: not a critic checkpoint (no {CONFIG_FILE})")
    try:
        doc = safejson.load_file(path)
    except DataError as exc:
        raise UserError(str(exc)) from None
    if not isinstance(doc, dict) or doc.get("format") != FORMAT or not isinstance(doc.get("critic"), dict):
        raise UserError(f"{directory}: {CONFIG_FILE} is not a vlc critic config")
    _check_sizes(doc["critic"], f"{path}: critic")
    return doc


def _weight_shapes(path: Path) -> dict[str, list[int]]:
    """Tensor shapes from a safetensors header (nothing else is read); UserError when the file is damaged."""
    from safetensors import safe_open

    try:
        with safe_open(str(path), framework="pt") as fh:
            return {k: list(fh.get_slice(k).get_shape()) for k in fh.keys()}  # noqa: SIM118 (not a dict)
    except Exception as exc:  # safetensors raises its own error types for a torn or foreign file
        raise UserError(f"{path}: damaged or not a safetensors file ({str(exc).splitlines()[0]})") from None


def _build_from_config(config: CriticConfig, tokenizer: Any) -> VideoLanguageCritic:
    """Randomly initialised modules with the configured shapes (weights are loaded afterwards)."""
    vision = build_vision(config.vision_kind, config.vision_config)
    return VideoLanguageCritic(config, vision, text_from_config(config), tokenizer)


def _check_against_weights(config: CriticConfig, tokenizer: Any, weights: Path, directory: Path) -> None:
    """Build the architecture on the meta device (shapes only, no memory) and compare it with the weights file's
    header, so a config that asks for more than the file holds is refused before anything is allocated."""
    shapes = _weight_shapes(weights)
    try:
        with torch.device("meta"):
            meta = _build_from_config(config, tokenizer)
    except (ValueError, TypeError, KeyError) as exc:
        raise UserError(f"{directory}/{CONFIG_FILE}: cannot build this critic ({str(exc).splitlines()[0]})") from None
    wanted = {k: list(v.shape) for k, v in meta.state_dict().items()}
    for name, shape in wanted.items():
        if name in shapes and shapes[name] != shape:
            raise UserError(f"{directory}: {CONFIG_FILE} asks for {name} of shape {shape}, {WEIGHTS_FILE} holds "
                            f"{shapes[name]}")
    missing = sorted(set(wanted) - set(shapes))
    extra = sorted(k for k in set(shapes) - set(wanted) if not k.startswith(OLD_POOLER))
    if missing or extra:
        what = f"missing {missing[0]}" if missing else f"unexpected {extra[0]}"
        raise UserError(f"{directory}: {WEIGHTS_FILE} does not match {CONFIG_FILE} ({what}, "
                        f"{len(missing)} missing, {len(extra)} unexpected)")


def load_critic(directory: str | Path, device: str | torch.device = "cpu") -> VideoLanguageCritic:
    """Rebuild the architecture from config.json and load the safetensors weights (no pickle, no hub).

    Everything is checked before memory is spent on it: the config's bounds, then its shapes against the
    weights file's header; a torn or foreign file is one UserError line."""
    _quiet_hf()
    directory = Path(directory)
    doc = read_config(directory)
    config = CriticConfig.from_dict(doc["critic"])
    weights = directory / WEIGHTS_FILE
    if not weights.is_file():
        raise UserError(f"{directory}: no {WEIGHTS_FILE}")
    refuse_remote_code(directory)
    try:
        tokenizer = auto_tokenizer(directory)
    except Exception as exc:  # transformers raises many types for a torn tokenizer.json
        files = ", ".join(sorted(p.name for p in directory.glob("tokenizer*"))) or "no tokenizer files"
        raise UserError(f"{directory}: cannot read the tokenizer ({files}: {str(exc).splitlines()[0][:200]})") from None
    _check_against_weights(config, tokenizer, weights, directory)
    critic = _build_from_config(config, tokenizer)
    try:
        tensors = load_file(str(weights), device="cpu")
    except Exception as exc:  # a file torn after its header was read, or changed meanwhile
        raise UserError(f"{weights}: cannot load ({str(exc).splitlines()[0]})") from None
    for name in [n for n in tensors if n.startswith(OLD_POOLER)]:
        del tensors[name]  # written before the tower dropped its (unused) pooler
    missing, unexpected = critic.load_state_dict(tensors, strict=False)
    missing = [k for k in missing if k not in _tied_names(critic)]
    if missing or unexpected:
        raise UserError(f"{directory}: the weights do not match the config (missing {missing[:3]}, "
                        f"unexpected {unexpected[:3]})")
    return critic.to(resolve_device(str(device))).eval()


def _tied_names(critic: torch.nn.Module) -> set[str]:
    """State-dict names that share storage with another name (save_model writes only one of them)."""
    by_ptr: dict[int, list[str]] = {}
    for name, t in critic.state_dict().items():
        if t.numel():
            by_ptr.setdefault(t.data_ptr(), []).append(name)
    return {name for names in by_ptr.values() if len(names) > 1 for name in names}
