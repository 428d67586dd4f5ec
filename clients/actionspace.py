"""Integer action keys for an agent made of several action groups.

NeuroStudio gives an agent one or more *action groups* (for example ``Location`` and
``Body``); on every step the agent picks exactly one *instance* from each group. The engine
does not learn per group: it learns over every combination of one instance per group, which
NeuroStudio calls "MaxActions". Each combination gets an integer key ``1..N`` so that a DQN
can use a single output per key.

Keys follow :func:`itertools.product` over the groups in the order they were given, so the
first group varies slowest::

    >>> space = define_action_space({"Location": ("Bowl", "Cone"), "Body": ("Walk", "Jump")})
    >>> [space.describe(k) for k in space.keys()]
    ['Bowl+Walk', 'Bowl+Jump', 'Cone+Walk', 'Cone+Jump']
    >>> space.key(Location="Cone", Body="Walk")
    3
"""

from __future__ import annotations

import itertools
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field

# Keys start at 1 because NeuroStudio reserves 0 for "no action yet".
FIRST_KEY = 1


@dataclass(frozen=True)
class ActionSpace:
    """All combinations of one instance per action group, numbered ``1..N``.

    Build it with :func:`define_action_space`; ``groups`` holds ``(group name, instances)``
    pairs in order.
    """

    groups: tuple[tuple[str, tuple[str, ...]], ...]
    # Derived from ``groups``; kept out of __init__/eq so equality depends on groups only.
    _combinations: tuple[tuple[str, ...], ...] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        _validate_groups(self.groups)
        combos = tuple(itertools.product(*(instances for _, instances in self.groups)))
        # The dataclass is frozen, so the derived field has to bypass __setattr__.
        object.__setattr__(self, "_combinations", combos)

    def __len__(self) -> int:
        """Return the number of keys N (NeuroStudio's MaxActions)."""
        return len(self._combinations)

    @property
    def size(self) -> int:
        """The number of keys N; the same as ``len(space)``."""
        return len(self._combinations)

    @property
    def group_names(self) -> tuple[str, ...]:
        """The group names in key order (the first one varies slowest)."""
        return tuple(name for name, _ in self.groups)

    def instances(self, group: str) -> tuple[str, ...]:
        """Return the instances of ``group``; ValueError if there is no such group."""
        for name, instances in self.groups:
            if name == group:
                return instances
        raise ValueError(f"unknown action group {group!r}; groups are {list(self.group_names)}")

    def __iter__(self) -> Iterator[int]:
        """Iterate over the keys ``1..N``, like :meth:`keys`."""
        return iter(self.keys())

    def __contains__(self, key: object) -> bool:
        """Return whether ``key`` is a valid action key of this space."""
        return isinstance(key, int) and not isinstance(key, bool) and key in self.keys()

    def keys(self) -> range:
        """Return every valid key, ``1..N``."""
        return range(FIRST_KEY, FIRST_KEY + len(self))

    def key(self, **choice: str) -> int:
        """Return the key of the combination that picks ``choice[group]`` in every group.

        Every group must be named exactly once, e.g. ``key(Location="Cone", Body="Jump")``.
        """
        _check_group_names(choice, self.group_names)
        index = 0
        # Mixed-radix number with the first group as the most significant digit, which is
        # exactly the order itertools.product enumerates in.
        for name, instances in self.groups:
            picked = choice[name]
            if picked not in instances:
                raise ValueError(
                    f"unknown instance {picked!r} for group {name!r}; allowed: {list(instances)}"
                )
            index = index * len(instances) + instances.index(picked)
        return FIRST_KEY + index

    def choice(self, key: int) -> dict[str, str]:
        """Return ``{group name: instance}`` for ``key``; ValueError if key is not in 1..N."""
        combination = self._combinations[self._index(key)]
        return dict(zip(self.group_names, combination, strict=True))

    def describe(self, key: int) -> str:
        """Return the instances of ``key`` joined by ``+``, e.g. ``"Cone+Jump"``."""
        return "+".join(self._combinations[self._index(key)])

    def _index(self, key: int) -> int:
        # bool is an int subclass, but True as an action key is almost certainly a bug, and
        # 1.0 would pass the range test yet fail as a tuple index.
        if isinstance(key, bool) or not isinstance(key, int) or key not in self.keys():
            raise ValueError(f"action key must be an int in {FIRST_KEY}..{len(self)}, got {key!r}")
        return key - FIRST_KEY


def define_action_space(groups: Mapping[str, Sequence[str]]) -> ActionSpace:
    """Build the action space of an agent whose action groups are ``groups``.

    ``groups`` maps each group name to its instance names, in order. Raises ValueError for
    zero groups, an empty group or a duplicate instance name within a group.
    """
    frozen = []
    for name, instances in groups.items():
        # A bare string is a Sequence of characters; treating "Walk" as W/a/l/k would be
        # a silent mistake, so reject it.
        if isinstance(instances, str) or len(instances) == 0:
            raise ValueError(
                f"action group {name!r} needs a non-empty sequence of instance names, "
                f"got {instances!r}"
            )
        frozen.append((name, tuple(instances)))
    return ActionSpace(tuple(frozen))


def _validate_groups(groups: tuple[tuple[str, tuple[str, ...]], ...]) -> None:
    """Raise ValueError unless ``groups`` is a non-empty list of valid, distinct groups."""
    if not groups:
        raise ValueError("an action space needs at least one action group, got none")
    seen_names: set[str] = set()
    for name, instances in groups:
        if not isinstance(name, str) or not name:
            raise ValueError(f"group names must be non-empty strings, got {name!r}")
        if name in seen_names:
            raise ValueError(f"duplicate action group {name!r}; group names must be unique")
        seen_names.add(name)
        if not instances:
            raise ValueError(f"action group {name!r} is empty; it needs at least one instance")
        _validate_instances(name, instances)


def _validate_instances(group: str, instances: tuple[str, ...]) -> None:
    """Raise ValueError for a non-string, empty or duplicate instance name in ``group``."""
    seen: set[str] = set()
    for instance in instances:
        if not isinstance(instance, str) or not instance:
            raise ValueError(
                f"instance names in group {group!r} must be non-empty strings, got {instance!r}"
            )
        if instance in seen:
            raise ValueError(
                f"duplicate instance {instance!r} in group {group!r}; instances must be unique"
            )
        seen.add(instance)


def _check_group_names(choice: Mapping[str, str], group_names: tuple[str, ...]) -> None:
    """Raise ValueError unless ``choice`` names every group exactly once and nothing else."""
    unknown = [name for name in choice if name not in group_names]
    if unknown:
        raise ValueError(f"unknown action group(s) {unknown}; groups are {list(group_names)}")
    missing = [name for name in group_names if name not in choice]
    if missing:
        raise ValueError(f"missing action group(s) {missing}; every group needs one instance")
