"""The Q-network's building blocks beyond torch's own: noisy linear layers and the dueling
head (``server/learning/dqn/qnet.py`` builds networks of them, ``server/learning/dqn/handgrad.py``
differentiates them)."""

import torch
from torch import nn

NOISY_SIGMA0 = 0.5  # Fortunato et al.'s initial noise scale for factorised noise


class NoisyLinear(nn.Module):
    """A linear layer with learned, factorised Gaussian noise (Fortunato et al., 2018).

    weight = mu_w + sigma_w * (f(eps_out) f(eps_in)^T), bias = mu_b + sigma_b * f(eps_out),
    f(x) = sign(x) sqrt(|x|). The noise changes only at ``reset_noise``; in eval mode the
    layer is its means, which is what a greedy answer uses.
    """

    def __init__(self, fan_in: int, fan_out: int):
        super().__init__()
        bound = fan_in**-0.5
        self.weight_mu = nn.Parameter(torch.empty(fan_out, fan_in).uniform_(-bound, bound))
        self.weight_sigma = nn.Parameter(torch.full((fan_out, fan_in), NOISY_SIGMA0 * bound))
        self.bias_mu = nn.Parameter(torch.empty(fan_out).uniform_(-bound, bound))
        self.bias_sigma = nn.Parameter(torch.full((fan_out,), NOISY_SIGMA0 * bound))
        self.register_buffer("eps_in", torch.zeros(fan_in))
        self.register_buffer("eps_out", torch.zeros(fan_out))
        self.reset_noise()

    def reset_noise(self, generator: torch.Generator | None = None) -> None:
        with torch.no_grad():
            for eps in (self.eps_in, self.eps_out):
                eps.normal_(generator=generator)
                eps.copy_(eps.sign() * eps.abs().sqrt())

    @property
    def weight(self) -> torch.Tensor:
        if not self.training:
            return self.weight_mu
        return self.weight_mu + self.weight_sigma * torch.outer(self.eps_out, self.eps_in)

    @property
    def bias(self) -> torch.Tensor:
        if not self.training:
            return self.bias_mu
        return self.bias_mu + self.bias_sigma * self.eps_out

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return nn.functional.linear(x, self.weight, self.bias)


class DuelingHead(nn.Module):
    """Q = V + A - mean(A) from one hidden representation (Wang et al., 2016)."""

    def __init__(self, width: int, actions: int, linear: type[nn.Module] = nn.Linear):
        super().__init__()
        self.value = linear(width, 1)
        self.advantage = linear(width, actions)

    def forward(self, hidden: torch.Tensor) -> torch.Tensor:
        advantage = self.advantage(hidden)
        return self.value(hidden) + advantage - advantage.mean(dim=1, keepdim=True)

    def folded(self) -> tuple[torch.Tensor, torch.Tensor]:
        """The single linear layer this head equals: Q is linear in the hidden units."""
        weight = self.advantage.weight - self.advantage.weight.mean(dim=0) + self.value.weight
        bias = self.advantage.bias - self.advantage.bias.mean() + self.value.bias
        return weight, bias
