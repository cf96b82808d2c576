"""The base layer: errors, the config base, shared sensor types and published device facts,
transforms, the device interfaces and the trajectory type. Every other package may import it; it
imports none of them (the layers contract in pyproject.toml)."""
