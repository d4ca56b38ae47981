"""The Open X catalog (`manifests/openx.yaml`): curated defaults per dataset (which camera, where the
instruction lives and how it is encoded, embodiment, fps, citation, license); and resolving `--datasets`
against what the data dir holds: a builder missing from the catalog is read from its features.json
(`features`), and `--camera` / `--instruction-key` override either."""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import yaml

from vlcdata import MANIFESTS_DIR
from vlcdata.core.errors import UserError
from vlcdata.sources.openx import features as feats
from vlcdata.sources.openx.builders import FoundDataset, feature_at, feature_paths, import_tfds, open_builder

CATALOG_PATH = MANIFESTS_DIR / "openx.yaml"
LANGUAGE = "language"  # --datasets value meaning "every dataset of the catalog's language subset"
ENCODINGS = ("string", "char_codes")


@dataclass(frozen=True)
class DatasetSpec:
    """What the reader needs to know about one Open X dataset (one catalog entry)."""

    name: str
    version: str
    image_key: str  # under steps/observation/
    instruction_path: str  # flattened feature path, e.g. steps/language_instruction
    instruction_encoding: str  # string | char_codes
    channel_order: str  # rgb | bgr (as stored)
    embodiment: str
    fps: float
    language_subset: bool
    citation: str
    url: str
    license: str
    origin: str = "catalog"  # catalog | inferred (from features.json)
    action_paths: tuple[str, ...] = ()  # per-step numeric leaves of steps/action, concatenated
    state_path: str | None = None  # a float vector under steps/observation/

    @property
    def image_path(self) -> str:
        return f"steps/observation/{self.image_key}"

    def source_info(self) -> dict[str, Any]:
        return {"citation": self.citation, "url": self.url, "license": self.license,
                "embodiment": self.embodiment, "camera": self.image_key, "instruction": self.instruction_path,
                "keys_from": self.origin, "action": list(self.action_paths), "state": self.state_path}


def load_catalog(path: Path | None = None) -> dict[str, DatasetSpec]:
    """Parse manifests/openx.yaml (defaults merged into every entry)."""
    path = Path(path) if path else CATALOG_PATH
    if not path.is_file():
        raise UserError(f"Open X catalog {path} not found")
    doc = yaml.safe_load(path.read_text())
    defaults = doc.get("defaults", {})
    out = {}
    for name, entry in doc["datasets"].items():
        e = {**defaults, **entry}
        instr = e["instruction"]
        spec = DatasetSpec(
            name=name, version=str(e["version"]), image_key=e["image_key"], instruction_path=instr["path"],
            instruction_encoding=instr.get("encoding", "string"), channel_order=e.get("channel_order", "rgb"),
            embodiment=e["embodiment"], fps=float(e["fps"]), language_subset=bool(e["language_subset"]),
            citation=str(e.get("citation", "")).strip(), url=str(e.get("url", "")), license=str(e.get("license", "")),
        )
        if spec.instruction_encoding not in ENCODINGS or spec.channel_order not in ("rgb", "bgr"):
            raise ValueError(f"{path}: {name}: bad instruction encoding or channel order")
        out[name] = spec
    return out


def _infer(name: str, found: FoundDataset, builder: Any, camera: str | None, instruction: str | None) -> DatasetSpec:
    """A spec from the builder's features alone (UserError saying what is missing and was not given)."""
    cams, instrs = feats.cameras(builder.info.features), feats.instructions(builder.info.features)
    if not cams and camera is None:
        raise UserError(f"{name}: no 3-channel image feature under steps/observation/ (--camera names one)")
    if not instrs and instruction is None:
        raise UserError(f"{name}: no instruction feature (a string feature under steps/ named *instruction* or "
                        "*language*; --instruction-key names one)")
    path, enc = instrs[0] if instrs else ("", "string")
    info = builder.info
    return DatasetSpec(
        name=name, version=found.version, image_key=cams[0] if cams else "", instruction_path=path,
        instruction_encoding=enc, channel_order="rgb", embodiment="unknown",
        fps=0.0,  # unknown: an RLDS builder records no control rate (a catalog entry gives it)
        language_subset=True,
        citation=str(getattr(info, "citation", "") or "").strip(), url=str(getattr(info, "homepage", "") or ""),
        license="see the dataset's own terms", origin="inferred")


def _instruction_override(name: str, builder: Any, key: str) -> tuple[str, str]:
    by_path = dict(feats.step_features(builder.info.features))
    path = next((p for p in (key, f"steps/{key}", f"steps/observation/{key}") if p in by_path), None)
    if path is None:
        raise UserError(f"{name}: --instruction-key {key} is not a per-step feature; it has: "
                        + ", ".join(p for p in by_path if feats.instruction_encoding(by_path[p])))
    enc = feats.instruction_encoding(by_path[path])
    if enc is None or "embedding" in path.rsplit("/", 1)[-1].lower():
        raise UserError(f"{name}: --instruction-key {path} is not a string (or char-code) feature")
    return path, enc


def resolve_spec(name: str, found: FoundDataset, catalog: dict[str, DatasetSpec], camera: str | None = None,
                 instruction_key: str | None = None) -> DatasetSpec:
    """What to read from one builder: its catalog entry, else inferred from its features; then the
    --camera / --instruction-key overrides; the action and state layout always from its features."""
    builder = open_builder(found.builder_dir)
    if name in catalog:
        spec = replace(catalog[name], version=found.version)
    else:
        spec = _infer(name, found, builder, camera, instruction_key)
    if camera is not None:
        spec = replace(spec, image_key=camera.removeprefix("steps/observation/"))
    if instruction_key is not None:
        path, enc = _instruction_override(name, builder, instruction_key)
        spec = replace(spec, instruction_path=path, instruction_encoding=enc)
    features = builder.info.features
    spec = replace(spec, action_paths=tuple(feats.action_paths(features)), state_path=feats.state_path(features))
    check_keys(spec, builder)
    return spec


def chosen_names(requested: str, catalog: dict[str, DatasetSpec], found: dict[str, FoundDataset]) -> list[str]:
    """--datasets (`language` or a comma list) as names of builders in the data dir: any builder found can
    be named; `language` is the catalog's language subset plus every uncatalogued builder that has an
    instruction feature."""
    names = [n.strip() for n in requested.split(",") if n.strip()]
    if not names:
        raise UserError("--datasets is empty; give `language` or comma-separated dataset names")
    if LANGUAGE in names:  # `language` expands to the language-annotated datasets that the data dir holds
        subset = [n for n in found if (catalog[n].language_subset if n in catalog else _has_instruction(found[n]))]
        if not subset and names == [LANGUAGE]:
            raise UserError(f"the data dir holds no language-annotated dataset (found: {', '.join(sorted(found))}; "
                            "--list says why each cannot be read)")
        names = [m for n in names for m in (sorted(subset) if n == LANGUAGE else [n])]
    missing = [n for n in names if n not in found]
    if missing:
        raise UserError(f"dataset(s) not in the data dir: {', '.join(missing)} (it holds: {', '.join(sorted(found))})")
    return list(dict.fromkeys(names))


def select_datasets(
    requested: str, catalog: dict[str, DatasetSpec], found: dict[str, FoundDataset], camera: str | None = None,
    instruction_key: str | None = None,
) -> list[tuple[DatasetSpec, FoundDataset]]:
    """The chosen builders (`chosen_names`), each with what to read from it (`resolve_spec`)."""
    return [(resolve_spec(n, found[n], catalog, camera, instruction_key), found[n])
            for n in chosen_names(requested, catalog, found)]


def _has_instruction(found: FoundDataset) -> bool:
    return bool(feats.instructions(open_builder(found.builder_dir).info.features))


def check_keys(spec: DatasetSpec, builder: Any) -> None:
    """A dataset must have its camera (a 3-channel encoded image) and instruction (else a UserError)."""
    keys = feature_paths(builder.info.features)
    source = "manifests/openx.yaml" if spec.origin == "catalog" else "inferred or given"
    for what, path in (("camera", spec.image_path), ("instruction", spec.instruction_path)):
        if path not in keys:
            raise UserError(f"{spec.name}: {what} feature {path} ({source}) is not in its features.json; "
                            f"it has: {', '.join(sorted(k for k in keys if k.startswith('steps/')))}")
    image = feature_at(builder.info.features, spec.image_path)
    if not isinstance(image, import_tfds().features.Image) or image.shape[-1] not in (1, 3, None):
        raise UserError(f"{spec.name}: {spec.image_path} is not an RGB image feature ({type(image).__name__}); "
                        f"cameras: {', '.join(feats.cameras(builder.info.features)) or 'none'}")
