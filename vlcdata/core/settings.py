"""Settings declared once: a config dataclass field carries its default, help and bounds; the CLI is derived.

    @dataclass(kw_only=True)
    class RunConfig:
        steps: int = setting(200_000, "Environment steps per seed.", min=1)

    @settings_command(RunConfig)
    def run(out: Path = typer.Option(...), **settings) -> None:
        cfg = from_settings(RunConfig, settings)

`settings_command` gives the Typer command one `--steps`-style option per `setting` field (its default,
help and Typer keywords such as min/max), so a default or a help text exists in exactly one place, as
CleanRL's `Args` does with tyro. Fields declared with plain defaults (or `cli=False`) stay off the CLI.
"""

from __future__ import annotations

import inspect
import typing
from collections.abc import Callable
from dataclasses import MISSING, field, fields
from typing import Any, TypeVar

C = TypeVar("C")


def setting(default: Any = MISSING, help: str = "", *, default_factory: Any = MISSING, cli: bool = True,
            cli_default: Any = MISSING, flag: str | None = None, short: str | None = None,
            extra: dict[str, Any] | None = None, **typer_kwargs: Any) -> Any:
    """A dataclass field that is also a CLI option (`--field-name` unless `flag`, plus `short`). `cli_default`
    is the option's default where the CLI means something else by leaving it out (e.g. "ask the critic");
    `extra` is metadata of a layer built on this one (a data command's fingerprint and checks:
    `vlcdata.core.options`)."""
    metadata = {"help": help, "cli": cli, "cli_default": cli_default, "flag": flag, "short": short,
                "typer": typer_kwargs, **(extra or {})}
    if default_factory is not MISSING:
        return field(default_factory=default_factory, metadata=metadata)
    return field(default=default, metadata=metadata)


def flag_of(f: Any) -> str:
    """A setting field's long option."""
    return f.metadata["flag"] or "--" + f.name.replace("_", "-")


def cli_parameters(cls: type) -> list[inspect.Parameter]:
    """One keyword-only Typer option parameter per `setting` field of the dataclass `cls`."""
    import typer

    hints = typing.get_type_hints(cls)
    params = []
    for f in fields(cls):
        meta = f.metadata
        if not meta.get("cli"):
            continue
        default = meta["cli_default"]
        if default is MISSING:
            default = f.default if f.default is not MISSING else ...
        flag = flag_of(f)
        if hints[f.name] is bool and "/" not in flag and default is True:
            flag = f"{flag}/--no-{flag[2:]}"  # a default of True must be switchable off
        decls = [flag] + ([meta["short"]] if meta.get("short") else [])
        option = typer.Option(default, *decls, help=meta["help"], **meta["typer"])
        params.append(inspect.Parameter(f.name, inspect.Parameter.KEYWORD_ONLY, default=option,
                                        annotation=hints[f.name]))
    return params


def settings_command(*classes: type) -> Callable[[Callable[..., Any]], Callable[..., Any]]:
    """Decorator for a command `fn(own options..., **settings)`: `**settings` becomes the options of `classes`
    (kept as the command's `settings_classes`)."""

    def decorate(fn: Callable[..., Any]) -> Callable[..., Any]:
        signature = inspect.signature(fn, eval_str=True)
        own = [p for p in signature.parameters.values() if p.kind is not inspect.Parameter.VAR_KEYWORD]
        generated = [p for cls in classes for p in cli_parameters(cls)]
        names = [p.name for p in own + generated]
        twice = sorted({n for n in names if names.count(n) > 1})
        if twice:
            raise TypeError(f"{fn.__name__}: options declared twice: {twice}")

        def command(**kwargs: Any) -> Any:
            return fn(**kwargs)

        for attr in ("__name__", "__qualname__", "__doc__", "__module__"):
            setattr(command, attr, getattr(fn, attr))
        params = own + generated
        command.__signature__ = signature.replace(parameters=params)  # type: ignore[attr-defined]
        command.__annotations__ = {p.name: p.annotation for p in params}
        command.settings_classes = classes  # type: ignore[attr-defined]
        return command

    return decorate


def from_settings(cls: type[C], values: dict[str, Any], **fixed: Any) -> C:
    """An instance of `cls` from the CLI's values of its fields (others keep their defaults) and `fixed`."""
    names = {f.name for f in fields(cls)}  # type: ignore[arg-type]
    return cls(**{k: v for k, v in values.items() if k in names and k not in fixed}, **fixed)
