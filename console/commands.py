"""The console's command line: parsing, completion and argument help for the mobility commands.

Syntax: `NAME key=value key=value`, e.g. `ARC_TO arc_length_m=3 waydisc_m=0.5`. Values are
numbers (`3`, `-1.5`), angles in radians or with a `deg` suffix on a `_rad` argument
(`delta_heading_rad=30deg`), booleans (`true/false`, `on/off`, `1/0`) and points
(`goal=1.5,-2` or `goal=[1.5,-2]`, metres).

The console checks only the syntax (the command exists, the argument names exist, the values
parse). Ranges and combinations are the flight software's to judge: the gateway answers every
well-formed command with its own accept or reject reason, and that is what the operator sees.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from rich.markup import escape

from console.errors import ConsoleError
from firmware_model.commands import COMMAND_SPECS


class CommandLineError(ConsoleError, ValueError):
    """The typed line is not a well-formed command; the message says what is wrong and what to type."""


@dataclass(frozen=True)
class ArgHelp:
    """One argument of a mobility command, as the console describes and parses it."""

    name: str
    kind: str
    """float | int | bool | point | str."""
    unit: str = ""
    minimum: float | None = None
    maximum: float | None = None
    required: bool = True
    default: Any = None
    help: str = ""

    def describe(self) -> str:
        """`name (unit, min..max, default)`: the label the help line shows."""
        parts: list[str] = [self.unit or self.kind]
        if self.minimum is not None or self.maximum is not None:
            low = "" if self.minimum is None else f"{self.minimum:.4g}"
            high = "" if self.maximum is None else f"{self.maximum:.4g}"
            parts.append(f"{low}..{high}")
            if self.unit == "rad":
                low = "" if self.minimum is None else f"{math.degrees(self.minimum):.4g}"
                high = "" if self.maximum is None else f"{math.degrees(self.maximum):.4g}"
                parts.append(f"{low}..{high} deg")
        if not self.required:
            parts.append("optional" if self.default is None else f"default {format_default(self.default)}")
        return f"{self.name} ({', '.join(parts)})"


def format_default(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        return f"{value:g}"
    return str(value)


@dataclass(frozen=True)
class CommandHelp:
    """One mobility command: its name, its arguments in the order an operator types them, its help."""

    name: str
    args: tuple[ArgHelp, ...]
    help: str = ""

    def arg(self, name: str) -> ArgHelp | None:
        for arg in self.args:
            if arg.name == name:
                return arg
        return None


def load_command_specs() -> dict[str, CommandHelp]:
    """The console's view of `firmware_model.commands.COMMAND_SPECS`, in the specs' own order."""
    return {
        name: CommandHelp(
            name=spec.name,
            help=spec.help,
            args=tuple(
                ArgHelp(
                    name=arg.name,
                    kind=arg.type,
                    unit=arg.unit,
                    minimum=arg.minimum,
                    maximum=arg.maximum,
                    required=arg.required,
                    default=arg.default,
                    help=arg.help,
                )
                for arg in spec.args
            ),
        )
        for name, spec in COMMAND_SPECS.items()
    }


TRUE_WORDS = frozenset({"true", "on", "yes", "1"})
FALSE_WORDS = frozenset({"false", "off", "no", "0"})


def parse_value(arg: ArgHelp, text: str) -> Any:
    """Turn one typed value into what the gateway expects for `arg`; raise CommandLineError if it cannot."""
    raw = text.strip()
    if arg.kind == "bool":
        word = raw.lower()
        if word in TRUE_WORDS:
            return True
        if word in FALSE_WORDS:
            return False
        raise CommandLineError(f"{arg.name}={raw}: expected true or false")
    if arg.kind == "point":
        inner = raw.removeprefix("[").removesuffix("]").removeprefix("(").removesuffix(")")
        pieces = [p for p in inner.replace(" ", "").split(",") if p]
        if len(pieces) != 2:
            raise CommandLineError(
                f"{arg.name}={raw}: expected a point x,y in metres, e.g. {arg.name}=1.5,-2"
            )
        try:
            return [float(pieces[0]), float(pieces[1])]
        except ValueError as exc:
            raise CommandLineError(f"{arg.name}={raw}: x and y must be numbers (m)") from exc
    if arg.kind in ("float", "int"):
        number_text = raw
        scale = 1.0
        if arg.name.endswith("_rad") and raw.lower().endswith("deg"):
            number_text = raw[:-3]
            scale = math.pi / 180.0
        try:
            value = float(number_text) * scale
        except ValueError as exc:
            unit_hint = " (or degrees with a deg suffix)" if arg.name.endswith("_rad") else ""
            raise CommandLineError(
                f"{arg.name}={raw}: expected a number in {arg.unit or arg.kind}{unit_hint}"
            ) from exc
        if not math.isfinite(value):
            raise CommandLineError(f"{arg.name}={raw}: expected a finite number")
        if arg.kind == "int":
            if value != int(value):
                raise CommandLineError(f"{arg.name}={raw}: expected a whole number")
            return int(value)
        return value
    return raw


def split_words(line: str) -> list[str]:
    """Words of a command line; a bracketed point may contain spaces (`goal=[1, 2]`)."""
    words: list[str] = []
    current = ""
    depth = 0
    for char in line:
        if char in "[(":
            depth += 1
        elif char in "])":
            depth = max(depth - 1, 0)
        if char.isspace() and depth == 0:
            if current:
                words.append(current)
            current = ""
        else:
            current += char
    if current:
        words.append(current)
    return words


def find_command(name: str, commands: Mapping[str, CommandHelp]) -> CommandHelp | None:
    """The command with this name, case-insensitively."""
    return commands.get(name.upper())


def parse_command_line(line: str, commands: Mapping[str, CommandHelp]) -> tuple[str, dict[str, Any]]:
    """`NAME key=value ...` -> (NAME, args); raise CommandLineError naming the first problem."""
    words = split_words(line)
    if not words:
        raise CommandLineError("empty command: type a command name, e.g. ARC_TO arc_length_m=3 waydisc_m=0.5")
    spec = find_command(words[0], commands)
    if spec is None:
        raise CommandLineError(f"unknown command {words[0]!r}; known: {', '.join(sorted(commands))}")
    args: dict[str, Any] = {}
    for word in words[1:]:
        key, sep, value = word.partition("=")
        if not sep or not key:
            raise CommandLineError(
                f"{word!r}: arguments are key=value, e.g. {spec.args[0].name}=1"
                if spec.args
                else f"{word!r}: {spec.name} takes no arguments"
            )
        arg = spec.arg(key)
        if arg is None:
            known = ", ".join(a.name for a in spec.args) or "none"
            raise CommandLineError(f"{spec.name} has no argument {key!r}; its arguments: {known}")
        if key in args:
            raise CommandLineError(f"{key} given twice")
        if not value:
            raise CommandLineError(f"{key}= needs a value ({arg.describe()})")
        args[key] = parse_value(arg, value)
    return spec.name, args


def complete(line: str, commands: Mapping[str, CommandHelp]) -> str | None:
    """The line extended by the one completion that fits, or None.

    A partial command name completes to the name and a space; after a command, a partial
    argument name completes to `name=`; after a trailing space, the next argument not yet
    given is offered. Only unambiguous completions are offered (the first in spec order
    for arguments, so required ones come first).
    """
    if not line or line.endswith("  "):
        return None
    words = split_words(line)
    ends_with_space = line[-1].isspace()
    if len(words) == 1 and not ends_with_space:
        matches = sorted(name for name in commands if name.startswith(words[0].upper()))
        if not matches:
            return None
        exact = [m for m in matches if m == words[0].upper()]
        chosen = exact[0] if exact else (matches[0] if len(matches) == 1 else common_prefix(matches))
        if chosen == words[0].upper() and not exact:
            return None
        suffix = " " if chosen in commands else ""
        return line[: len(line) - len(words[0])] + chosen + suffix
    spec = find_command(words[0], commands)
    if spec is None:
        return None
    given = {w.partition("=")[0] for w in words[1:] if "=" in w}
    if ends_with_space:
        for arg in spec.args:
            if arg.name not in given:
                return line + arg.name + "="
        return None
    last = words[-1]
    if "=" in last:
        return None
    for arg in spec.args:
        if arg.name.startswith(last) and arg.name not in given:
            return line + arg.name[len(last) :] + "="
    return None


def common_prefix(names: list[str]) -> str:
    """The longest prefix shared by every name."""
    prefix = names[0]
    for name in names[1:]:
        while not name.startswith(prefix):
            prefix = prefix[:-1]
    return prefix


def describe_line(line: str, commands: Mapping[str, CommandHelp]) -> str:
    """Help for what is being typed: the matching commands, or the command's arguments and their units."""
    words = split_words(line)
    if not words:
        return "commands: " + "  ".join(sorted(commands)) + "   (Tab completes)"
    spec = find_command(words[0], commands)
    if spec is None or (
        len(words) == 1
        and not line[-1:].isspace()
        and len([n for n in commands if n.startswith(words[0].upper())]) > 1
    ):
        matches = sorted(name for name in commands if name.startswith(words[0].upper()))
        if not matches:
            return f"no command starts with {words[0]!r}; known: " + "  ".join(sorted(commands))
        return "commands: " + "  ".join(matches)
    typing = ""
    given = {w.partition("=")[0] for w in words[1:] if "=" in w}
    if words[1:] and not line[-1:].isspace():
        partial = words[-1].partition("=")[0]
        typed = [a.name for a in spec.args if a.name == partial]
        typed += [a.name for a in spec.args if a.name.startswith(partial) and a.name not in given]
        typing = typed[0] if typed else ""
    parts: list[str] = []
    for arg in spec.args:
        label = arg.describe()
        if arg.name == typing:
            parts.append(
                f"[b]{escape(label)}[/b]: {escape(arg.help)}" if arg.help else f"[b]{escape(label)}[/b]"
            )
        elif arg.name in given:
            parts.append(f"[dim]{escape(label)}[/dim]")
        else:
            parts.append(escape(label))
    head = f"[b]{spec.name}[/b]"
    if spec.help and not typing:
        head += f" - {escape(spec.help)}"
    return head + ("  |  " + "  ".join(parts) if parts else "  (no arguments)")
