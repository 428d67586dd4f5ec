"""The answering half of every brain, in the serving process: the registry of names, each
brain's lifecycle (one transition table), its state between calls, lockstep, budgets and limits,
camera frames and metrics."""
