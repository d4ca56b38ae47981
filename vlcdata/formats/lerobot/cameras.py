"""Which camera and which caption a LeRobot episode gives: the dataset's declared cameras in the order a default
is taken, and the instruction among an episode's task strings (real datasets list annotations beside it)."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from vlcdata.core.errors import UserError

CAMERA_DTYPES = ("video", "image")
LABEL_TASKS = {"valid", "invalid", "success", "failure", "successful", "unsuccessful"}  # annotations, not tasks


def declared_cameras(info: dict[str, Any]) -> list[str]:
    """Video features first (in declared order), then image features: the order a default is taken in."""
    features = info.get("features", {})
    cams = [k for k, ft in features.items() if ft.get("dtype") in CAMERA_DTYPES]
    return [k for k in cams if features[k]["dtype"] == "video"] + [k for k in cams if features[k]["dtype"] == "image"]


def choose_camera(info: dict[str, Any], camera: str | None, where: str,
                  has_files: Callable[[str], bool] | None = None) -> str:
    """`camera` if the dataset declares it; else the first declared camera whose files exist (`has_files`;
    the first declared one if none has, so its episodes are rejected with the missing file named)."""
    cams = declared_cameras(info)
    if not cams:
        raise UserError(f"{where}: the dataset has no video or image feature")
    if camera is not None and camera not in cams:
        camera = _unique_suffix(camera, cams) or camera
    if camera is not None and camera not in cams:
        present = [c for c in cams if has_files is None or has_files(c)]
        hint = f" (with files on disk: {', '.join(present) or 'none'})" if has_files is not None else ""
        raise UserError(f"{where}: no camera {camera!r}; choose one of {', '.join(cams)}{hint}")
    chosen = camera or next((c for c in cams if has_files is None or has_files(c)), cams[0])
    shape = info["features"][chosen].get("shape")
    if not isinstance(shape, list) or len(shape) < 2 or not all(isinstance(v, int) and v > 0 for v in shape[:2]):
        raise UserError(f"{where}: camera {chosen!r} declares no [height, width, ...] shape (got {shape!r})")
    return chosen


def _unique_suffix(camera: str, cams: list[str]) -> str | None:
    """The one declared camera whose dotted name ends in `camera` (`cam1` -> `observation.images.cam1`)."""
    matches = [c for c in cams if c.endswith("." + camera.lstrip("."))]
    return matches[0] if len(matches) == 1 else None


def instruction_of(tasks: list[str]) -> str:
    """The episode's instruction among its task strings: real datasets list annotations beside it (GR00T:
    ["pick the pear ...", "valid"]). The first with several words, else the first that is not a label."""
    tasks = [t for t in tasks if t.strip()]
    sentences = [t for t in tasks if len(t.split()) > 1]
    words = [t for t in tasks if t.strip().lower() not in LABEL_TASKS]
    return (sentences or words or [""])[0]
