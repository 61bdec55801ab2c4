"""One options system for every stage: grouped pydantic models, loadable from a file.

Each stage defines one :class:`StageOptions` subclass whose fields are groups (themselves
:class:`OptionGroup` models), for example ``VisionOptions.background.samples``.  The
stage's CLI calls :func:`add_options_arguments` to get ``--options FILE`` (YAML or JSON,
any subset of the groups) and ``--print-options`` (the defaults, as YAML), and
:func:`options_from_args` to resolve them; the resolved options go into every output's
provenance through :meth:`StageOptions.to_dict`.

The models are closed (a misspelt key is an error naming the file and the key) and frozen
(a resolved options object is never changed behind a caller's back).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any, TypeVar

import yaml
from pydantic import BaseModel, ConfigDict, ValidationError

from pipeline.io import PipelineError

T = TypeVar("T", bound="StageOptions")


class OptionGroup(BaseModel):
    """A group of related options of one stage (closed, frozen, validated defaults)."""

    model_config = ConfigDict(extra="forbid", frozen=True, validate_default=True)


class StageOptions(OptionGroup):
    """All options of one stage, as groups; subclass it once per stage."""

    @classmethod
    def load(cls: type[T], path: str | Path) -> T:
        """Read options from a YAML (``.yaml``/``.yml``) or JSON file.

        The file may hold any subset of the groups and keys; the rest keep their
        defaults.

        Raises
        ------
        PipelineError
            one line naming the file and the first bad key, or a syntax error.
        """
        p = Path(path)
        if not p.is_file():
            raise PipelineError(f"{p}: options file not found; print the defaults with "
                                "--print-options and save them there")
        text = p.read_text(encoding="utf-8")
        try:
            data = yaml.safe_load(text) if p.suffix in (".yaml", ".yml") else json.loads(text)
        except (yaml.YAMLError, json.JSONDecodeError) as exc:
            first = str(exc).splitlines()[0]
            raise PipelineError(f"{p}: not valid {'YAML' if p.suffix != '.json' else 'JSON'} "
                                f"({first}); fix the syntax") from None
        return cls.from_dict(data or {}, source=str(p))

    @classmethod
    def from_dict(cls: type[T], data: dict[str, Any], *, source: str = "options") -> T:
        """Validate a (possibly partial) nested dict; errors name ``source`` and the key."""
        if not isinstance(data, dict):
            raise PipelineError(f"{source}: top level must be a mapping of option groups")
        try:
            return cls.model_validate(data)
        except ValidationError as exc:
            err = exc.errors()[0]
            key = ".".join(str(k) for k in err["loc"]) or "<top level>"
            msg = str(err["msg"]).removeprefix("Value error, ")
            raise PipelineError(f"{source}: option '{key}' invalid: {msg}; see "
                                "--print-options for the keys and their defaults") from None

    def to_dict(self) -> dict[str, Any]:
        """Plain nested dict (JSON-ready), e.g. for provenance."""
        return self.model_dump(mode="json")

    def to_yaml(self) -> str:
        """The options as YAML, groups in declaration order."""
        return yaml.safe_dump(self.to_dict(), sort_keys=False)


def add_options_arguments(parser: argparse.ArgumentParser) -> None:
    """Add ``--options FILE`` and ``--print-options`` to a stage's parser."""
    parser.add_argument("--options", metavar="FILE", default=None,
                        help="stage options as YAML or JSON (any subset of the groups); "
                             "see --print-options")
    parser.add_argument("--print-options", action="store_true",
                        help="print the stage's default options as YAML and exit")


def options_from_args(cls: type[T], args: argparse.Namespace) -> T | None:
    """Resolve ``--options``; on ``--print-options`` print the defaults and return None.

    A caller that gets None returns exit status 0 at once.
    """
    if getattr(args, "print_options", False):
        sys.stdout.write(cls().to_yaml())
        return None
    path = getattr(args, "options", None)
    return cls.load(path) if path else cls()
