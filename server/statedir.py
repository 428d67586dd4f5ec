"""The start-up check of ``--state-dir``: that brains can be written there at all.

Without it, a read-only or full folder is noticed only at the first save or autosave, long
after start, as log lines the user may never read, and what the brains learnt is lost at the
stop. So the engine writes, syncs and removes a probe file before it listens, and refuses to
start (exit code 2, as for any bad flag) if it cannot, or if less than MIN_FREE_BYTES are free.
"""

import os
import shutil
from pathlib import Path

# About a few small brains' checkpoints: less means the first saves would fail (or fill the
# disk for everything else on the machine).
MIN_FREE_BYTES = 16 * 1024 * 1024
PROBE = ".neurostudio-write-probe"


def check_state_dir(path: Path, min_free: int = MIN_FREE_BYTES) -> None:
    """Create ``path`` if needed and prove it writable; ValueError naming --state-dir if not."""
    try:
        path.mkdir(parents=True, exist_ok=True)
        probe = path / f"{PROBE}-{os.getpid()}"
        with open(probe, "wb") as file:
            file.write(b"neurostudio")
            file.flush()
            os.fsync(file.fileno())
        probe.unlink()
    except OSError as error:
        raise ValueError(
            f"--state-dir {path}: brains cannot be saved there ({error.strerror or error}); "
            "give a folder this user can create and write"
        ) from None
    free = shutil.disk_usage(path).free
    if free < min_free:
        raise ValueError(
            f"--state-dir {path}: only {free / 2**20:.1f} MiB free, less than the "
            f"{min_free / 2**20:.0f} MiB the engine needs to save brains; free some space or "
            "give a folder on another disk"
        )
