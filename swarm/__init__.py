"""fovswarm: the shared library (core, schemas, keys, bus, config, CLI)."""
