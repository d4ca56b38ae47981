"""Output locations a command may write: a directory is written into only when it is empty or carries the
command's own marker; a file is replaced only when it is one we wrote. A typo in `--out` (a home directory,
a thesis folder, someone's best/) is then one error line, never a deleted or overwritten file.

- `claim_dir(out, marker, tool)`: create OUT, or reopen it when `OUT/MARKER` is a regular file naming `tool`;
  a non-empty directory without it (or with a marker that is a symlink, or another tool's) is refused.
- `check_file_target(path, option)`: the target of a single-file output (a plot, a JSON report) must be
  missing or a regular file carrying `SIGNATURE` (PNG text metadata, a JSON `tool` key), never a
  directory, a symlink or a file of the user's.
"""

from __future__ import annotations

import json
from pathlib import Path

from vlcdata.core.errors import UserError
from vlcdata.core.fsutil import atomic_write_bytes, is_our_temporary, make_dirs

SIGNATURE = "vlcmodel"  # PNG metadata Software=..., JSON "tool": ...
_PROBE_BYTES = 64 * 1024


def _marker_tool(path: Path) -> str | None:
    try:
        if path.stat().st_size > 4096:
            return None
        doc = json.loads(path.read_text())
    except (OSError, ValueError, UnicodeDecodeError):
        return None
    return doc.get("tool") if isinstance(doc, dict) else None


def claim_dir(out: Path, marker: str, tool: str, what: str = "run") -> None:
    """Make OUT ours (see the module docstring); UserError, with nothing changed, when it is not."""
    out = Path(out)
    if out.is_symlink() and not out.is_dir():
        raise UserError(f"--out {out} is a dangling symlink; choose another --out")
    if out.exists() and not out.is_dir():
        raise UserError(f"--out {out} exists and is not a directory")
    mark = out / marker
    if mark.is_symlink() or (mark.exists() and not mark.is_file()):
        raise UserError(f"--out {out}: {marker} is not a regular file, so this is not a {tool} {what}; choose "
                        "another --out")
    if mark.is_file():
        found = _marker_tool(mark)
        if found != tool:
            raise UserError(f"--out {out}: {marker} is not a {tool} {what} marker; choose another --out")
        return
    if out.is_dir() and any(not is_our_temporary(p) for p in out.iterdir()):
        raise UserError(f"--out {out} is not empty and holds no {tool} {what} marker ({marker}), so it may hold "
                        "your files; choose a new directory")
    try:
        make_dirs(out)
        atomic_write_bytes(mark, (json.dumps({"tool": tool, "what": what}) + "\n").encode())
    except PermissionError:
        raise UserError(f"--out {out} is not writable") from None
    except OSError as exc:
        raise UserError(f"--out {out}: {exc.strerror}") from None


def carries_signature(path: Path) -> bool:
    """Whether a file is one of our outputs: a PNG with Software=vlcmodel metadata, a JSON with tool=vlcmodel,
    or a text file (a Markdown table) carrying the `<!-- vlcmodel -->` comment."""
    try:
        with open(path, "rb") as fh:
            head = fh.read(_PROBE_BYTES)
    except OSError:
        return False
    return (b"Software\x00" + SIGNATURE.encode()) in head or f'"tool": "{SIGNATURE}"'.encode() in head \
        or f"<!-- {SIGNATURE} -->".encode() in head


def check_file_target(path: Path, option: str = "--out", partner: Path | None = None) -> None:
    """UserError unless `path` may be written: missing, or a regular file we wrote (see the docstring); a file
    written as a pair with a signed `partner` (a Markdown table beside its JSON) counts as ours when it is."""
    path = Path(path)
    if path.is_symlink():
        raise UserError(f"{option} {path} is a symlink; refusing to write through it (choose another path)")
    if not path.exists():
        return
    if not path.is_file():
        raise UserError(f"{option} {path} exists and is not a regular file; choose another path")
    if not carries_signature(path) and not (partner is not None and Path(partner).is_file()
                                            and not Path(partner).is_symlink() and carries_signature(partner)):
        raise UserError(f"{option} {path} exists and was not written by {SIGNATURE}, so it may be your file; "
                        "choose another path or remove it yourself")


def png_metadata() -> dict[str, str]:
    """What `savefig(metadata=...)` gets, so a rerun may replace its own plot."""
    return {"Software": SIGNATURE}


def signed(obj: dict) -> dict:
    """A JSON report with the signature as its first key."""
    return {"tool": SIGNATURE, **{k: v for k, v in obj.items() if k != "tool"}}
