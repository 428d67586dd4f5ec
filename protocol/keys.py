"""Key normalisation: the many spellings games use for one PascalCase key.

The Unreal SocketIO Client plugin trims struct keys at underscores, blueprint users type
keys by hand, and untrimmed Unreal structs carry a ``_<n>_<32 hex>`` member suffix. All of
``LearningRate``, ``learningRate``, ``learning_rate``, ``Learning Rate`` and
``LearningRate_7_9F3C...`` must name the same field.
"""

import functools
import itertools
import re
from typing import Any

# Unreal's generated struct member names: <Name>_<index>_<GUID as 32 hex digits>.
_UNREAL_SUFFIX = re.compile(r"_\d+_[0-9A-Fa-f]{32}$")

# Longer than any spelling of a known key (the longest, with an Unreal suffix, is about 60):
# such a key is unknown without being looked at, and never enters the cache below.
MAX_KEY_LENGTH = 100
# Most keys a connect's auth may have: the protocol reads two (Token, Answers), and each key
# is compared with them before the token is checked, for any client that connects.
MAX_AUTH_KEYS = 16
# How much of an unknown key a warning shows: a client may send keys of any length.
SHOWN_KEY_LENGTH = 48


def normalise_key(key: str) -> str:
    """A key's comparison form: no Unreal suffix, no spaces or underscores, lowercase.

    Only keys of at most MAX_KEY_LENGTH characters are cached: the cache then holds at most
    4096 x 100 characters whatever clients send (a connect's auth keys of 1 MB each once
    stayed alive in it, from clients whose token was wrong)."""
    if len(key) > MAX_KEY_LENGTH:
        return _normalised(key)
    return _cached(key)


def _normalised(key: str) -> str:
    key = _UNREAL_SUFFIX.sub("", key.strip())
    return key.replace(" ", "").replace("_", "").lower()


_cached = functools.lru_cache(maxsize=4096)(_normalised)  # games send the same few keys
normalise_key.cache_info = _cached.cache_info  # what tests and benchmarks read of the cache


def key_index(canonical_keys: list[str]) -> dict[str, str]:
    """Map each key's comparison form to its canonical PascalCase spelling."""
    return {normalise_key(key): key for key in canonical_keys}


def value_of(given: dict, key: str) -> Any:
    """The value of ``key`` in a client's dict (a connect's auth), under any spelling of the
    key; None if it has none. Keys longer than MAX_KEY_LENGTH name nothing and are not even
    normalised, and only the first MAX_AUTH_KEYS are looked at: this runs before the token
    check, for any client (``auth_problem`` says why such an auth is refused)."""
    wanted = normalise_key(key)
    keys = itertools.islice(given.items(), MAX_AUTH_KEYS)
    return next(
        (
            v
            for k, v in keys
            if isinstance(k, str) and len(k) <= MAX_KEY_LENGTH and normalise_key(k) == wanted
        ),
        None,
    )


def auth_problem(auth: Any) -> str | None:
    """Why a connect's auth dict is refused before anything in it is read, or None."""
    if not isinstance(auth, dict):
        return None
    if len(auth) > MAX_AUTH_KEYS:
        return f"has {len(auth)} keys; at most {MAX_AUTH_KEYS} (the engine reads Token and Answers)"
    long = next((k for k in auth if not isinstance(k, str) or len(k) > MAX_KEY_LENGTH), None)
    if long is not None:
        return (
            f"has a key of {len(str(long))} characters ({shown_key(long)!r}); keys are at most "
            f"{MAX_KEY_LENGTH} (the engine reads Token and Answers)"
        )
    return None


def shown_key(key: object) -> str:
    """An unknown key (or event name) as a warning names it: cut to a bounded length, never
    kept whole, and its control characters escaped, so the engine's log line that quotes it
    stays one line (a key "x\nTraceback ..." must not start a line that reads as a crash)."""
    text = key if isinstance(key, str) else repr(key)
    if not text.isprintable():
        text = "".join(c if c.isprintable() else repr(c)[1:-1] for c in text)
    if len(text) <= SHOWN_KEY_LENGTH:
        return text
    return f"{text[: SHOWN_KEY_LENGTH - 8]}... ({len(text)} characters)"
