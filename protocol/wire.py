"""The base of every wire model, and the error type that carries field problems."""

from typing import Annotated, Any

from pydantic import BaseModel, ConfigDict, StringConstraints, ValidationError
from pydantic.alias_generators import to_pascal

# What a pattern allows, in words: a refusal says these, not the regular expression.
_PATTERN_WORDS: dict[str, str] = {}


def named_string(pattern: str, allowed: str) -> Any:
    """A string type of ``pattern`` whose refusal says ``allowed`` ("1-64 letters, ...")."""
    _PATTERN_WORDS[pattern] = allowed
    return Annotated[str, StringConstraints(pattern=pattern)]


class WireModel(BaseModel):
    """A payload: snake_case in Python, PascalCase on the wire, immutable, finite numbers only."""

    model_config = ConfigDict(
        alias_generator=to_pascal,
        populate_by_name=True,
        extra="forbid",
        allow_inf_nan=False,
        frozen=True,
    )

    def to_wire(self) -> dict:
        """The JSON-ready dict a client receives (PascalCase keys)."""
        return self.model_dump(by_alias=True, mode="json")

    @classmethod
    def wire_keys(cls) -> list[str]:
        """The PascalCase keys of this payload."""
        return [field.alias or name for name, field in cls.model_fields.items()]


class FieldProblem(WireModel):
    """One bad field of a payload: which key, and what is wrong with it."""

    field: str
    problem: str


class ProtocolError(Exception):
    """A payload the engine refuses. Nothing from it has been stored."""

    def __init__(self, message: str, problems: list[FieldProblem]):
        super().__init__(message)
        self.message = message
        self.problems = problems

    @classmethod
    def single(cls, field: str, problem: str) -> "ProtocolError":
        return cls(f"{field}: {problem}", [FieldProblem(field=field, problem=problem)])


def protocol_error_from(error: ValidationError, message: str) -> ProtocolError:
    """Turn pydantic's errors into field problems that name the wire key and the value sent."""
    problems = []
    for item in error.errors(include_url=False):
        field = ".".join(str(part) for part in item["loc"]) or "(payload)"
        # pydantic prefixes messages of custom validators; the field name says enough.
        problem = item["msg"].removeprefix("Value error, ")
        if item["type"] == "string_pattern_mismatch":
            problem = f"must be {_PATTERN_WORDS.get(item['ctx']['pattern'], problem)}"
        if item["type"] not in ("missing", "extra_forbidden"):
            got = repr(item.get("input"))
            problem += f" (got {got if len(got) <= 80 else got[:77] + '...'})"
        problems.append(FieldProblem(field=field, problem=problem))
    fields = ", ".join(p.field for p in problems)
    return ProtocolError(f"{message}: {fields}", problems)
