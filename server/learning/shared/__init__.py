"""What every algorithm's learner does alike in torch, below them all (``dqn``, ``ppo`` never
import each other): a learner's networks and Adam's state as a checkpoint's named arrays."""
