"""One RLDS episode -> an Episode: the first non-empty instruction, K stored steps, only those images decoded,
and the action and state of those steps (RLDS: step t's action is the one taken at observation t).

Why the reader parses records itself: an RLDS episode is one `tf.train.Example` holding every step's
every feature (several cameras, depth, actions). A unit parses only the features it needs (the primary
camera's *encoded* image bytes, the instruction, the action and the state) using the builder's own
`tf_example_spec`, picks the K stored steps with `storage_indices`, and decodes only those K images (JPEG
decoding at reduced scale where PIL can).
"""

from __future__ import annotations

import io
import re
from typing import Any

import numpy as np
from PIL import Image

from vlcdata.core import limits
from vlcdata.core.episode import Episode, make_key
from vlcdata.core.errors import DataError
from vlcdata.core.frames import to_square
from vlcdata.core.sampling import storage_indices
from vlcdata.core.splits import hash_split

SOURCE = "openx"


def decode_instruction(values: np.ndarray, encoding: str) -> str | None:
    """The first non-empty instruction of an episode's per-step values."""
    if encoding == "char_codes":  # language_table: int32[512] of Unicode code points, zero-padded
        for row in np.asarray(values).reshape(len(values), -1):
            codes = row.tolist()
            end = codes.index(0) if 0 in codes else len(codes)
            text = "".join(chr(c) for c in codes[:end]).strip()
            if text:
                return text
        return None
    for v in values:
        text = (v.decode("utf-8", errors="replace") if isinstance(v, bytes) else str(v)).strip()
        if text:
            return text
    return None


def _draft_size(w: int, h: int, res: int, aspect: str) -> tuple[int, int]:
    """Smallest (w, h) the decoder may shrink to while the crop/pad still has >= res pixels."""
    scale = res / (min(w, h) if aspect == "crop" else max(w, h))
    return max(1, int(np.ceil(w * scale))), max(1, int(np.ceil(h * scale)))


def decode_frame(data: bytes, res: int, aspect: str, bgr: bool) -> np.ndarray:
    """Encoded JPEG/PNG -> res x res RGB: centre crop of the short side (crop) or black borders (pad).

    Bilinear (antialiased when shrinking, as PIL does) rather than bicubic: a third cheaper per frame, and
    these are mild downscales (the JPEG decoder already shrinks large frames by powers of two)."""
    try:
        with Image.open(io.BytesIO(data)) as im:
            limits.check_image(*im.size)
            if im.format == "JPEG":
                im.draft("RGB", _draft_size(*im.size, res, aspect))
            im = im.convert("RGB")
    except DataError:
        raise
    except Exception as exc:  # PIL raises many types on bad data
        raise DataError(f"undecodable image ({type(exc).__name__})") from None  # no object repr: stable manifest
    arr = to_square(im, res, aspect, Image.Resampling.BILINEAR)
    return arr[..., ::-1].copy() if bgr else arr


def shard_number(file_name: str) -> str:
    """`<name>-<split>.tfrecord-00012-of-01024` -> `00012`: keys stay short (tar member names are limited to 100
    characters) yet unique, since dataset and split are in the key already."""
    m = re.search(r"\.tfrecord-(\d+)-of-\d+$", file_name)
    return m.group(1) if m else re.sub(r"[^A-Za-z0-9]+", "-", file_name)[-24:]


def step_vectors(parsed: dict[str, np.ndarray], paths: list[str] | tuple[str, ...], num_steps: int
                 ) -> np.ndarray | None:
    """The per-step values of these leaves side by side, float32 [num_steps, D] (None without leaves)."""
    if not paths:
        return None
    cols = []
    for path in paths:
        v = np.asarray(parsed[path])
        if len(v) != num_steps:
            raise DataError(f"{path} has {len(v)} steps, the camera {num_steps}")
        cols.append(v.reshape(num_steps, -1).astype(np.float32))
    return np.concatenate(cols, axis=1)


def episode_from_features(
    images: np.ndarray, instructions: np.ndarray, p: dict[str, Any], index_in_file: int,
    action: np.ndarray | None = None, state: np.ndarray | None = None,
) -> Episode:
    """One Episode from an episode's per-step encoded images and instruction values (DataError if bad);
    `action` / `state` (per step, [num_steps, D]) are kept at the stored steps."""
    stem = p["file"].rsplit("/", 1)[-1]
    key = make_key(SOURCE, p["dataset"], p["split"], f"{shard_number(stem)}-{index_in_file}")
    num_steps = len(images)
    if num_steps == 0:
        raise DataError(f"no steps with {p['image_key']}")
    caption = decode_instruction(instructions, p["instruction_encoding"]) if len(instructions) else None
    if caption is None:
        raise DataError("no instruction")
    idx = storage_indices(num_steps, p["frames"])
    cache: dict[int, np.ndarray] = {}
    for s in idx.tolist():
        if s not in cache:
            try:
                cache[s] = decode_frame(images[s], p["resolution"], p["aspect"], p["channel_order"] == "bgr")
            except DataError as exc:
                raise DataError(f"step {s}: {exc}") from None
    frames = np.stack([cache[s] for s in idx.tolist()])
    for name, values in (("action", action), ("state", state)):
        if values is not None and len(values) != num_steps:
            raise DataError(f"{name} has {len(values)} steps, the camera {num_steps}")
    return Episode(
        key=key, source=SOURCE, dataset=p["dataset"], split=hash_split(key, p["val_fraction"], p["split"]),
        caption=caption,
        success=True, task=p["dataset"], frames=frames, frame_steps=idx.tolist(), num_steps=num_steps,
        fps=float(p["fps"]), embodiment=p["embodiment"], camera=p["image_key"],
        extra={"rlds_split": p["split"], "version": p["version"], "file": stem, "index_in_file": index_in_file,
               "instruction_path": p["instruction_path"]},
        action=None if action is None else action[idx], state=None if state is None else state[idx],
    )


def parse_spec(builder: Any, p: dict[str, Any]) -> dict[str, Any]:
    """The tf.io parse spec of just the camera, instruction, action and state features (the builder's own)."""
    full = builder.info.features.tf_example_spec
    keys = [f"steps/observation/{p['image_key']}", p["instruction_path"], *p.get("action_paths", ()),
            *([p["state_path"]] if p.get("state_path") else [])]
    return {k: full[k] for k in dict.fromkeys(keys)}
