"""What a robot runs: the memory (open by memory mapping, route, search), record stores, the
controllers (RT-Cache, VINN) and their factory. Reads a version's artifacts only; never Prefect,
Beam, TensorFlow, tensorflow-datasets, the sim or the flows (import-linter contracts)."""
