"""The presets `groove train --preset` knows, one YAML file each beside this module. Their
names live here, apart from `services.config`, so that the CLI can list them without
importing JAX (`groove --help` stays fast)."""

PRESETS = ("smoke", "cpu", "paper")
DEFAULT_PRESET = "cpu"
