"""What both processes share, with NumPy only: the messages between them and their channel,
weight snapshots and the NumPy forward pass, convolution shapes, observation encoding and frame
storage."""
