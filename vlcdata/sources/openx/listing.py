"""`ingest openx --list`: every builder a data dir holds, what would be read from it, and what a run reads."""

from __future__ import annotations

from vlcdata.core.errors import UserError
from vlcdata.sources.openx.builders import open_builder, scan_data_dir
from vlcdata.sources.openx.catalog import DatasetSpec, chosen_names, resolve_spec
from vlcdata.sources.openx.source import missing_files, missing_text


def _keys(spec: DatasetSpec) -> str:
    vectors = "".join(f", {what} {'+'.join(p.rsplit('/', 1)[-1] for p in paths)}"
                      for what, paths in (("action", spec.action_paths), ("state", [spec.state_path] if
                                                                                   spec.state_path else []))
                      if paths)
    return f"camera {spec.image_key}, instruction {spec.instruction_path} ({spec.origin}){vectors}"


def describe(data_dir: str, catalog: dict[str, DatasetSpec], requested: str | None, camera: str | None = None,
             instruction_key: str | None = None) -> str:
    """Per builder: files, episodes per split, the camera / instruction it would be read with (or why it
    cannot be), and whether --datasets picks it (the overrides apply to the picked ones)."""
    found = scan_data_dir(data_dir, {n: s.version for n, s in catalog.items()})
    chosen = set(chosen_names(requested, catalog, found)) if requested else set()
    lines = [f"{data_dir}: {len(found)} dataset(s)"]
    total_files = total_eps = readable = 0
    for name, f in sorted(found.items()):
        builder = open_builder(f.builder_dir)
        splits = {k: builder.info.splits[k] for k in sorted(builder.info.splits.keys())}
        files = sum(len(s.filepaths) for s in splits.values())
        eps = sum(int(s.num_examples) for s in splits.values())
        split_txt = ", ".join(f"{k}={int(s.num_examples)}" for k, s in splits.items())
        head = f"  {name} {f.version}: {files} file(s), {eps} episode(s) [{split_txt}]"
        picked = name in chosen
        missing, _ = missing_files(f)
        if missing:
            lines.append(f"{head} - cannot read: " + missing_text(name, f, missing, files).removeprefix(name + ": "))
            continue
        try:
            spec = resolve_spec(name, f, catalog, camera if picked else None, instruction_key if picked else None)
        except UserError as exc:
            lines.append(f"{head} - cannot read: {str(exc).removeprefix(name + ': ')}")
            continue
        status = ("read" if picked else "not in catalog" if name not in catalog else
                  "language subset" if spec.language_subset else "catalog (not language subset)")
        if picked:
            readable += 1
            total_files += files
            total_eps += eps
        lines.append(f"{head}; {_keys(spec)} - {status}")
    if requested:
        lines.append(f"would read {readable} dataset(s), {total_files} file(s), {total_eps} episode(s)")
    return "\n".join(lines)
