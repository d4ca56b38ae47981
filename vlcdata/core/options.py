"""A data command's settings, declared once as dataclass fields: its options, their checks, its fingerprint
and its reproduction command are all read from them.

    @dataclass(kw_only=True)
    class ToySettings:
        source: ClassVar[str] = "toy"                 # the fingerprint's "source"
        command: ClassVar[str] = "vlcdata ingest toy"  # what the reproduction command starts with
        frames: int = option(48, "Stored frames per episode.", min=1)
        split_rule: str | None = derived()            # filled in by the command; fingerprint only

Built on `vlcdata.core.settings` (the trainer's and SAC's mechanism): an `option` is a `setting` whose
metadata also says how it enters the fingerprint and the command, and how it is checked.
`data_command(ToySettings, JobSettings)` gives the Typer command one option per CLI field; `check(s)`
refuses out-of-range values with one `error:` line naming the option; `identity(s, job)` is the
fingerprint (every identity field, in declaration order, under its `key`); `render(s, job, out=...)` is
the reproduction command (every command field, in `command_order` when a class declares one). A field is
in the fingerprint unless `identity=False` (how a run is executed, or a CLI spelling whose resolved value
a `derived` field carries), and in the command unless `command=False`.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import MISSING, Field, fields
from pathlib import Path
from typing import Any, TypeVar

from vlcdata.core.errors import UserError
from vlcdata.core.settings import flag_of, setting, settings_command

C = TypeVar("C")

data_command = settings_command  # one decorator for every command's declared settings

__all__ = ["check", "cli_fields", "command_names", "data_command", "derived", "flag_of", "from_values",
           "identity", "option", "render"]


def option(default: Any = MISSING, help: str = "", *, flag: str | None = None, short: str | None = None,
           identity: bool = True, command: bool = True, key: str | None = None, min: float | None = None,
           max: float | None = None, below: float | None = None, choices: tuple[str, ...] | None = None,
           cli: bool = True) -> Any:
    """A setting: a CLI option `--field-name` (unless `flag`), checked against min/max/below/choices."""
    extra = {"identity": identity, "command": command and cli, "key": key, "min": min, "max": max,
             "below": below, "choices": choices}
    return setting(default, help, cli=cli, flag=flag, short=short, extra=extra)


def derived(key: str | None = None) -> Any:
    """A fingerprint entry the command resolves (a task list, a split rule): no option, not in the command."""
    return option(None, cli=False, command=False, key=key)


def cli_fields(cls: type) -> list[Field]:
    return [f for f in fields(cls) if f.metadata.get("cli")]


def from_values(cls: type[C], values: dict[str, Any]) -> C:
    """An instance of `cls` from the CLI's values of its fields, `check`ed, then its own `checks()` (the
    ones that relate fields), where it has them."""
    names = {f.name for f in cli_fields(cls)}
    obj = cls(**{k: v for k, v in values.items() if k in names})
    check(obj)
    if hasattr(obj, "checks"):
        obj.checks()
    return obj


def check(obj: Any) -> None:
    """One `error:` line for the first field outside its min/max/below/choices."""
    for f in fields(obj):
        value, meta, flag = getattr(obj, f.name), f.metadata, flag_of(f)
        if value is None or not meta.get("cli"):
            continue
        if meta["choices"] is not None and value not in meta["choices"]:
            raise UserError(f"unknown {flag} {value!r}; choose one of {', '.join(meta['choices'])}")
        lo, hi, below = meta["min"], meta["max"], meta["below"]
        if lo is not None and hi is not None and not lo <= value <= hi:
            raise UserError(f"{flag} must be in [{lo:g}, {hi:g}], got {value:g}")
        if lo is not None and value < lo:
            raise UserError(f"{flag} must be >= {lo:g}, got {value:g}")
        if hi is not None and value > hi:
            raise UserError(f"{flag} must be <= {hi:g}, got {value:g}")
        if below is not None and value >= below:
            raise UserError(f"{flag} must be below {below:g}, got {value:g}")


def identity(*parts: Any) -> dict[str, Any]:
    """The fingerprint: the first part's `source`, then every identity field of every part, in order (a path
    as its string: the fingerprint is JSON)."""
    out: dict[str, Any] = {"source": type(parts[0]).source}
    for obj in parts:
        for f in fields(obj):
            if f.metadata.get("identity"):
                value = getattr(obj, f.name)
                out[f.metadata["key"] or f.name] = str(value) if isinstance(value, Path) else value
    return out


def _words(flag: str, value: Any) -> Iterator[str]:
    if value is None or value is False:
        return
    if value is True:
        yield flag
    elif isinstance(value, float):
        yield f"{flag} {value:g}"
    elif isinstance(value, list | tuple):
        yield f"{flag} {','.join(map(str, value))}"
    else:
        yield f"{flag} {value if not isinstance(value, Path) else str(value)}"


def render(*parts: Any, out: Path | None, skip: tuple[str, ...] = ()) -> str:
    """The reproduction command: the first part's `command`, then each command field (and --out) in the
    first part's `command_order` (default: declaration order, then --out); `skip` leaves fields out."""
    flags: dict[str, tuple[str, Any]] = {}
    for obj in parts:
        for f in fields(obj):
            if f.metadata.get("command") and f.name not in skip:
                flags[f.name] = (flag_of(f), getattr(obj, f.name))
    flags["out"] = ("--out", out)
    order = getattr(parts[0], "command_order", None) or tuple(flags)
    return " ".join([type(parts[0]).command, *(w for name in order if name in flags for w in _words(*flags[name]))])


def command_names(*classes: type) -> set[str]:
    """What `render` can emit: the names a `command_order` must list."""
    return {f.name for cls in classes for f in fields(cls) if f.metadata.get("command")} | {"out"}
