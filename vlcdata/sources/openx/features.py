"""What to read from an RLDS builder, found in its features.json (no catalog entry needed).

Any TFDS/RLDS builder directory can be read (every lab's `rlds_dataset_builder` output, newer OXE
versions): the catalog (`manifests/openx.yaml`) is a source of curated defaults, never a gate. From the
builder's features:
- camera: a 3-channel image under `steps/observation/`; third-person names before wrist/hand/gripper
  ones, then by name (`image_0` before `image_1`); depth, segmentation and masks never;
- instruction: a string (or, as language_table stores it, int char-code) feature under `steps/` whose
  name says instruction or language, never an embedding; the usual names first, Text before char codes;
- action: `steps/action` (a tensor, or a dict of tensors concatenated in path order);
- state: a float vector under `steps/observation/` named like a robot state (`state`, `proprio`, ...).
Ties are broken by name, never by the order of features.json (TFDS does not keep it when it loads a
builder). Each function returns candidates best first.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from vlcdata.sources.openx.builders import import_tfds

WRIST_WORDS = ("wrist", "hand", "gripper", "finger")
NOT_CAMERA_WORDS = ("depth", "seg", "mask", "flow", "normal")
USUAL_INSTRUCTIONS = ("language_instruction", "natural_language_instruction", "instruction")
STATE_RANK = (lambda n: n == "state", lambda n: "proprio" in n, lambda n: "state" in n, lambda n: n == "robot_obs")


def _kind(ft: Any) -> str:
    """numpy dtype kind of a feature ('O'/'S'/'U' strings, 'f', 'i', 'u', 'b'), '' for non-tensors."""
    try:
        return np.dtype(ft.np_dtype).kind
    except (AttributeError, TypeError):
        return ""


def _leaves(node: Any, prefix: str) -> list[tuple[str, Any]]:
    """(path, feature) of every leaf under a FeaturesDict, by path, looking through Datasets."""
    tfds = import_tfds()
    while isinstance(node, tfds.features.Sequence | tfds.features.Dataset):
        node = node.feature
    if not isinstance(node, tfds.features.FeaturesDict):
        return [(prefix.rstrip("/"), node)]
    out = []
    for key in sorted(node.keys()):
        out.extend(_leaves(node[key], f"{prefix}{key}/"))
    return out


def step_features(features: Any) -> list[tuple[str, Any]]:
    """Every per-step leaf (`steps/...`) of a builder's features, by path."""
    return [(p, ft) for p, ft in _leaves(features, "") if p.startswith("steps/")]


def _leaf(path: str) -> str:
    return path.rsplit("/", 1)[-1].lower()


def is_camera(ft: Any) -> bool:
    tfds = import_tfds()
    return isinstance(ft, tfds.features.Image) and ft.shape[-1] == 3


def cameras(features: Any) -> list[str]:
    """Image keys under steps/observation/ that may be the camera, best first."""
    found = [(p, ft) for p, ft in step_features(features)
             if p.startswith("steps/observation/") and p.count("/") == 2 and is_camera(ft)
             and not any(w in _leaf(p) for w in NOT_CAMERA_WORDS)]
    ranked = sorted(found, key=lambda it: (any(w in _leaf(it[0]) for w in WRIST_WORDS), it[0]))
    return [_leaf_key(p) for p, _ in ranked]


def _leaf_key(path: str) -> str:
    return path.rsplit("/", 1)[-1]


def instruction_encoding(ft: Any) -> str | None:
    """`string` (Text or a string tensor), `char_codes` (an int vector of code points) or None."""
    kind = _kind(ft)
    if kind and kind in "OSU":
        return "string"
    if kind in ("i", "u") and len(getattr(ft, "shape", ())) == 1 and (ft.shape[0] or 0) >= 16:
        return "char_codes"
    return None


def instructions(features: Any) -> list[tuple[str, str]]:
    """(feature path, encoding) of per-step instruction features, best first."""
    found = []
    for order, (p, ft) in enumerate(step_features(features)):
        name = _leaf(p)
        if "embedding" in name or not ("instruction" in name or "language" in name):
            continue
        enc = instruction_encoding(ft)
        if enc is not None:
            found.append(((name not in USUAL_INSTRUCTIONS, enc != "string", order), (p, enc)))
    return [pe for _, pe in sorted(found)]


def _numeric(ft: Any) -> bool:
    return _kind(ft) in ("f", "i", "u", "b") and len(getattr(ft, "shape", ())) <= 1


def action_paths(features: Any) -> list[str]:
    """The numeric leaves of `steps/action`, by path (concatenated into one row per step)."""
    return [p for p, ft in step_features(features)
            if (p == "steps/action" or p.startswith("steps/action/")) and _numeric(ft)]


def state_path(features: Any) -> str | None:
    """A float vector under steps/observation/ named like a robot state, or None."""
    found = [(p, ft) for p, ft in step_features(features)
             if p.startswith("steps/observation/") and _kind(ft) == "f" and len(ft.shape) == 1]
    for rank in STATE_RANK:
        for p, _ in found:
            if rank(_leaf(p)):
                return p
    return None


def width(features: Any, paths: list[str] | tuple[str, ...]) -> int:
    """Values per step of these leaves together."""
    by_path = dict(step_features(features))
    return sum(int(np.prod(by_path[p].shape)) if by_path[p].shape else 1 for p in paths)
