"""Values as the command line gives them, in one syntax for every entry point.

A value written as text (a flag's value, ``--set key=value``, ``--grid key=v1,v2``,
``--team_set TEAM:key=value``, ``--env_option key=value``) reads the same everywhere
(``parse_value``): a Python literal (``3``, ``3e-4``, ``'flee'``, ``None``, ``True``,
``(64, 64)``, ``[64, 64]``), else a JSON one (``true``, ``false``, ``null``), else a
bracketed list whose items are read the same way (``[random,flee]``), else the text
itself (``flee``). JSON and TOML files give typed values already; their lists are the
same ``[64, 64]``.
"""

from __future__ import annotations

import ast
import json
from collections.abc import Callable, Sequence
from typing import Any

from mira_marl.core.errors import UserError

#: Brackets that group a list item's commas (``[64,64],[32,32]`` is two items).
_OPEN, _CLOSE = "([{", ")]}"


def split_top_level(text: str, sep: str = ",") -> list[str]:
    """``text`` split at the ``sep`` that no bracket or quote encloses:
    ``"[64,64],[32,32]"`` -> ``["[64,64]", "[32,32]"]``, ``"1,3,5"`` -> ``["1", "3", "5"]``."""
    parts, depth, quote, start = [], 0, "", 0
    for i, ch in enumerate(text):
        if quote:
            quote = "" if ch == quote else quote
        elif ch in "'\"":
            quote = ch
        elif ch in _OPEN:
            depth += 1
        elif ch in _CLOSE:
            depth = max(depth - 1, 0)
        elif ch == sep and depth == 0:
            parts.append(text[start:i])
            start = i + 1
    parts.append(text[start:])
    return parts


def parse_value(raw: str) -> Any:
    """One value as text -> the value it stands for (the module docstring's order)."""
    text = raw.strip()
    try:
        return ast.literal_eval(text)
    except (ValueError, SyntaxError, TypeError, MemoryError, RecursionError):
        pass
    try:  # JSON's spellings of the constants: true, false, null
        return json.loads(text)
    except (ValueError, RecursionError):
        pass
    if len(text) >= 2 and text[0] == "[" and text[-1] == "]":  # [random,flee]: bare words
        inner = text[1:-1].strip()
        return [parse_value(part) for part in split_top_level(inner)] if inner else []
    return raw


def parse_options(items: Sequence[str]) -> dict[str, Any]:
    """``["num_predators=4", "scripted={}"]`` -> ``{"num_predators": 4, "scripted": {}}``."""
    out: dict[str, Any] = {}
    for item in items:
        key, sep, raw = item.partition("=")
        if not sep or not key:
            raise UserError(f"env option {item!r} must look like key=value")
        out[key.strip()] = parse_value(raw)  # bare strings such as prey_policy=flee stay
    return out


# ------------------------------------------------------------------ flags on the command line
def _list_items(text: str) -> list[str] | None:
    """A bracketed list flag value as the separate words argparse-style parsers take
    (``"[64,64]"`` -> ``["64", "64"]``), or None if ``text`` is not one."""
    if not (text.startswith("[") and text.endswith("]")):
        return None
    value = parse_value(text)
    if not isinstance(value, list | tuple):
        return None
    return [str(v) for v in value]


def expand_list_values(argv: Sequence[str], is_list_flag: Callable[[str], bool]) -> list[str]:
    """``--masac.hidden [64,64]`` (or ``--masac.hidden=[64,64]``, or the shell's
    ``[64, 64]`` split in two words) -> ``--masac.hidden 64 64``, the form tyro parses,
    for every flag ``is_list_flag`` accepts (its name without dashes, hyphens as
    underscores). Other arguments pass unchanged; a value that is no list is left for the
    parser to report."""
    out: list[str] = []
    args = list(argv)
    i = 0
    while i < len(args):
        arg = args[i]
        i += 1
        if arg == "--":
            out.extend(args[i - 1 :])
            break
        flag, eq, value = arg.partition("=")
        if not flag.startswith("--") or not is_list_flag(flag[2:].replace("-", "_")):
            out.append(arg)
            continue
        if eq:
            words, used = [value], 0
        elif i < len(args) and args[i].startswith("["):
            words, used = [args[i]], 1
            # The shell split "[64, 64]" at its spaces: join the words back to the "]".
            while not words[-1].endswith("]") and i + used < len(args):
                words.append(args[i + used])
                used += 1
        else:
            out.append(arg)
            continue
        items = _list_items(" ".join(words))
        if items is None:
            out.append(arg)
            continue
        out.append(flag)
        out.extend(items)
        i += used
    return out


#: Words that read as a boolean value given to a switch (``--x false``).
_BOOL_WORDS = {"true", "false", "yes", "no", "on", "off", "1", "0"}


def expand_choice_switches(
    argv: Sequence[str], choices: Callable[[str], tuple[str, ...] | None]
) -> list[str]:
    """A setting that is a boolean or one of a few words (``system.compile``: true, false
    or auto) keeps the switch pair every boolean has: ``--system.compile`` ->
    ``--system.compile True``, ``--system.no_compile`` -> ``--system.compile False``, and
    a value (``--system.compile=false``, ``--system.compile auto``) -> the spelling tyro
    parses (``True``, ``False`` or the word). ``choices(name)``: the setting's words
    besides true and false, or None for any other flag. Other arguments pass unchanged."""
    out: list[str] = []
    args = list(argv)
    i = 0
    while i < len(args):
        arg = args[i]
        i += 1
        if arg == "--":
            out.extend(args[i - 1 :])
            break
        flag, eq, value = arg.partition("=")
        if not flag.startswith("--"):
            out.append(arg)
            continue
        name = flag[2:].replace("-", "_")
        group, dot, leaf = name.rpartition(".")
        off = f"{group}{dot}{leaf.removeprefix('no_')}"
        if leaf.startswith("no_") and not eq and choices(off) is not None:
            out += [f"--{off}", "False"]
            continue
        words = choices(name)
        if words is None:
            out.append(arg)
            continue
        if not eq and i < len(args) and not args[i].startswith("-"):
            value, eq = args[i], "="
            i += 1
        if not eq:
            out += [f"--{name}", "True"]
            continue
        word = value.strip().lower()
        given = value if word in words else {"true": "True", "false": "False"}.get(word)
        if given is None and word in _BOOL_WORDS:
            given = "True" if word in ("yes", "on", "1") else "False"
        out += [f"--{name}", value if given is None else given]  # a bad word: tyro names it
    return out


def bool_flag_value_error(
    argv: Sequence[str], is_bool_flag: Callable[[str], bool], *, positionals: bool = False
) -> str | None:
    """Why ``argv`` gives a boolean flag a value (``--system.compile false``,
    ``--system.compile=false``), with the flag pair to write instead; None if it does not.
    Boolean settings are switch pairs (``--x`` / ``--no_x``) on the command line.
    ``positionals``: the command takes positional words too, so only a boolean word
    after a switch (``false``, ``no``, ``0``, ...) reads as its value."""
    args = list(argv)
    for i, arg in enumerate(args):
        if arg == "--":
            return None
        flag, eq, value = arg.partition("=")
        if not flag.startswith("--"):
            continue
        name = flag[2:].replace("-", "_")
        group, dot, leaf = name.rpartition(".")
        off_base = f"{group}{dot}{leaf.removeprefix('no_')}"
        if is_bool_flag(name):
            base = name
        elif leaf.startswith("no_") and is_bool_flag(off_base):
            base = off_base
        else:
            continue
        if eq:
            given = value
        elif i + 1 < len(args) and not args[i + 1].startswith("-"):
            given = args[i + 1]
            if positionals and given.lower() not in _BOOL_WORDS:
                continue  # a positional word after a bare switch
        else:
            continue  # a bare switch, as it should be
        on, off = f"--{base}", f"--{group}{dot}no_{base.rpartition('.')[2]}"
        if "-" in flag[2:]:  # in the spelling the user wrote: --dry-run, --no-dry-run
            on, off = "--" + on[2:].replace("_", "-"), "--" + off[2:].replace("_", "-")
        return (
            f"{flag} takes no value (got {given!r}): it is a switch; write {on} to turn it "
            f"on or {off} to turn it off"
        )
    return None
