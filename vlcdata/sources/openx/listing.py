"""`ingest openx --list`: what a data dir holds and what a run with --datasets would read."""

from __future__ import annotations

from vlcdata.sources.openx.builders import open_builder, scan_data_dir
from vlcdata.sources.openx.catalog import DatasetSpec, select_datasets


def describe(data_dir: str, catalog: dict[str, DatasetSpec], requested: str | None) -> str:
    """What --data-dir holds and what a run with --datasets would read (from dataset_info.json only)."""
    found = scan_data_dir(data_dir, {n: s.version for n, s in catalog.items()})
    chosen: set[str] = set()
    if requested:
        chosen = {s.name for s, _ in select_datasets(requested, catalog, found)}
    lines = [f"{data_dir}: {len(found)} dataset(s)"]
    total_files = total_eps = 0
    for name, f in sorted(found.items()):
        spec = catalog.get(name)
        builder = open_builder(f.builder_dir)
        splits = {k: builder.info.splits[k] for k in sorted(builder.info.splits.keys())}
        files = sum(len(s.filepaths) for s in splits.values())
        eps = sum(int(s.num_examples) for s in splits.values())
        status = ("not in catalog" if spec is None else
                  "read" if name in chosen else
                  "language subset" if spec.language_subset else "catalog (not language subset)")
        if name in chosen:
            total_files += files
            total_eps += eps
        split_txt = ", ".join(f"{k}={int(s.num_examples)}" for k, s in splits.items())
        lines.append(f"  {name} {f.version}: {files} file(s), {eps} episode(s) [{split_txt}] - {status}")
    if requested:
        lines.append(f"would read {len(chosen)} dataset(s), {total_files} file(s), {total_eps} episode(s)")
    return "\n".join(lines)
