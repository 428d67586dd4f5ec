"""Image observations without an engine: decoding and preprocessing (server/brains/images.py), the
frames stored once (server/common/frames.py), the conv stacks and their NumPy forward pass
(server/common/convspec.py), and what an image brain costs (server/brains/budget.py)."""

import io

import numpy as np
import pytest
import torch
from PIL import Image

from protocol.hyperparameters import Hyperparameters
from protocol.inbound import ObsFormat
from protocol.limits import Limits
from protocol.wire import ProtocolError
from server.brains import budget
from server.brains.images import Preprocessing, decode
from server.common import convspec
from server.common.frames import Frame, FrameHistory, FrameStore, frame_room
from server.common.messages import Frame as FrameMessage
from server.common.messages import Transition
from server.common.weights import from_arrays, q_values, to_arrays
from server.learning.dqn import qnet
from server.learning.dqn.learner import Learner

LIMITS = Limits()
AS_SENT = Preprocessing(None, False)
RNG = np.random.default_rng(0)


def encoded(pixels: np.ndarray, fmt: str, **options) -> bytes:
    out = io.BytesIO()
    Image.fromarray(pixels).save(out, fmt, **options)
    return out.getvalue()


def refusal(call) -> tuple[str, str]:
    with pytest.raises(ProtocolError) as caught:
        call()
    [problem] = caught.value.problems
    return problem.field, problem.problem


def test_a_raw_frame_is_its_bytes_channel_first() -> None:
    image = RNG.integers(0, 256, (5, 7, 3), dtype=np.uint8)
    frame = decode(image.tobytes(), "Observations", ObsFormat.RAW, (5, 7, 3), AS_SENT, LIMITS)
    assert frame.shape == (3, 5, 7) and frame.flags.c_contiguous
    assert np.array_equal(frame, image.transpose(2, 0, 1))
    gray = decode(image[:, :, 0].tobytes(), "Observations", ObsFormat.RAW, (5, 7), AS_SENT, LIMITS)
    assert gray.shape == (1, 5, 7)


def test_png_is_lossless_and_jpeg_close() -> None:
    image = RNG.integers(0, 256, (12, 9, 3), dtype=np.uint8)
    png = decode(encoded(image, "PNG"), "Observations", ObsFormat.PNG, None, AS_SENT, LIMITS)
    assert np.array_equal(png, image.transpose(2, 0, 1))
    smooth = np.tile(np.linspace(0, 255, 32, dtype=np.uint8), (32, 1))
    jpeg = decode(
        encoded(smooth, "JPEG", quality=95), "x", ObsFormat.JPEG, (32, 32), AS_SENT, LIMITS
    )
    assert jpeg.shape == (1, 32, 32) and np.abs(jpeg[0].astype(int) - smooth).max() < 12


def test_grayscale_and_resize_are_the_atari_preprocessing() -> None:
    image = RNG.integers(0, 256, (210, 160, 3), dtype=np.uint8)
    atari = Preprocessing((84, 84), True)
    frame = decode(image.tobytes(), "Observations", ObsFormat.RAW, (210, 160, 3), atari, LIMITS)
    expected = np.asarray(Image.fromarray(image).convert("L").resize((84, 84), Image.BILINEAR))
    assert frame.shape == (1, 84, 84)
    assert np.abs(frame[0].astype(int) - expected).max() <= 1
    rgba = encoded(RNG.integers(0, 256, (20, 30, 4), dtype=np.uint8), "PNG")
    assert decode(rgba, "x", ObsFormat.PNG, (20, 30, 4), AS_SENT, LIMITS).shape == (4, 20, 30)
    # Many planes (a MinAtar grid) resize plane by plane.
    planes = decode(
        bytes(10 * 10 * 6), "x", ObsFormat.RAW, (10, 10, 6), Preprocessing((5, 5), False), LIMITS
    )
    assert planes.shape == (6, 5, 5)


@pytest.mark.parametrize(
    ("data", "fmt", "shape", "field", "says"),
    [
        (b"not an image at all", ObsFormat.PNG, None, "Observations", "is not a PNG image"),
        ("jpeg-as-png", ObsFormat.PNG, None, "Observations", "is not a PNG image"),
        ("truncated", ObsFormat.PNG, None, "Observations", "truncated or corrupt"),
        ("png", ObsFormat.PNG, (8, 9), "ObsShape", "says [8, 9] but the image is [8, 8]"),
        ("png", ObsFormat.PNG, (8, 8, 3), "ObsShape", "says [8, 8, 3] but the image is [8, 8, 1]"),
        (bytes(10), ObsFormat.RAW, (2, 2), "Observations", "10 bytes do not make"),
    ],
)
def test_what_is_not_the_image_it_claims_is_refused(data, fmt, shape, field, says) -> None:
    image = RNG.integers(0, 256, (8, 8), dtype=np.uint8)
    data = {
        "jpeg-as-png": encoded(image, "JPEG"),
        "truncated": encoded(image, "PNG")[:60],
        "png": encoded(image, "PNG"),
    }.get(data, data)
    got_field, problem = refusal(lambda: decode(data, "Observations", fmt, shape, AS_SENT, LIMITS))
    assert got_field == field and says in problem, problem


def test_a_decompression_bomb_is_refused_from_its_header_before_decoding() -> None:
    bomb = encoded(np.zeros((3000, 3000), np.uint8), "PNG")  # 9 megapixels in a few KB
    assert len(bomb) < 40_000
    small = Limits(max_image_pixels=1_000_000)
    field, problem = refusal(
        lambda: decode(bomb, "Observations", ObsFormat.PNG, None, AS_SENT, small)
    )
    assert field == "Observations" and "3000 x 3000" in problem and "--max-image-pixels" in problem


def test_grayscale_needs_a_colour_image() -> None:
    planes = bytes(10 * 10 * 6)
    gray = Preprocessing(None, True)
    field, problem = refusal(lambda: decode(planes, "x", ObsFormat.RAW, (10, 10, 6), gray, LIMITS))
    assert field == "ObsGrayscale" and "6" in problem


def frame(value: int, shape=(1, 4, 4), vector=(0.5,)) -> Frame:
    return Frame(np.full(shape, value, np.uint8), np.array(vector, np.float32))


def test_a_stack_starts_as_its_first_frame_repeated_and_moves_on() -> None:
    history = FrameHistory(3, 10, frame(1))
    assert history.refs().tolist() == [10, 10, 10]
    history.push(11, frame(2, vector=(0.25,)))
    assert history.refs().tolist() == [10, 10, 11]
    state = history.state()
    assert state.shape == (3 * 16 + 1,) and state[-1] == 0.25
    assert state[:32].tolist() == [1.0] * 32 and state[32:48].tolist() == [2.0] * 16


def test_the_store_keeps_each_frame_once_and_knows_an_overwritten_one() -> None:
    store = FrameStore(room=4, frame_shape=(1, 2, 2), vector_width=1)
    for serial in range(6):
        store.add(serial, np.full(4, serial, np.uint8), np.array([serial], np.float32))
    assert store.holds(np.array([2, 3, 4, 5])) and not store.holds(np.array([1, 2]))
    states = store.states(np.array([[4, 5], [5, 5]]))
    assert states.shape == (2, 2 * 4 + 1)
    assert states[0].tolist() == [4.0] * 4 + [5.0] * 4 + [5.0]
    grown = store.resized(8)
    assert grown.holds(np.array([2, 3, 4, 5])) and grown.room == 8


def test_a_learner_drops_transitions_whose_frames_left_its_ring() -> None:
    hp = Hyperparameters(buffer_size=16, batch_size=4, frame_stack=2, max_actions=2)
    learner = Learner(hp, 0, torch.device("cpu"), 0, frame_shape=(1, 4, 4))
    room = learner.frames.room
    assert room == frame_room(16)
    refs = lambda s: np.array([max(0, s - 1), s], np.int64)  # noqa: E731
    for serial in range(room + 10):
        learner.add_frame(FrameMessage("a", 1, serial, bytes(16), b""))
        if serial:
            learner.add(
                Transition(refs(serial - 1).tobytes(), 1, 1, 0.0, refs(serial).tobytes(), False)
            )
    assert len(learner.buffer) == 16  # full, every transition naming frames still held
    oldest = learner.buffer.oldest_obs().min()
    assert oldest >= learner.frames.oldest_held()
    # A transition naming a frame that never arrived is not stored.
    learner.add(Transition(refs(10_000).tobytes(), 1, 1, 0.0, refs(10_001).tobytes(), False))
    assert learner.buffer.oldest_obs().min() == oldest
    assert learner.train_round() is not None


@pytest.mark.parametrize("frame_shape", [(1, 84, 84), (4, 10, 10), (3, 40, 36)])
def test_numpy_answers_as_the_torch_network_does(frame_shape) -> None:
    hp = Hyperparameters(frame_stack=2, dueling=True, max_actions=5)
    learner = Learner(hp, 3, torch.device("cpu"), 7, frame_shape=frame_shape)
    channels, height, width = frame_shape
    pixels = RNG.integers(0, 256, (6, 2 * channels * height * width)).astype(np.float32)
    states = np.concatenate([pixels, RNG.random((6, 3 + 6), dtype=np.float32)], axis=1)
    weights = learner.weights().weights
    with torch.no_grad():
        expected = learner.net(torch.from_numpy(states)).numpy()
    assert np.allclose(q_values(weights, states), expected, atol=1e-4)
    again = from_arrays(to_arrays(learner.weights()), weights.activation).weights
    assert np.array_equal(q_values(again, states), q_values(weights, states))


def test_the_conv_stacks_and_what_they_cost() -> None:
    assert convspec.conv_layers(84, 84) == convspec.NATURE
    assert convspec.output_shape(4, 84, 84) == (64, 7, 7)  # Mnih et al.'s 3136 features
    assert convspec.conv_layers(10, 10) == convspec.SMALL
    assert convspec.output_shape(4, 10, 10) == (16, 8, 8)  # MinAtar's 1024
    with pytest.raises(ValueError, match="too small"):
        convspec.conv_layers(2, 10)
    hp = Hyperparameters(frame_stack=4, layers=1, nodes=512)
    net = qnet.ImageQNet((4, 84, 84), True, 9, lambda n: qnet.build_q_network(n, 512, 1, 8))
    assert budget.parameter_count(hp, 0, (1, 84, 84)) == sum(p.numel() for p in net.parameters())


def test_an_image_buffer_costs_about_a_frame_per_transition() -> None:
    hp = Hyperparameters(frame_stack=4, buffer_size=100_000)
    cost = budget.cost_of(hp, 0, hp.buffer_size, (1, 84, 84))
    per_transition = cost.replay_bytes / hp.buffer_size
    assert 84 * 84 < per_transition < 84 * 84 * 1.2  # not the 4-frame stack, twice
