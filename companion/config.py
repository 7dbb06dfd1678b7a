"""``companion run --config companion.toml``: the run's options from a TOML file.

The file holds the long options of ``companion run`` without their dashes, as keys of the top
level or of a ``[run]`` table (``connect = "tcp:127.0.0.1:5760"``, ``state-dir = "/var/lib/
companion"``, ``http = "0.0.0.0:8080"``, ``push = true``; ``_`` and ``-`` alike). They are put on
the command line before what was typed there, so the command line overrides the file, and every
value goes through the same checks as when typed. An unknown key, or a value of a type an
option cannot take, is one line naming the file and the key.
"""

from __future__ import annotations

import argparse
import tomllib
from pathlib import Path
from typing import Any


class ConfigError(ValueError):
    """A config file that cannot be used."""


def _config_path(argv: list[str]) -> Path | None:
    for i, arg in enumerate(argv):
        if arg == "--config":
            if i + 1 >= len(argv):
                raise ConfigError("--config needs a file")
            return Path(argv[i + 1])
        if arg.startswith("--config="):
            return Path(arg.split("=", 1)[1])
    return None


def expand(argv: list[str], run_parser: argparse.ArgumentParser) -> list[str]:
    """``argv`` (after ``run``) with the options of its ``--config`` file put first."""
    path = _config_path(argv)
    if path is None:
        return argv
    try:
        table: dict[str, Any] = tomllib.loads(path.read_text("utf-8"))
    except FileNotFoundError:
        raise ConfigError(f"{path}: no such config file") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{path}: not TOML ({exc})") from None
    if isinstance(table.get("run"), dict):
        table = {**{k: v for k, v in table.items() if k != "run"}, **table["run"]}
    options = {opt: action for action in run_parser._actions for opt in action.option_strings}
    words: list[str] = []
    for key, value in table.items():
        option = "--" + key.replace("_", "-")
        action = options.get(option)
        if action is None or option in ("--config", "--help"):
            raise ConfigError(f"{path}: unknown option {key!r} (see companion run --help)")
        if action.nargs == 0:  # a switch: true sets it; false leaves it off
            if not isinstance(value, bool):
                raise ConfigError(f"{path}: {key} takes true or false, not {value!r}")
            words += [option] * value
        elif isinstance(value, (str, int, float)) and not isinstance(value, bool):
            words += [option, str(value)]
        else:
            raise ConfigError(f"{path}: {key} takes a string or a number, not {value!r}")
    return words + argv
