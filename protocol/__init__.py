"""The wire contract between games and the learning engine: no sockets, no torch, no files."""
