"""The DQN: its networks and their update (``qnet``, ``layers``, ``handgrad``), the replay
buffer and prioritized sampling (``replay``, ``sumtree``), n-step returns, the learner a brain
trains with, and brains of one shape trained as one batched step (``batched``). Modules that
import torch are only loaded by the training process."""
