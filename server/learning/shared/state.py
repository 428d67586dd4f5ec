"""A learner's torch state as named NumPy arrays, and back: what its checkpoint holds of its
networks and of Adam (``server/storage/checkpoints.py`` writes them as safetensors)."""

import numpy as np
import torch


def prefixed(prefix: str, state: dict[str, torch.Tensor]) -> dict[str, np.ndarray]:
    """A network's ``state_dict`` as arrays named ``<prefix>.<key>``."""
    return {f"{prefix}.{key}": value.detach().cpu().numpy() for key, value in state.items()}


def unprefixed(prefix: str, arrays: dict[str, np.ndarray]) -> dict[str, torch.Tensor]:
    """The inverse of ``prefixed``: the arrays named ``<prefix>.*`` as a ``state_dict``."""
    start = len(prefix) + 1
    return {k[start:]: torch.tensor(v) for k, v in arrays.items() if k.startswith(prefix + ".")}


def adam_arrays(net: torch.nn.Module, optimizer: torch.optim.Optimizer) -> dict[str, np.ndarray]:
    """Adam's state of each of ``net``'s parameters, as arrays named ``adam.<i>.<key>``."""
    arrays = {}
    for i, parameter in enumerate(net.parameters()):
        for key, value in optimizer.state.get(parameter, {}).items():
            arrays[f"adam.{i}.{key}"] = value.detach().cpu().numpy().reshape(value.shape or 1)
    return arrays


def load_adam_arrays(
    net: torch.nn.Module, optimizer: torch.optim.Optimizer, arrays: dict[str, np.ndarray]
) -> None:
    """Give ``optimizer`` the state ``adam_arrays`` wrote (a parameter with none starts fresh)."""
    state = optimizer.state_dict()
    for i, _ in enumerate(net.parameters()):
        moments = {
            key.rsplit(".", 1)[1]: torch.tensor(value)
            for key, value in arrays.items()
            if key.startswith(f"adam.{i}.")
        }
        if moments:
            moments["step"] = moments["step"].reshape(())
            state["state"][i] = moments
    optimizer.load_state_dict(state)
