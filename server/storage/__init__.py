"""What a brain leaves on disk: checkpoints, the write-ahead journal of acknowledged
transitions, the brain store, and the state dir and its lock."""
