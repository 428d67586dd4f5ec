"""Server limits: what one client may ask of the engine. Flags of the engine's CLI.

Each limit's default and description live here only; ``--help``, ``ReceiveEngineInfo`` and
the error messages read them from this model.
"""

from pydantic import Field

from protocol.wire import WireModel


class Limits(WireModel):
    """Safe bounds on every size a game controls, so one client cannot exhaust the engine."""

    max_payload_bytes: int = Field(
        65536, ge=256, description="largest event payload accepted, in bytes of JSON"
    )
    max_layers: int = Field(8, ge=0, description="most hidden layers a brain may have")
    max_nodes: int = Field(1024, ge=1, description="most units per hidden layer")
    max_buffer_size: int = Field(
        1_000_000, ge=1, description="largest replay buffer (transitions) a brain may have"
    )
    max_actions: int = Field(1024, ge=1, description="largest MaxActions (action space size)")
    max_observation_length: int = Field(
        1024, ge=1, description="most digits (or numbers) in one observation"
    )
    max_brains: int = Field(1024, ge=1, description="most named brains the engine holds at once")
    max_pending_rounds: int = Field(
        8,
        ge=1,
        description=(
            "training rounds a brain may have waiting; when transitions arrive faster than "
            "training, rounds beyond this are skipped (counted as RoundsSkipped)"
        ),
    )
