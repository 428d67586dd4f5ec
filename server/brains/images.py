"""Camera frames: bytes off the wire to the uint8 (C, H, W) frame a brain stores and sees.

An image observation arrives as PNG, JPEG or raw uint8 bytes (protocol 1.1, "Pixel
observations"). Decoding checks what the header says before any pixel is decoded, so a
decompression bomb (a few KB of PNG that decode to gigabytes) is refused by its size alone;
then the engine's Atari-style preprocessing (``ObsGrayscale``, ``ObsResize``) runs, and the
frame leaves channel-first and contiguous, as the learner's convolutions take it.

Where it runs: PNG and JPEG decoding and any resize cost more than the few tens of
microseconds an answer may spend on the event loop (``benchmarks/image_decode.py``), so they
run in a small thread pool; Pillow releases the GIL while it decodes and resizes. A raw frame
that needs neither is only reshaped, on the loop.
"""

import asyncio
import io
from concurrent.futures import ThreadPoolExecutor
from typing import NamedTuple

import numpy as np
from PIL import Image

from protocol.inbound import ObsFormat
from protocol.limits import Limits
from protocol.wire import ProtocolError

# Pillow's own bomb check warns above its limit and refuses above twice it; the engine's
# limit (--max-image-pixels) is checked first and is the one that applies.
Image.MAX_IMAGE_PIXELS = None

_PILLOW_FORMATS = {ObsFormat.PNG: "PNG", ObsFormat.JPEG: "JPEG"}
_DECODERS = ThreadPoolExecutor(max_workers=2, thread_name_prefix="frames")


class Preprocessing(NamedTuple):
    """What the engine does to a decoded frame: a brain's ObsResize and ObsGrayscale."""

    resize: tuple[int, int] | None
    grayscale: bool


def needs_thread(obs_format: ObsFormat, preprocessing: Preprocessing) -> bool:
    """Whether decoding this frame costs enough to leave the event loop for it."""
    return obs_format is not ObsFormat.RAW or preprocessing.resize is not None


async def decode_off_loop(
    data: bytes,
    field: str,
    obs_format: ObsFormat,
    shape: tuple[int, ...] | None,
    preprocessing: Preprocessing,
    limits: Limits,
) -> np.ndarray:
    """``decode`` in the frame threads where it is costly, else here."""
    if not needs_thread(obs_format, preprocessing):
        return decode(data, field, obs_format, shape, preprocessing, limits)
    loop = asyncio.get_running_loop()
    return await loop.run_in_executor(
        _DECODERS, decode, data, field, obs_format, shape, preprocessing, limits
    )


def decode(
    data: bytes,
    field: str,
    obs_format: ObsFormat,
    shape: tuple[int, ...] | None,
    preprocessing: Preprocessing,
    limits: Limits,
) -> np.ndarray:
    """The frame ``data`` holds, preprocessed, as uint8 (C, H, W). ProtocolError naming
    ``field`` (or ObsShape) if it is not an image of that format and shape, is over the
    engine's limits, or cannot be preprocessed as asked."""
    if obs_format is ObsFormat.RAW:
        image = _raw(data, field, shape)
    else:
        image = _encoded(data, field, obs_format, shape, limits)
    return _preprocess(image, field, preprocessing)


def _raw(data: bytes, field: str, shape: tuple[int, ...] | None) -> np.ndarray:
    # The payload's checks (protocol.inbound) have matched len(data) to ObsShape already.
    if shape is None or len(data) != int(np.prod(shape)):
        raise ProtocolError.single(field, f"{len(data)} bytes do not make an ObsShape {shape}")
    return np.frombuffer(data, np.uint8).reshape(shape if len(shape) == 3 else (*shape, 1))


def _encoded(
    data: bytes, field: str, obs_format: ObsFormat, shape: tuple[int, ...] | None, limits: Limits
) -> np.ndarray:
    expected = _PILLOW_FORMATS[obs_format]
    try:
        image = Image.open(io.BytesIO(data), formats=[expected])  # reads the header only
    except (OSError, ValueError, SyntaxError, Image.DecompressionBombError):
        raise ProtocolError.single(
            field, f"is not a {expected} image (ObsFormat {obs_format.value!r})"
        ) from None
    width, height = image.size
    if width * height > limits.max_image_pixels:
        raise ProtocolError.single(
            field,
            f"is a {width} x {height} image ({width * height} pixels, said its header), above "
            f"this engine's limit of {limits.max_image_pixels} (--max-image-pixels): send it "
            "smaller, and let ObsResize shrink it further",
        )
    try:
        image.load()
        image = _channels(image)
        pixels = np.asarray(image, dtype=np.uint8)
    except (OSError, ValueError, SyntaxError) as error:
        raise ProtocolError.single(
            field, f"is a truncated or corrupt {expected} ({error})"
        ) from None
    if pixels.ndim == 2:
        pixels = pixels[:, :, None]
    if shape is not None and tuple(shape) != pixels.shape[: len(shape)]:
        raise ProtocolError.single(
            "ObsShape",
            f"says {list(shape)} but the image is {list(pixels.shape[: len(shape)])} "
            "(height, width[, channels])",
        )
    return pixels


def _channels(image: Image.Image) -> Image.Image:
    """Gray stays one channel, colour with transparency four, any other colour three."""
    if image.mode in ("L", "RGB", "RGBA"):
        return image
    if image.mode in ("1", "I", "I;16", "I;16B", "I;16L", "F"):
        return image.convert("L")
    has_alpha = image.mode in ("LA", "PA", "La") or "transparency" in image.info
    return image.convert("RGBA" if has_alpha else "RGB")


def _preprocess(image: np.ndarray, field: str, preprocessing: Preprocessing) -> np.ndarray:
    """(H, W, C) uint8 in; grayscale, resized, (C, H, W) out."""
    channels = image.shape[2]
    if preprocessing.grayscale and channels != 1:
        if channels not in (3, 4):
            raise ProtocolError.single(
                "ObsGrayscale",
                f"needs a colour image (3 or 4 channels); {field} has {channels}",
            )
        # ITU-R 601-2 luma, as Pillow's convert("L") weighs it; alpha, if any, is dropped.
        gray = Image.fromarray(np.ascontiguousarray(image[:, :, :3])).convert("L")
        image = np.asarray(gray)[:, :, None]
        channels = 1
    if preprocessing.resize is not None and image.shape[:2] != preprocessing.resize:
        height, width = preprocessing.resize
        planes = [
            np.asarray(
                Image.fromarray(np.ascontiguousarray(image[:, :, c])).resize(
                    (width, height), Image.Resampling.BILINEAR
                )
            )
            for c in range(channels)
        ]
        image = np.stack(planes, axis=2)
    return np.ascontiguousarray(image.transpose(2, 0, 1))
