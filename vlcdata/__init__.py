"""vlcdata: robot videos -> video-caption shards (WebDataset or LeRobot v3.0).

Layout: `core/` (Episode, sampling, frames, splits, errors, atomic files), `sim/` (simulators),
`sources/` (where episodes come from), `formats/` (how they are stored), `pipeline/` (units, engines, the
job), `dataset/` (manifest, card, summary, validate), `commands/` (the CLI). docs/design.md has the map.
"""

from pathlib import Path

__version__ = "0.1.0"

MANIFESTS_DIR = Path(__file__).resolve().parents[1] / "manifests"  # checked-in catalogs (metaworld, openx)
