"""neurostudio-engine: the learning engine games call over Socket.IO."""

__version__ = "0.1.0"
ENGINE_NAME = "neurostudio-engine"
