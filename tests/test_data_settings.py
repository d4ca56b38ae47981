"""Every data command's options, checks, fingerprint and reproduction command come from its settings dataclasses."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import click
import pytest
import typer
from typer.testing import CliRunner

from vlcdata.cli import app
from vlcdata.commands.common import DEFAULT_MAX_BAD, DEFAULT_WORKERS, GenerationJobSettings, JobSettings
from vlcdata.core.errors import UserError
from vlcdata.core.options import cli_fields, command_names, flag_of, from_values, identity, render
from vlcdata.sources.settings import LeRobotSettings, MetaWorldSettings, OpenXSettings, VLMbenchSettings

COMMANDS = {("generate", "metaworld"): MetaWorldSettings, ("ingest", "lerobot"): LeRobotSettings,
            ("ingest", "openx"): OpenXSettings, ("ingest", "vlmbench"): VLMbenchSettings}
JOBS = {("generate", "metaworld"): GenerationJobSettings}  # the others: JobSettings
OWN = {"out", "help"}  # each command's own parameters: the output directory, and Typer's --help
# CLI fields that are not in the fingerprint, and why: reviewed here, so a new option cannot slip out of the
# fingerprint (and resume into a mixed dataset) without someone saying why it may.
NOT_IDENTITY = {
    MetaWorldSettings: {"tasks": "resolved into task_names", "split": "resolved into task_names"},
    LeRobotSettings: {"root": "resolved into origin", "repo_id": "resolved into origin",
                      "cache_dir": "where a download goes, not what is read"},
    OpenXSettings: {"datasets": "resolved into dataset_versions", "camera": "resolved into keys",
                    "instruction_key": "resolved into keys", "list_only": "writes nothing",
                    "catalog": "resolved into keys"},
    VLMbenchSettings: {"splits": "resolved into split_names"},
    JobSettings: {name: "how the job runs, not what it writes"
                  for name in ("workers", "engine", "ray_address", "max_bad", "overwrite", "bound", "quiet")},
}
NOT_IDENTITY[GenerationJobSettings] = NOT_IDENTITY[JobSettings]
# A value other than the default for every CLI field, to see each one reach the fingerprint and the command.
OTHER = {int: 3, float: 0.5, bool: True, str: "other", Path: Path("/elsewhere")}


def _click(group: str, name: str) -> click.Command:
    root = typer.main.get_command(app)
    return root.commands[group].commands[name]  # type: ignore[attr-defined]


def test_every_generate_and_ingest_command_is_declared_by_dataclasses() -> None:
    """A new data command (or one written with hand-made options) fails here until it is derived too."""
    found = {}
    for group in app.registered_groups:
        if group.name in ("generate", "ingest"):
            for cmd in group.typer_instance.registered_commands:
                found[(group.name, cmd.name)] = getattr(cmd.callback, "settings_classes", None)
    assert found == {path: (cls, JOBS.get(path, JobSettings)) for path, cls in COMMANDS.items()}


def _hint(cls: type, f: dataclasses.Field) -> type:
    import typing

    hint = typing.get_type_hints(cls)[f.name]
    args = [a for a in typing.get_args(hint) if a is not type(None)]
    return args[0] if args else hint


@pytest.mark.parametrize("path", COMMANDS)
def test_options_are_exactly_the_dataclass_fields(path: tuple[str, str]) -> None:
    cls, job = COMMANDS[path], JOBS.get(path, JobSettings)
    cmd = _click(*path)
    options = {p.name: p for p in cmd.params}
    declared = {f.name: f for c in (cls, job) for f in cli_fields(c)}
    assert set(options) - OWN == set(declared), "an option declared outside its dataclass, or a field without one"
    for name, f in declared.items():
        opt = options[name]
        assert flag_of(f) in opt.opts and opt.help == f.metadata["help"]
        if f.default is not dataclasses.MISSING:
            assert opt.default == f.default, name
    assert options["workers"].default == DEFAULT_WORKERS  # one default everywhere
    assert options["max_bad"].default == (1.0 if path[0] == "generate" else DEFAULT_MAX_BAD)


@pytest.mark.parametrize("cls", [*COMMANDS.values(), JobSettings, GenerationJobSettings])
def test_every_setting_is_in_the_fingerprint_or_said_why_not(cls: type) -> None:
    fields = {f.name: f for f in dataclasses.fields(cls)}
    left_out = {n for n, f in fields.items() if f.metadata.get("cli") and not f.metadata["identity"]}
    assert left_out == set(NOT_IDENTITY.get(cls, {})), "a setting outside the fingerprint that nobody reviewed"
    base = _example(cls)
    job = _example(JobSettings) if not issubclass(cls, JobSettings) else None
    parts = (base, job) if job is not None else (base,)
    if issubclass(cls, JobSettings):
        return  # no `source`: its identity is checked with each source below
    before = identity(*parts)
    assert before["source"] == cls.source and before["format"] == job.format
    for name, f in fields.items():
        if not f.metadata.get("identity"):
            continue
        key = f.metadata["key"] or name
        assert key in before, name
        changed = identity(dataclasses.replace(base, **{name: _other(cls, f, getattr(base, name))}), job)
        assert changed[key] != before[key], f"{name}: changing it leaves the fingerprint alone"
    for name in left_out:
        changed = identity(dataclasses.replace(base, **{name: _other(cls, fields[name], getattr(base, name))}), job)
        assert changed == before, f"{name} is declared outside the fingerprint but changes it"


@pytest.mark.parametrize("path", COMMANDS)
def test_the_rendered_command_parses_back_to_the_same_settings(path: tuple[str, str]) -> None:
    """The reproduction command, fed to the command's own parser, gives back every command field's value."""
    cls = COMMANDS[path]
    s, job = _example(cls), dataclasses.replace(_example(JobSettings), format="lerobot")
    if cls is MetaWorldSettings:  # --split-name and --val-fraction are either/or in the command
        s = dataclasses.replace(s, split=None)
    line = render(s, job, out=Path("/data/out"))
    prefix = cls.command.split()
    assert line.split()[:3] == prefix
    order = getattr(cls, "command_order", None)
    if order is not None:
        assert sorted(order) == sorted(command_names(cls, JobSettings)), "command_order must list every field"
    params = _click(*path).make_context(prefix[-1], line.split()[3:]).params
    assert params["out"] == Path("/data/out") and params["format"] == "lerobot"
    for f in dataclasses.fields(cls):
        if f.metadata.get("command"):
            assert params[f.name] == getattr(s, f.name), f.name


def _example(cls: type):
    """An instance with every CLI field set to a value other than its default (the required ones too)."""
    values = {f.name: _other(cls, f, None if f.default is dataclasses.MISSING else f.default) for f in cli_fields(cls)}
    values.pop("list_only", None)
    if cls is MetaWorldSettings:
        values.update(split_name="test", tasks="reach-v3")
    if cls is LeRobotSettings:
        values.pop("repo_id")
    obj = cls(**values)
    return obj


def _other(cls: type, f: dataclasses.Field, value):
    choices = f.metadata["choices"]
    if choices:
        return next(c for c in choices if c != value)
    kind = _hint(cls, f)
    if kind is list or getattr(kind, "__origin__", None) is list:
        return ["a", "b"] if value != ["a", "b"] else ["c"]
    if kind is dict or getattr(kind, "__origin__", None) is dict:
        return {"x": "1"} if value != {"x": "1"} else {"y": "2"}
    new = OTHER[kind]
    if kind is bool:
        return not value
    if kind in (int, float):
        lo, hi = f.metadata["min"], f.metadata["max"]
        new = (value or 0) + (0.25 if kind is float else 1)
        if hi is not None and new > hi or f.metadata["below"] is not None and new >= f.metadata["below"]:
            new = (lo or 0) + (0.25 if kind is float else 1) if value != (lo or 0) + 1 else lo
        return new
    return new if value != new else f"{new}2"


@pytest.mark.parametrize("path, args", [
    (("generate", "metaworld"), ["--tasks", "reach-v3"]),
    (("ingest", "lerobot"), ["--root", "."]),
    (("ingest", "openx"), ["--data-dir", "."]),
    (("ingest", "vlmbench"), ["--root", "."]),
])
def test_every_bound_is_checked_in_one_line(tmp_path: Path, path: tuple[str, str], args: list[str]) -> None:
    """Below `min`, above `max`, off `choices`: one `error:` line naming the option, exit 2, nothing written."""
    cases = []
    for cls in (COMMANDS[path], JOBS.get(path, JobSettings)):
        for f in cli_fields(cls):
            m = f.metadata
            if m["min"] is not None:
                cases.append((flag_of(f), str(m["min"] - 1)))
            if m["max"] is not None:
                cases.append((flag_of(f), str(m["max"] + 1)))
            if m["choices"] is not None:
                cases.append((flag_of(f), "nowhere"))
    assert cases
    runner = CliRunner()
    out = tmp_path / "never"
    for flag, value in cases:
        res = runner.invoke(app, [*path, *args, flag, value, "--out", str(out)])
        lines = res.output.strip().splitlines()
        assert res.exit_code == 2 and len(lines) == 1 and lines[0].startswith("error: ") and flag in lines[0], \
            (flag, value, res.output)
    assert not out.exists()


def test_from_values_refuses_what_the_cli_would() -> None:
    with pytest.raises(UserError, match="nothing to generate"):
        from_values(MetaWorldSettings, {"successes": 0, "failures": 0})
    with pytest.raises(UserError, match="exactly one of --root"):
        from_values(LeRobotSettings, {})


def test_metaworld_cameras_are_the_simulators() -> None:
    from vlcdata.sim import metaworld as sim
    from vlcdata.sources import settings

    assert settings.CAMERAS == sim.CAMERAS and settings.MW_EPISODE_LIMIT == 500


def test_a_skipped_field_leaves_the_command_and_the_rest_keeps_its_order() -> None:
    """`generate metaworld` names --split-name or --val-fraction, never both (as it always has)."""
    s = dataclasses.replace(_example(MetaWorldSettings), split=None)
    line = render(s, JobSettings(), out=Path("/o"), skip=("val_fraction",))
    assert "--split-name test" in line and "--val-fraction" not in line
    assert line.endswith(f"--episodes-per-unit {s.episodes_per_unit} --format webdataset --out /o")
