"""The Open X catalog (`manifests/openx.yaml`): per dataset, which camera, where the instruction lives and how
it is encoded, plus citation and license; and resolving `--datasets` against it and the data dir."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml

from vlcdata import MANIFESTS_DIR
from vlcdata.core.errors import UserError
from vlcdata.sources.openx.builders import FoundDataset, feature_at, feature_paths, import_tfds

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

    @property
    def image_path(self) -> str:
        return f"steps/observation/{self.image_key}"

    def source_info(self) -> dict[str, str]:
        return {"citation": self.citation, "url": self.url, "license": self.license,
                "embodiment": self.embodiment, "camera": self.image_key, "instruction": self.instruction_path}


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


def select_datasets(
    requested: str, catalog: dict[str, DatasetSpec], found: dict[str, FoundDataset]
) -> list[tuple[DatasetSpec, FoundDataset]]:
    """Resolve --datasets (`language` or a comma list) against the catalog and what --data-dir holds."""
    names = [n.strip() for n in requested.split(",") if n.strip()]
    if not names:
        raise UserError("--datasets is empty; give `language` or comma-separated dataset names")
    if LANGUAGE in names:  # `language` expands to the subset's datasets that the data dir holds
        subset = [n for n, s in catalog.items() if s.language_subset and n in found]
        if not subset and names == [LANGUAGE]:
            raise UserError(f"the data dir holds none of the {sum(s.language_subset for s in catalog.values())} "
                            f"language-annotated Open X datasets (found: {', '.join(sorted(found))})")
        names = [m for n in names for m in (subset if n == LANGUAGE else [n])]
    unknown = [n for n in names if n not in catalog]
    if unknown:
        raise UserError(f"unknown Open X dataset(s): {', '.join(unknown)} (see manifests/openx.yaml; "
                        "--list shows what the data dir holds)")
    missing = [n for n in names if n not in found]
    if missing:
        raise UserError(f"dataset(s) not in the data dir: {', '.join(missing)}")
    return [(catalog[n], found[n]) for n in dict.fromkeys(names)]


def check_keys(spec: DatasetSpec, builder: Any) -> None:
    """A dataset must have its configured camera (an encoded image) and instruction (else a UserError)."""
    keys = feature_paths(builder.info.features)
    for path in (spec.image_path, spec.instruction_path):
        if path not in keys:
            raise UserError(f"{spec.name}: feature {path} (from manifests/openx.yaml) is not in its features.json; "
                            f"it has: {', '.join(sorted(k for k in keys if k.startswith('steps/')))}")
    image = feature_at(builder.info.features, spec.image_path)
    if not isinstance(image, import_tfds().features.Image) or image.shape[-1] not in (1, 3, None):
        raise UserError(f"{spec.name}: {spec.image_path} is not an RGB image feature ({type(image).__name__})")
