"""Render the protocol's tables from the models, so the docs cannot drift from the code.

    python -m protocol.docs                          # print every table
    python -m protocol.docs --update docs/PROTOCOL.md  # rewrite the tables in place

``tests/test_docs.py`` checks that docs/PROTOCOL.md holds exactly these tables.
"""

import re
import sys
from enum import Enum
from pathlib import Path

from annotated_types import Ge, Gt, Le, Lt
from pydantic import ByteSize
from pydantic.fields import FieldInfo

from protocol.hyperparameters import Change, Hyperparameters, change_of, limit_of
from protocol.inbound import CallLearningEngine
from protocol.limits import Limits
from protocol.outbound import (
    BrainSecond,
    BrainStatus,
    ErrorReply,
    Log,
    Loss,
    Prediction,
    TrainerStatus,
)
from protocol.wire import WireModel


def _range(field: FieldInfo) -> str:
    parts = []
    for item in field.metadata:
        if isinstance(item, Ge):
            parts.append(f">= {item.ge}")
        elif isinstance(item, Gt):
            parts.append(f"> {item.gt}")
        elif isinstance(item, Le):
            parts.append(f"<= {item.le}")
        elif isinstance(item, Lt):
            parts.append(f"< {item.lt}")
    annotation = field.annotation
    if isinstance(annotation, type) and issubclass(annotation, Enum):
        parts.append(" or ".join(f"`{member.value}`" for member in annotation))
    return ", ".join(parts)


def _default(field: FieldInfo) -> str:
    if field.is_required():
        return "required"
    value = field.default
    if isinstance(value, bool):
        return f"`{str(value).lower()}`"  # as JSON writes it
    if isinstance(value, ByteSize):
        return f"`{value}` ({value.human_readable()})" if value else "`0`"
    if isinstance(value, tuple) and len(value) == 1:  # a bound: one number for every action
        return f"`{value[0]:g}`"
    return f"`{value.value if isinstance(value, Enum) else value}`"


def _type(field: FieldInfo) -> str:
    annotation = field.annotation
    if isinstance(annotation, type) and issubclass(annotation, Enum):
        return "string"
    if annotation == tuple[float, ...]:
        return "number or list"
    return {int: "int", float: "number", bool: "bool", str: "string"}.get(annotation, "see below")


def hyperparameter_table() -> str:
    rows = [
        "| key | type | default | allowed | a change | meaning |",
        "| --- | --- | --- | --- | --- | --- |",
    ]
    for name, field in Hyperparameters.model_fields.items():
        allowed = _range(field)
        if limit := limit_of(name):
            allowed += f", <= `{Limits.model_fields[limit].alias}` (a limit)"
        rows.append(
            f"| `{field.alias}` | {_type(field)} | {_default(field)} | {allowed} | "
            f"{_CHANGE_WORDS[change_of(name)]} | {field.description} |"
        )
    return "\n".join(rows)


_CHANGE_WORDS = {Change.TUNE: "tunes", Change.REBUILD: "**rebuilds**"}


def limits_table() -> str:
    rows = ["| flag | reported as | default | meaning |", "| --- | --- | --- | --- |"]
    for name, field in Limits.model_fields.items():
        flag = "--" + name.replace("_", "-")
        rows.append(f"| `{flag}` | `{field.alias}` | {_default(field)} | {field.description} |")
    return "\n".join(rows)


def fields_table(model: type[WireModel]) -> str:
    rows = ["| key | default | meaning |", "| --- | --- | --- |"]
    for field in model.model_fields.values():
        rows.append(f"| `{field.alias}` | {_default(field)} | {field.description or ''} |")
    return "\n".join(rows)


SECTIONS = {
    "hyperparameters": hyperparameter_table,
    "limits": limits_table,
    "call-learning-engine": lambda: fields_table(CallLearningEngine),
    "receive-prediction": lambda: fields_table(Prediction),
    "receive-loss": lambda: fields_table(Loss),
    "receive-log": lambda: fields_table(Log),
    "receive-error": lambda: fields_table(ErrorReply),
    "brain-status": lambda: fields_table(BrainStatus),
    "trainer-status": lambda: fields_table(TrainerStatus),
    "brain-second": lambda: fields_table(BrainSecond),
}


def render(name: str) -> str:
    """One table between its markers, as it stands in docs/PROTOCOL.md."""
    return f"<!-- table:{name} -->\n{SECTIONS[name]()}\n<!-- /table:{name} -->"


def update(text: str) -> str:
    """``text`` with every marked table replaced by its current rendering."""
    for name in SECTIONS:
        pattern = re.compile(rf"<!-- table:{name} -->.*?<!-- /table:{name} -->", re.DOTALL)
        text = pattern.sub(lambda _match, name=name: render(name), text)
    return text


if __name__ == "__main__":
    if sys.argv[1:2] == ["--update"]:
        path = Path(sys.argv[2])
        path.write_text(update(path.read_text()))
    else:
        print("\n\n".join(render(name) for name in SECTIONS))
