"""Image brains' frames: each stored once, whatever number of stacked states refer to it.

A frame gets a serial number from its brain when it arrives. The event loop keeps the frames
of the agent's current stack (``FrameStack``) to answer from (``FrameHistory``) and sends each
new frame to the learner once, as a ``messages.Frame``; a stored transition then names its
states by their frames' serials, FrameStack of them each, so its replay row costs bytes, not
frames. The learner keeps the frames in a ring (``FrameStore``) a little larger than its
buffer, since an episode's first frame has no transition of its own: ``FRAME_SLACK`` covers
one in eight. A transition whose frames have left the ring leaves the buffer with them, so
with episodes shorter than about 8 steps the buffer holds a little fewer than BufferSize.
"""

import collections
from typing import NamedTuple

import numpy as np


class Frame(NamedTuple):
    """One preprocessed camera frame, and the numbers sent beside it (VectorObservations)."""

    pixels: np.ndarray  # uint8, (C, H, W), C-contiguous
    vector: np.ndarray  # float32, (V,)

    def same_as(self, other: "Frame") -> bool:
        return np.array_equal(self.pixels, other.pixels) and np.array_equal(
            self.vector, other.vector
        )


FRAME_SLACK = 8  # the ring holds BufferSize + BufferSize / FRAME_SLACK frames ...
FRAME_ROOM_EXTRA = 64  # ... and this many more: stacks and n-step chains in progress


def frame_room(capacity: int) -> int:
    """Frames the learner keeps for a buffer of ``capacity`` transitions."""
    return capacity + capacity // FRAME_SLACK + FRAME_ROOM_EXTRA


def rollout_frame_room(steps: int) -> int:
    """Frames an on-policy learner keeps for a rollout of ``steps`` transitions: two each
    (an episode's first call sends its previous frame too), and the stacks in progress."""
    return 2 * steps + FRAME_ROOM_EXTRA


class FrameHistory:
    """The frames of one episode's current stack, newest last, each with its serial. A new
    episode's stack is its first frame, repeated (as Atari agents start theirs)."""

    def __init__(self, stack: int, serial: int, first: Frame):
        self._stack: collections.deque[tuple[int, Frame]] = collections.deque(
            [(serial, first)] * stack, maxlen=stack
        )

    @property
    def newest(self) -> Frame:
        return self._stack[-1][1]

    def push(self, serial: int, frame: Frame) -> None:
        self._stack.append((serial, frame))

    def refs(self) -> np.ndarray:
        """The serials of the stack, oldest first: how a stored transition names the state."""
        return np.array([serial for serial, _ in self._stack], np.int64)

    def state(self, newest: Frame | None = None) -> np.ndarray:
        """The state's features as the network takes them: the stack's pixels (0..255), then
        the newest frame's vector. ``newest``: the state with that frame instead of the
        stack's newest, its oldest frame dropped (a Predict that stores nothing)."""
        frames = [frame for _, frame in self._stack]
        if newest is not None:
            frames = [*frames[1:], newest]
        pixels = np.concatenate([f.pixels.reshape(-1) for f in frames]).astype(np.float32)
        return np.concatenate([pixels, frames[-1].vector])


class FrameStore:
    """The learner's frames by serial: frame ``s`` in slot ``s % room``, with the serial it
    holds, so a transition that names an overwritten frame is known."""

    def __init__(self, room: int, frame_shape: tuple[int, int, int], vector_width: int):
        self.room = room
        self.frame_shape = frame_shape
        self.pixels = np.zeros((room, *frame_shape), np.uint8)
        self.vectors = np.zeros((room, vector_width), np.float32)
        self.serials = np.full(room, -1, np.int64)
        self.newest = -1

    def add(self, serial: int, pixels: np.ndarray, vector: np.ndarray) -> None:
        slot = serial % self.room
        self.pixels[slot] = pixels.reshape(self.frame_shape)
        self.vectors[slot] = vector
        self.serials[slot] = serial
        self.newest = max(self.newest, serial)

    def holds(self, refs: np.ndarray) -> bool:
        return bool((self.serials[refs % self.room] == refs).all())

    def held_refs(self, obs, next_obs) -> tuple[np.ndarray, np.ndarray] | None:
        """A transition's two states as serial arrays (from the pipe's bytes, or as they
        are), if the ring holds all their frames; None: some never arrived or left it."""
        obs, next_obs = (
            np.frombuffer(refs, np.int64) if isinstance(refs, bytes) else refs
            for refs in (obs, next_obs)
        )
        return (obs, next_obs) if self.holds(obs) and self.holds(next_obs) else None

    def oldest_held(self) -> int:
        """The oldest serial the ring can still hold."""
        return self.newest - self.room + 1

    def states(self, refs: np.ndarray) -> np.ndarray:
        """(n, FrameStack) serials to (n, pixels + vector) float32 features."""
        slots = refs % self.room
        pixels = self.pixels[slots].reshape(len(refs), -1).astype(np.float32)
        return np.concatenate([pixels, self.vectors[slots[:, -1]]], axis=1)

    def resized(self, room: int) -> "FrameStore":
        """A ring of ``room`` frames holding the newest of these that fit."""
        grown = FrameStore(room, self.frame_shape, self.vectors.shape[1])
        held = np.sort(self.serials[self.serials >= 0])[-room:]
        for serial in held:
            slot = serial % self.room
            grown.add(int(serial), self.pixels[slot], self.vectors[slot])
        return grown

    def to_arrays(self) -> dict[str, np.ndarray]:
        return {"pixels": self.pixels, "vectors": self.vectors, "serials": self.serials}

    def load_arrays(self, arrays: dict[str, np.ndarray]) -> None:
        """Refill from ``to_arrays`` (any room: each frame goes to its serial's slot here).
        ValueError if they are not frames of this shape."""
        try:
            pixels, vectors, serials = arrays["pixels"], arrays["vectors"], arrays["serials"]
            if pixels.shape[1:] != self.frame_shape or vectors.shape[1:] != self.vectors.shape[1:]:
                raise ValueError(f"frames of shape {pixels.shape[1:]}, not {self.frame_shape}")
            held = np.argsort(serials)[-self.room :]
            for i in held:
                if serials[i] >= 0:
                    self.add(int(serials[i]), pixels[i], vectors[i])
        except (KeyError, IndexError, TypeError) as error:
            raise ValueError(f"not a frame store: {error!r}") from None


def frame_text(frame_shape: tuple[int, int, int] | None, vector_width: int = 0) -> str:
    """A brain's or a frame's shape as its messages name it: "H x W x C [with N
    VectorObservations]", or "N numbers" for a brain that takes no frames."""
    if frame_shape is None:
        return f"{vector_width} numbers"
    channels, height, width = frame_shape
    text = f"{height} x {width} x {channels}"
    return f"{text} with {vector_width} VectorObservations" if vector_width else text
