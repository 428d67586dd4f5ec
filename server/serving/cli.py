"""``neurostudio-engine`` / ``python -m server``: flags from EngineSettings and Limits."""

import argparse
import logging
import multiprocessing
import os
import sys
from collections.abc import Sequence
from pathlib import Path

from pydantic import BaseModel, ByteSize

from protocol.limits import Limits
from server import ENGINE_NAME, __version__
from server.serving.settings import EngineSettings


def _add_fields(parser: argparse.ArgumentParser, model: type[BaseModel], skip=()) -> None:
    for name, field in model.model_fields.items():
        if name in skip:
            continue
        flag = "--" + name.replace("_", "-")
        default = field.default
        if isinstance(default, ByteSize) and default:
            default = f"{int(default)} = {default.human_readable()}"
        help_text = f"{field.description} (default: {default})"
        if field.annotation is bool:
            parser.add_argument(flag, action="store_true", help=field.description)
        elif field.annotation == tuple[str, ...]:
            parser.add_argument(flag, action="append", default=[], help=field.description)
        else:
            kind = field.annotation if field.annotation in (int, float, str) else str
            kind = Path if field.annotation is Path else kind
            parser.add_argument(flag, type=kind, default=field.default, help=help_text)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog=ENGINE_NAME,
        description="The NeuroStudio learning engine: a Socket.IO server that trains a DQN "
        "brain per named agent. Games connect to http://HOST:PORT and emit CallLearningEngine. "
        f"'{ENGINE_NAME} export --help': write a saved brain as ONNX (as neurostudio-export).",
    )
    parser.add_argument("--version", action="version", version=f"{ENGINE_NAME} {__version__}")
    _add_fields(parser, EngineSettings, skip={"limits"})
    limits = parser.add_argument_group("limits (safe bounds on what a client may ask)")
    _add_fields(limits, Limits)
    return parser


TOKEN_VARIABLE = "NEUROSTUDIO_TOKEN"  # --token without it showing in process lists


def parse_settings(argv: Sequence[str] | None = None) -> EngineSettings:
    args = vars(build_parser().parse_args(argv))
    limits = {name: args.pop(name) for name in Limits.model_fields}
    args["token"] = args["token"] or os.environ.get(TOKEN_VARIABLE) or None
    return EngineSettings(**args, limits=Limits(**limits))


def main(argv: Sequence[str] | None = None) -> int:
    # In the standalone executable (scripts/build-executable.sh) a training process is the
    # same program started again with multiprocessing's arguments: this runs it and exits.
    # Elsewhere it does nothing.
    multiprocessing.freeze_support()
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv[:1] == ["export"]:  # the standalone program's way to neurostudio-export
        from server.learning.export import main as export

        return export(argv[1:])
    try:
        settings = parse_settings(argv)
    except ValueError as error:  # pydantic's ValidationError is a ValueError
        print(f"{ENGINE_NAME}: {error}", file=sys.stderr)
        return 2
    logging.basicConfig(
        level=logging.INFO,
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
        datefmt="%H:%M:%S",
        stream=sys.stdout,
    )
    from server.serving.app import run  # imports torch: after --help has had its chance to be fast

    return run(settings)
