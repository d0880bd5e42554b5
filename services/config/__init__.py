"""A job's configuration: `job` (the validated `TrainJobConfig`, built in layers), `typed`
(values checked against the dataclasses' field types) and `presets/` (the YAML presets).

Kept empty so that importing `presets` (the CLI's `--help`) does not import JAX."""
