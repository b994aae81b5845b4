"""Runtime: retrieval controller, simulation and evaluation (later issues). Reads artifacts only."""
